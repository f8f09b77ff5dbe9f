"""An independent reference: the full loop integrated by scipy's adaptive DOP853 (or Radau).

Written from the equations alone (docs/model.md), sharing no code with dsude_jax. The dead
time is handled by the method of steps: the horizon is cut at every multiple
of td and at every reference switch time (and those plus multiples of td), so
on each piece the delayed command u_a(t - td) is a smooth function of the
already-computed past, evaluated from that piece's dense output. Piecewise
references pick their branch by the piece they are evaluated on, so the
solver never integrates across a jump.
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from scipy.integrate import solve_ivp

D2R = math.pi / 180.0


def paper_reference(t: float, branch: float, switch: float = 8.0):
    """Fig. 3; branch selects the side of the psi switch (8 s in the paper)."""
    w = 2 * math.pi / 10
    th, thd = 30 * D2R * math.sin(w * t), 30 * D2R * w * math.cos(w * t)
    if branch >= switch:
        w2 = 2 * math.pi / 8
        ps = 20 * D2R * math.sin(w2 * (t - switch)) + 10 * D2R
        psd = 20 * D2R * w2 * math.cos(w2 * (t - switch))
    else:
        ps, psd = 10 * D2R, 0.0
    return np.array([10 * D2R, th, ps]), np.array([0.0, thd, psd])


class Loop:
    """Plant + FOPTD actuator (with its disturbance d_a) + DSUDE/RDSUDE; state layout
    [Theta, omega, tau, I1, x2d, I2, xid, I3, tau_hat] (3 each, 27)."""

    def __init__(
        self,
        gains: dict,
        J,
        Ta,
        td,
        tau_d,
        controller="dsude",
        xi_source="measured",
        J_nom=None,
        Ta_nom=None,
        reference=paper_reference,
        breakpoints=(8.0,),
        u_limit=math.inf,
        rate_limit=math.inf,
        d_a=0.0,
    ):
        self.g = {k: np.broadcast_to(np.asarray(v, float), (3,)) for k, v in gains.items()}
        self.J = np.asarray(J, float)
        self.Ta = np.broadcast_to(np.asarray(Ta, float), (3,))
        self.td = float(td)
        # A constant torque (3,), or a callable t -> (3,) (the sinusoidal disturbance).
        self.tau_d = tau_d if callable(tau_d) else np.asarray(tau_d, float)
        self.J_nom = self.J if J_nom is None else np.asarray(J_nom, float)
        self.Ta_nom = self.Ta if Ta_nom is None else np.broadcast_to(np.asarray(Ta_nom, float), (3,))
        self.controller = controller
        self.model_xi = xi_source == "model"
        self.reference = reference
        self.breakpoints = tuple(breakpoints)
        self.u_limit, self.rate_limit = u_limit, rate_limit
        # Actuator disturbance torque [N m] (3,), eq. (5): Ta tau_dot = -tau + u_a(t - td) + d_a;
        # the controller's actuator model (xi_source="model") does not know it.
        self.d_a = np.broadcast_to(np.asarray(d_a, float), (3,))

    def _xi(self, y):
        return (y[24:27] if self.model_xi else y[6:9]) / self.J_nom

    def command(self, y, t, branch):
        """Torque command u_a and the controller-state derivatives (docs/model.md section 3)."""
        g = self.g
        x1d, x1d_dot = self.reference(t, branch)
        Theta, omega = y[0:3], y[3:6]
        I1, x2d, I2, xid, I3 = y[9:12], y[12:15], y[15:18], y[18:21], y[21:24]
        s1 = x1d - Theta
        f1_hat = -(s1 + g["k1"] * I1) / g["Tf1"]
        x2z = g["k1"] * s1 + x1d_dot - f1_hat
        x2d_dot = (x2z - x2d) / g["Ts2"]
        s2 = x2d - omega
        f2_hat = -(s2 + g["k2"] * I2) / g["Tf2"]
        xiz = g["k2"] * s2 + x2d_dot - f2_hat
        xid_dot = (xiz - xid) / g["Ts3"]
        if self.controller == "rdsude":
            return self.J_nom * xid, (s1, x2d_dot, s2, xid_dot, np.zeros(3))
        xi = self._xi(y)
        s3 = xid - xi
        Ta = self.Ta_nom
        fa_hat = -(Ta / g["Tfa"]) * (s3 + g["k3"] * I3)
        u = Ta * g["k3"] * s3 + Ta * xid_dot + xi - fa_hat
        return self.J_nom * u, (s1, x2d_dot, s2, xid_dot, s3)

    def rhs(self, t, y, branch, u_delayed):
        u_a, (dI1, dx2d, dI2, dxid, dI3) = self.command(y, t, branch)
        ud = u_a if self.td == 0.0 else u_delayed(t)
        phi, theta = y[0], y[1]
        p, q, r = y[3], y[4], y[5]
        J = self.J
        sphi, cphi = math.sin(phi), math.cos(phi)
        dTheta = [
            p + (q * sphi + r * cphi) * math.tan(theta),
            q * cphi - r * sphi,
            (q * sphi + r * cphi) / math.cos(theta),
        ]
        tau = y[6:9]
        tau_d = self.tau_d(t) if callable(self.tau_d) else self.tau_d
        domega = (tau + np.array([(J[1] - J[2]) * q * r, (J[2] - J[0]) * p * r, (J[0] - J[1]) * p * q]) + tau_d) / J
        dtau = np.clip(
            (-tau + np.clip(ud, -self.u_limit, self.u_limit) + self.d_a) / self.Ta, -self.rate_limit, self.rate_limit
        )
        dtau_hat = (-y[24:27] + ud) / self.Ta_nom if self.model_xi else np.zeros(3)
        return np.concatenate([dTheta, domega, dtau, dI1, dx2d, dI2, dxid, dI3, dtau_hat])

    def initial_state(self):
        y = np.zeros(27)
        x1d, x1d_dot = self.reference(0.0, 0.0)
        g = self.g
        s1 = x1d.copy()
        x2z = g["k1"] * s1 + x1d_dot + s1 / g["Tf1"]
        y[12:15] = x2z
        s2 = x2z
        y[18:21] = g["k2"] * s2 + s2 / g["Tf2"]
        return y

    def solve(self, T=20.0, rtol=1e-10, atol=1e-12, method="DOP853"):
        """Integrate to T with scipy's ``method`` (DOP853; Radau for stiff gains); returns self."""
        cuts = {0.0, T}
        if self.td > 0:
            cuts |= {k * self.td for k in range(1, int(T / self.td) + 1)}
        for b in self.breakpoints:
            k = 0
            while b + k * self.td < T and (self.td > 0 or k == 0):
                cuts.add(b + k * self.td)
                k += 1
        cuts = sorted(c for c in cuts if c <= T + 1e-12)
        # merge cuts closer than 1e-9 (float noise in k * td)
        grid = [cuts[0]]
        for c in cuts[1:]:
            if c - grid[-1] > 1e-9:
                grid.append(c)
        self.grid, self.sols = grid, []
        y = self.initial_state()
        for a, b in zip(grid[:-1], grid[1:]):
            branch = 0.5 * (a + b)
            u_delayed = self._delayed(a, b)
            sol = solve_ivp(
                lambda t, y, br=branch, ud=u_delayed: self.rhs(t, y, br, ud),
                (a, b),
                y,
                method=method,
                rtol=rtol,
                atol=atol,
                dense_output=True,
            )
            if not sol.success:
                raise RuntimeError(sol.message)
            self.sols.append(sol.sol)
            y = sol.y[:, -1]
        return self

    def _delayed(self, a, b):
        """u_a(t - td) on the piece [a, b]: zero before t = 0, else from the past piece's dense output."""
        if self.td == 0.0:
            return None
        mid = 0.5 * (a + b) - self.td
        if mid < 0:
            return lambda t: np.zeros(3)
        j = bisect.bisect_right(self.grid, mid) - 1
        past = self.sols[j]
        branch = 0.5 * (self.grid[j] + self.grid[j + 1])
        return lambda t: self.command(past(t - self.td), t - self.td, branch)[0]

    def state(self, t):
        """Right-limit state at times t (array)."""
        t = np.atleast_1d(t)
        out = np.empty((t.size, 27))
        piece = np.minimum(np.searchsorted(self.grid, t, side="right") - 1, len(self.sols) - 1)
        for j in np.unique(piece):  # one dense-output call per piece, not per time
            sel = piece == j
            out[sel] = self.sols[j](t[sel]).T
        return out

    def error(self, t):
        """Tracking error Theta - x1d at times t, (n, 3) [rad]."""
        y = self.state(t)
        ref = np.array([self.reference(ti, ti + 1e-9)[0] for ti in np.atleast_1d(t)])
        return y[:, 0:3] - ref

    def metrics(self, window=(14.0, 16.0), peak_after=5.0, T=20.0, n_per_s=4000):
        """RMS over the window and max |error| after peak_after, on a fine grid [rad]."""
        tw = np.linspace(*window, int((window[1] - window[0]) * n_per_s) + 1)
        e = self.error(tw)
        rms = np.sqrt(np.trapezoid(e**2, tw, axis=0) / (window[1] - window[0]))
        tp = np.linspace(peak_after, T, int((T - peak_after) * n_per_s) + 1)
        peak = np.abs(self.error(tp)).max(axis=0)
        return rms, peak


def excitation(t: float):
    """A manoeuvre that excites every axis: sums of sines (roll, pitch to 12 deg, yaw to 20 deg)
    plus square steps, so the log sees fast and slow motion [rad]."""
    s = lambda f, ph=0.0: math.sin(2 * math.pi * f * t + ph)  # noqa: E731
    sq = lambda f: 1.0 if math.sin(2 * math.pi * f * t) >= 0 else -1.0  # noqa: E731
    return D2R * np.array(
        [
            6 * s(0.45) + 3 * s(1.3, 1.0) + 3 * sq(0.35),
            5 * s(0.55, 0.5) + 3 * s(1.1, 2.0) + 4 * sq(0.28),
            10 * s(0.2) + 5 * s(0.8, 1.5) + 5 * sq(0.22),
        ]
    )


class SampledFlight:
    """A logged flight: the plant (1)-(2) and the first-order-plus-dead-time actuator (5) with a
    constant and a sinusoidal disturbance torque, integrated by DOP853 between the sample
    instants and the instants the delayed command changes, flown by a cascaded PID (angle P,
    rate PI, on J_nom) sampled every ``period`` on noisy measurements, its command held.

    Not DSUDE, and sharing no code with dsude_jax: the logs tests/test_identify.py fits. Before
    t = 0 the drone flew on the first command (the actuator at rest on it).

    What the fit's model lacks, where asked: ``damping`` c [N m s/rad] per axis, an aerodynamic
    torque -c omega; ``torque_limit`` [N m] per axis, the largest torque the rotors deliver (the
    log records the command asked for); ``vibration`` (amplitude [rad/s], frequency [Hz]) on
    the measured rates (the amplitude on roll, -0.8 and 0.5 of it on pitch and yaw), as a
    frame's resonance shows in a gyro."""

    def __init__(
        self,
        J,
        Ta,
        td,
        tau_d,
        amp=(0.0, 0.0, 0.0),
        freq=(1.0, 1.0, 1.0),
        phase=(0.0, 0.0, 0.0),
        period=4e-3,
        J_nom=None,
        angle_kp=(2.5, 2.5, 2.0),
        rate_kp=(7.0, 7.0, 5.0),
        rate_ki=(3.0, 3.0, 2.0),
        noise=(0.1 * D2R, 0.5 * D2R),
        seed=0,
        reference=excitation,
        damping=(0.0, 0.0, 0.0),
        torque_limit=(np.inf, np.inf, np.inf),
        vibration=(0.0, 70.0),
    ):
        self.J, self.Ta, self.td = np.asarray(J, float), np.broadcast_to(np.asarray(Ta, float), (3,)), float(td)
        self.tau_d = np.asarray(tau_d, float)
        self.amp, self.freq, self.phase = (np.asarray(v, float) for v in (amp, freq, phase))
        self.period, self.noise = float(period), noise
        self.J_nom = self.J if J_nom is None else np.asarray(J_nom, float)
        self.gains = tuple(np.asarray(v, float) for v in (angle_kp, rate_kp, rate_ki))
        self.rng = np.random.default_rng(seed)
        self.reference = reference
        self.damping, self.torque_limit = np.asarray(damping, float), np.asarray(torque_limit, float)
        self.vibration = vibration

    def rhs(self, t, y, u_delayed):
        phi, theta = y[0], y[1]
        p, q, r = y[3], y[4], y[5]
        J = self.J
        sphi, cphi = math.sin(phi), math.cos(phi)
        dTheta = [
            p + (q * sphi + r * cphi) * math.tan(theta),
            q * cphi - r * sphi,
            (q * sphi + r * cphi) / math.cos(theta),
        ]
        tau = y[6:9]
        ext = self.tau_d + self.amp * np.sin(2 * math.pi * self.freq * t + self.phase)
        coupling = np.array([(J[1] - J[2]) * q * r, (J[2] - J[0]) * p * r, (J[0] - J[1]) * p * q])
        domega = (np.clip(tau, -self.torque_limit, self.torque_limit) + coupling + ext - self.damping * y[3:6]) / J
        return np.concatenate([dTheta, domega, (u_delayed - tau) / self.Ta])

    def fly(self, T: float, rtol=1e-9, atol=1e-11) -> dict:
        """Fly T seconds; the log as a flight controller records it at every sample: the noisy
        angles and rates it read, the command it computed, the reference."""
        h, n = self.period, int(round(T / self.period))
        kp, kr, ki = self.gains
        y = np.zeros(9)
        integ = np.zeros(3)
        cmds, log = [], {k: [] for k in ("t", "Theta", "omega", "u", "Theta_d")}
        for k in range(n + 1):
            t = k * h
            Th = y[0:3] + self.rng.normal(0, self.noise[0], 3)
            om = y[3:6] + self.rng.normal(0, self.noise[1], 3)
            om += self.vibration[0] * math.sin(2 * math.pi * self.vibration[1] * t) * np.array([1.0, -0.8, 0.5])
            ref = self.reference(t)
            e = ref - Th
            e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
            rate_err = kp * e - om
            integ += h * rate_err
            u = self.J_nom * (kr * rate_err + ki * integ)
            if k == 0:
                y[6:9] = u  # at rest on the first command
            cmds.append(u)
            for key, v in zip(log, (t, Th, om, u, ref)):
                log[key].append(v)
            if k == n:
                break
            # the delayed command changes at j h + td inside [t, t + h)
            cuts = {t, t + h}
            j0 = math.floor((t - self.td) / h + 1e-9)
            for j in (j0, j0 + 1):
                c = j * h + self.td
                if t + 1e-12 < c < t + h - 1e-12:
                    cuts.add(c)
            cuts = sorted(cuts)
            for a, b in zip(cuts[:-1], cuts[1:]):
                j = math.floor((0.5 * (a + b) - self.td) / h)
                ud = cmds[max(j, 0)]
                sol = solve_ivp(
                    lambda s, z, ud=ud: self.rhs(s, z, ud), (a, b), y, method="DOP853", rtol=rtol, atol=atol
                )
                if not sol.success:
                    raise RuntimeError(sol.message)
                y = sol.y[:, -1]
        return {k: np.asarray(v) for k, v in log.items()}


def write_log_csv(path, log: dict, rates: bool = True, reference: bool = True) -> None:
    """A log of ``SampledFlight.fly`` as tuning/identify.py reads it."""
    cols = ["t", "phi", "theta", "psi"] + (["p", "q", "r"] if rates else []) + ["u_phi", "u_theta", "u_psi"]
    cols += ["phi_d", "theta_d", "psi_d"] if reference else []
    parts = [log["t"][:, None], log["Theta"]] + ([log["omega"]] if rates else []) + [log["u"]]
    parts += [log["Theta_d"]] if reference else []
    data = np.concatenate(parts, 1)
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for row in data:
            f.write(",".join(repr(float(v)) for v in row) + "\n")
