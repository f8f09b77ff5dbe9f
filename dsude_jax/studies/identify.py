"""Identify an airframe from a flight log: J, Ta, td and the disturbance torques, by least squares.

The model is the simulator's plant and actuator, eqs. (1), (2) and (5), driven
open loop by the logged commands (held between samples), so the loop that flew
the log may be any controller:

    Ta tau_dot = -tau + u(t - td)                        (5)
    omega_dot  = b * tau + d + d_s(t) + coupling/J       (2), b = 1/J, d = tau_d/J
    Theta_dot  = E(Theta) omega                          (1)

with ``d_s(t) = alpha sin(2 pi f t) + beta cos(2 pi f t)`` the sinusoidal torque
(per axis, over J). Commands normalised to -1..1 (a PX4 log) make ``b`` the
torque scale over J: from such a log J and the torque scale cannot be told apart,
only their ratio, and J comes from the user (``J_known``).

A whole-flight open-loop simulation drifts (a double integrator driven by the
model's error), so the log is cut into segments (``segment`` seconds) that each
start from a free initial state, Theta and omega, fitted with the physical
parameters (multiple shooting); the actuator's torque is the exact response of
(5) to the held commands over the whole log, started at the first command. The
residuals are the angle and, where logged, rate errors at the logged times
(interpolated on the simulation grid), each over its own noise level, which a
first fit estimates (its residual RMS) and a second uses.

The fit is Levenberg-Marquardt on the residuals' Jacobian (forward mode, float64),
with the dead time scanned over the dead-time grid (``td_step``: the simulator's
ring buffer holds whole steps; the airframe file's ``uncertainty.td.step``): a
short fit at every grid value, the full fit at the best. Uncertainty:

- J, Ta and the torques: the covariance (J^T J)^-1 of the normalised residuals,
  the segments' initial states marginalised out; positive parameters (J, Ta, f)
  are fitted as logs, so their standard error is relative. It assumes white
  residuals: where the model's error is correlated in time it is too small.
- td: the profile of the cost over the grid, the values within
  chi2_min + 3.84 (95%).

Where the residuals are not white (Ljung-Box), the model lacks something the airframe has; the
intervals then come from the segment sandwich, and two terms for what real frames have are
tried (``NUISANCES``, ``_with_nuisance``), each kept where it lowers the cost beyond chance: a
rate damping per axis, -kappa omega in (2) (kappa = c / J), and a torque limit per axis, the
actuator's torque clipped to +-L in (2). Left out, a real frame's aerodynamic damping biases J
high and Ta low, and a rotor at its limit J high, in every segment alike: no interval built
from the segments' spread holds such a bias.

A parameter is ``determined`` when its 95% interval is narrower than
``RELATIVE_LIMIT`` (relative) or ``TORQUE_LIMIT`` (the torques, in angular
acceleration), the td profile has its 95% set within ``TD_LIMIT`` of the
estimate and away from the scan's ends. An undetermined parameter is reported
as such and left to the airframe file's defaults by ``airframe_tables``; a
sinusoid whose amplitude is within three standard errors of zero is "not detected".
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..flightlog import FlightLog
from ..model.plant import THETA_LIMIT, euler_rates, gyroscopic
from ..sim.integrators import TABLEAUS, rk_step
from ..validation import DSUDEInputError

AXES = ("phi", "theta", "psi")
RELATIVE_LIMIT = 0.5  # a positive parameter is determined when its 95% interval is within x 1/1.5 .. x 1.5
TORQUE_LIMIT = 0.2  # [rad/s^2] ... and a torque over J within +-0.2 rad/s^2
TD_LIMIT = 0.5  # ... and td's 95% set within +-50% of the estimate (at least one grid step)
Z95 = 1.96
CHI2_95 = 3.84  # one degree of freedom
# The residuals' whiteness: Ljung-Box's Q over WHITE_LAGS lags per signal and axis, over the
# lags (1 on average for white noise). Above WHITE_LIMIT (chi^2 with 20 degrees of freedom
# beyond 2.6 x 20: p < 1e-4 for one series) what the fit leaves is not the sensors' noise.
WHITE_LAGS = 20
WHITE_LIMIT = 2.6
NUISANCE_CHI2 = 16.27  # chi^2 with 3 degrees of freedom at p = 1e-3: a nuisance term's cost reduction


class LogGrid:
    """A log on the simulation grid: held commands, segments, the measurements' grid positions."""

    def __init__(self, log: FlightLog, dt: float, segment: float, J_known=None):
        a, b = log.span
        self.log, self.dt, self.t0 = log, dt, a
        K = int(math.floor((b - a) / dt + 1e-9))
        L = max(int(round(segment / dt)), 1)
        S = max(int(math.ceil(K / L)), 1)
        self.K, self.L, self.S = K, L, S
        tg = a + dt * np.arange(S * L)
        # the command held from its sample to the next (what a zero-order-hold output does)
        iu = np.clip(np.searchsorted(log.t_u, tg + 1e-9 * dt, side="right") - 1, 0, len(log.t_u) - 1)
        self.u = log.u[iu]
        self.normalised = log.normalised
        self.J_known = None if J_known is None else np.asarray(J_known, float)
        self.meas = []  # (name, segment, index within it, fraction to the next grid point, values, rows)
        sets = [("angle", log.t, log.Theta)] + ([("rate", log.t_omega, log.omega)] if log.omega is not None else [])
        for name, t, x in sets:
            keep = (t >= a) & (t <= a + K * dt)
            t, x = t[keep], x[keep]
            pos = (t - a) / dt
            k = np.clip(np.floor(pos).astype(int), 0, S * L - 1)
            s = np.minimum(k // L, S - 1)
            self.meas.append((name, s, k - s * L, pos - k, x))
        # the segments' measured starts: the initial guess of their free states
        self.Theta0 = np.stack([_interp(log.t, log.Theta, a + s * L * dt) for s in range(S)])
        if log.omega is not None:
            self.omega0 = np.stack([_interp(log.t_omega, log.omega, a + s * L * dt) for s in range(S)])
        else:  # body rates from the angles' slope (eq. (1) inverted at small angles is Theta_dot)
            slope = np.gradient(log.Theta, log.t, axis=0)
            self.omega0 = np.stack([_interp(log.t, slope, a + s * L * dt) for s in range(S)])

    @property
    def n_residuals(self) -> int:
        return sum(3 * len(m[4]) for m in self.meas)


def _interp(t, x, at):
    return np.array([np.interp(at, t, x[:, i]) for i in range(x.shape[1])])


# ---------------------------------------------------------------- parameters

GLOBAL_BASE = ("log_b", "log_Ta", "d")  # (3,), (), (3,)
GLOBAL_SINE = ("alpha", "beta", "log_f")  # (3,) each
GLOBAL_DAMPING = ("kappa",)  # (3,): rate damping over J [1/s]
GLOBAL_LIMIT = ("log_L",)  # (3,): the torque the rotors deliver at most, in the commands' unit


def _sizes(sine: bool, damping: bool = False, limit: bool = False):
    names = GLOBAL_BASE + (GLOBAL_SINE if sine else ()) + (GLOBAL_DAMPING if damping else ())
    names += GLOBAL_LIMIT if limit else ()
    return names, {n: (1 if n == "log_Ta" else 3) for n in names}


def _split(x, sine: bool, S: int, damping: bool = False, limit: bool = False):
    names, size = _sizes(sine, damping, limit)
    out, i = {}, 0
    for n in names:
        out[n] = x[i : i + size[n]] if size[n] > 1 else x[i]
        i += size[n]
    out["Theta0"] = x[i : i + 3 * S].reshape(S, 3)
    out["omega0"] = x[i + 3 * S : i + 6 * S].reshape(S, 3)
    return out


def n_global(sine: bool, damping: bool = False, limit: bool = False) -> int:
    return sum(_sizes(sine, damping, limit)[1].values())


def simulate(x, N, pb: LogGrid, sine: bool, damping: bool = False, limit: bool = False):
    """States (Theta, omega) at the grid points of every segment, (S, L + 1, 6), for parameters x
    and a dead time of N grid steps; ``damping``: with the rate-damping nuisance -kappa omega;
    ``limit``: the actuator's torque clipped to +-L (a rotor at its limit, the command beyond it)."""
    p = _split(x, sine, pb.S, damping, limit)
    dt, L, S = pb.dt, pb.L, pb.S
    b, Ta, d = jnp.exp(p["log_b"]), jnp.exp(p["log_Ta"]), p["d"]
    u = jnp.asarray(pb.u)
    k = jnp.arange(S * L)
    ud = u[jnp.maximum(k - N, 0)]  # before the log the drone flew on its first command
    a = jnp.exp(-dt / Ta)

    def act(tau, uk):  # eq. (5), exact over a step with the command held
        return a * tau + (1 - a) * uk, tau

    _, tau = jax.lax.scan(act, ud[0], ud)  # torque at every step's start
    J = (1.0 / b) if pb.J_known is None else jnp.asarray(pb.J_known)
    t = dt * k

    def accel(omega, tau_t, tt):  # eq. (2) over J, the torque scale b (1 / J, or fitted with J given)
        if limit:
            tau_t = jnp.clip(tau_t, -jnp.exp(p["log_L"]), jnp.exp(p["log_L"]))
        out = b * tau_t + d + gyroscopic(J, omega) / J
        if sine:
            w = 2 * jnp.pi * jnp.exp(p["log_f"])
            out = out + p["alpha"] * jnp.sin(w * tt) + p["beta"] * jnp.cos(w * tt)
        if damping:
            out = out - p["kappa"] * omega
        return out

    def step(y, inp):
        tau0, uk, tt = inp
        # tau over the step, exactly: uk + (tau0 - uk) exp(-s / Ta)
        tau_at = lambda s: uk + (tau0 - uk) * jnp.exp(-s / Ta)  # noqa: E731

        def f(y, s):
            Th, om = y[:3], y[3:]
            return jnp.concatenate([euler_rates(Th, om, THETA_LIMIT), accel(om, tau_at(s), tt + s)])

        y1 = rk_step(TABLEAUS["rk4"], f, y, dt)
        return y1, y1

    def segment(y0, tau_s, u_s, t_s):
        _, ys = jax.lax.scan(step, y0, (tau_s, u_s, t_s))
        return jnp.concatenate([y0[None], ys])

    y0 = jnp.concatenate([p["Theta0"], p["omega0"]], 1)
    return jax.vmap(segment)(y0, tau.reshape(S, L, 3), ud.reshape(S, L, 3), t.reshape(S, L))


def residuals(x, N, pb: LogGrid, sine: bool, sigma, damping: bool = False, limit: bool = False):
    """Angle and rate errors at the logged times over their noise levels (sigma: angle, rate)."""
    ys = simulate(x, N, pb, sine, damping, limit)
    out = []
    for (name, s, i, frac, meas), sg in zip(pb.meas, sigma):
        cols = slice(0, 3) if name == "angle" else slice(3, 6)
        f = jnp.asarray(frac)[:, None]
        sim = (1 - f) * ys[s, i, cols] + f * ys[s, i + 1, cols]
        e = sim - meas
        if name == "angle":  # psi may cross +-pi between the measurement and the simulation
            e = (e + jnp.pi) % (2 * jnp.pi) - jnp.pi
        out.append((e / sg).reshape(-1))
    return jnp.concatenate(out)


# ---------------------------------------------------------------- the fit


@dataclass
class Estimate:
    name: str
    value: float
    std: float  # standard error, in the parameter's unit (relative for "relative")
    relative: bool
    lo: float
    hi: float
    determined: bool
    unit: str = ""
    why: str = ""


@dataclass
class Fit:
    """The identification's result: estimates with their uncertainty and what the log determines."""

    estimates: dict
    td_profile: tuple  # (td grid [s], chi2)
    sigma: tuple  # the residuals' noise levels (angle [rad], rate [rad/s])
    rms: dict  # residual RMS per signal and axis
    condition: float  # condition number of the physical parameters' normalised information matrix
    segments: int
    segment: float  # [s] the segments' length
    dt: float
    normalised: bool
    J_known: tuple | None
    x: np.ndarray = field(repr=False)
    N: int = 0
    sine: bool = False
    iterations: int = 0
    notes: list = field(default_factory=list)
    whiteness: dict = field(default_factory=dict)  # Ljung-Box Q / WHITE_LAGS per "signal axis"
    intervals: str = "classical"  # "classical": (J^T J)^-1; "sandwich": cluster-robust over the segments
    damping: bool = False  # the rate damping fitted (``_with_nuisance``)
    limit: bool = False  # the torque limit fitted

    @property
    def white(self) -> bool:
        """Whether the residuals pass the whiteness test (``WHITE_LIMIT``) on every signal and axis."""
        return all(q <= WHITE_LIMIT for q in self.whiteness.values())

    def undetermined(self) -> list[str]:
        """Parameters the log does not determine (a sinusoid not detected is not one of them)."""
        quiet = {f"tau_sin_{p}_{a}" for a in self.not_detected() for p in ("amp", "freq", "phase")}
        # nuisances: found or not, never a gap in the airframe
        quiet |= {f"{n}_{a}" for a in AXES for n in ("rate_damping", "torque_limit")}
        return [k for k, e in self.estimates.items() if not e.determined and k not in quiet]

    def not_detected(self) -> list[str]:
        """Axes with no sinusoidal torque: amplitude within 3 standard errors of zero."""
        return [
            a
            for a in AXES
            if f"tau_sin_amp_{a}" in self.estimates and not self.estimates[f"tau_sin_amp_{a}"].determined
        ]

    def residual_line(self) -> str:
        """What the whiteness test says of the residuals, and which intervals that gives."""
        if not self.whiteness:
            return "residuals: too few samples for the whiteness test"
        worst = sorted(self.whiteness.items(), key=lambda kv: -kv[1])
        if self.white:
            return (
                f"residuals: white (Ljung-Box Q/{WHITE_LAGS} at most {worst[0][1]:.2g}, limit {WHITE_LIMIT:g}): "
                "the sensors' noise; intervals from (J^T J)^-1"
            )
        bad = ", ".join(f"{k} {q:.3g}" for k, q in worst if q > WHITE_LIMIT)
        how = (
            f"intervals from the segment sandwich (cluster-robust over {self.segments} segments)"
            if self.intervals == "sandwich"
            else f"intervals from (J^T J)^-1, too narrow ({self.segments} segments are too few for the segment "
            "sandwich: a longer log or a shorter --segment)"
        )
        return (
            f"residuals are NOT the sensors' noise (Ljung-Box Q/{WHITE_LAGS}: {bad}; limit {WHITE_LIMIT:g}): the "
            f"model lacks something this airframe has; {how}; no sinusoid reported"
        )

    def table(self) -> str:
        rows = [f"{'parameter':>18} | {'estimate':>12} | {'95% interval':>25} | determined"]
        for e in self.estimates.values():
            rows.append(
                f"{e.name:>18} | {_g(e.value):>12} | {'[' + _g(e.lo) + ', ' + _g(e.hi) + ']':>25} | "
                + ("yes" if e.determined else f"NO: {e.why}")
                + (f" [{e.unit}]" if e.unit else "")
            )
        return "\n".join(rows)


def _g(v):
    return f"{v:.4g}" if np.isfinite(v) else str(v)


class _Jitted:
    """The residual and Jacobian functions of one problem, compiled once (N traced).

    A segment's initial state moves only that segment's residuals, so the Jacobian's
    columns for them are found together: one tangent per state component, set in every
    segment at once, and spread to the segments' own columns afterwards. G + 6 tangents, not
    G + 6 S."""

    def __init__(self, pb: LogGrid, sine: bool, damping: bool = False, limit: bool = False):
        G, S = n_global(sine, damping, limit), pb.S
        self.sine, self.damping, self.limit = sine, damping, limit
        P = G + 6 * S
        T = np.zeros((G + 6, P))
        T[np.arange(G), np.arange(G)] = 1.0
        for i in range(6):
            base = G + (3 * S if i >= 3 else 0) + i % 3
            T[G + i, base : base + 3 * S : 3] = 1.0
        seg = np.concatenate([np.repeat(m[1], 3) for m in pb.meas])
        rows = np.arange(seg.size)
        self.cols = [G + (3 * S if i >= 3 else 0) + 3 * seg + i % 3 for i in range(6)]
        self.rows, self.G, self.P = rows, G, P
        f = lambda x, N, sg: residuals(x, N, pb, sine, sg, damping, limit)  # noqa: E731
        self.r = jax.jit(f)
        self._jt = jax.jit(
            lambda x, N, sg: jax.vmap(lambda v: jax.jvp(lambda y: f(y, N, sg), (x,), (v,))[1])(jnp.asarray(T))
        )

    def j(self, x, N, sg) -> np.ndarray:
        Jt = np.asarray(self._jt(x, N, sg))
        J = np.zeros((Jt.shape[1], self.P))
        J[:, : self.G] = Jt[: self.G].T
        for i, c in enumerate(self.cols):
            J[self.rows, c] = Jt[self.G + i]
        return J


def _lm(fn: _Jitted, x, N, sigma, iterations: int, mu: float = 1e-3, tol: float = 1e-9):
    """Levenberg-Marquardt with Marquardt's diagonal scaling; returns (x, chi2, J, iterations)."""
    sg = jnp.asarray(sigma)
    r = np.asarray(fn.r(x, N, sg))
    cost = float(r @ r)
    Jm = np.asarray(fn.j(x, N, sg))
    it = 0
    while it < iterations:
        it += 1
        A = Jm.T @ Jm
        g = Jm.T @ r
        D = np.maximum(np.diag(A), 1e-12)
        improved = False
        for _ in range(12):
            try:
                dx = -np.linalg.solve(A + mu * np.diag(D), g)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            xn = x + dx
            rn = np.asarray(fn.r(xn, N, sg))
            cn = float(rn @ rn) if np.all(np.isfinite(rn)) else np.inf
            if cn < cost:
                improved = True
                done = (cost - cn) <= tol * cost
                x, r, cost = xn, rn, cn
                mu = max(mu / 3, 1e-12)
                break
            mu *= 4
        if not improved:
            break
        Jm = np.asarray(fn.j(x, N, sg))
        if done:
            break
    return x, cost, Jm, it


def _x0(pb: LogGrid, sine: bool, b0, Ta0, freq0=None):
    g = [np.log(b0), [np.log(Ta0)], np.zeros(3)]
    if sine:
        g += [np.zeros(3), np.zeros(3), np.log(freq0)]
    return np.concatenate(
        [np.asarray(v, float).reshape(-1) for v in g] + [pb.Theta0.reshape(-1), pb.omega0.reshape(-1)]
    )


def _b_guess(log: FlightLog, pb: LogGrid, J_known):
    """A start for b: J_known's (a normalised log: 1 / J, the torque scale 1) or a regression of
    the rates' slope on the commands (a long lag or delay biases it low; the fit moves it)."""
    if log.normalised:
        return 1.0 / np.asarray(J_known if J_known is not None else (0.1, 0.1, 0.1), float)
    if log.omega is not None:
        acc = np.gradient(log.omega, log.t_omega, axis=0)
        u = np.stack([np.interp(log.t_omega, log.t_u, log.u[:, i]) for i in range(3)], 1)
    else:
        acc = np.gradient(np.gradient(log.Theta, log.t, axis=0), log.t, axis=0)
        u = np.stack([np.interp(log.t, log.t_u, log.u[:, i]) for i in range(3)], 1)
    du = u - u.mean(0)
    b = (du * (acc - acc.mean(0))).sum(0) / np.maximum((du * du).sum(0), 1e-30)
    return np.clip(np.abs(b), 1.0, 1e4)


def identify(
    log: FlightLog,
    *,
    dt: float | None = None,
    segment: float = 1.0,
    td_step: float = 5e-3,
    td_max: float = 0.2,
    sinusoid: bool = True,
    nuisances: bool = True,
    J_known=None,
    Ta0: float = 0.05,
    iterations: int = 40,
    scan_iterations: int = 6,
    progress=None,
) -> Fit:
    """Fit the log (see the module docstring); ``progress(i, n)`` is called along the td scan.
    ``nuisances``: where the residuals are not white, also try a rate damping and a torque limit
    (``NUISANCES``).

    XLA's CPU multi-output fusion (``runtime.configure(cpu_flags=True)``) makes these scans,
    which stack every step's state, several times slower; tuning/identify.py leaves it off."""
    with jax.enable_x64(True):
        return _identify(
            log,
            dt,
            segment,
            td_step,
            td_max,
            (sinusoid, nuisances),
            J_known,
            Ta0,
            iterations,
            scan_iterations,
            progress,
        )


def pick_dt(log: FlightLog, td_step: float) -> float:
    """The simulation step: the largest of 5, 2.5, 1, 0.5 ms that divides td_step and is at most
    the commands' median period (the held command changes at most once per step) and, where
    the commands come at a steady rate, divides their period (it changes on the grid)."""
    d = np.diff(log.t_u)
    period = float(np.median(d))
    steady = np.ptp(d) <= 1e-6 * period + 1e-9
    whole = lambda a, b: abs(a / b - round(a / b)) < 1e-6  # noqa: E731
    for dt in (5e-3, 2.5e-3, 1e-3, 5e-4):
        if dt <= period * 1.0001 and whole(td_step, dt) and (not steady or whole(period, dt)):
            return dt
    return 5e-4


def _identify(log, dt, segment, td_step, td_max, extras, J_known, Ta0, iterations, scan_iterations, progress):
    sinusoid, nuisances = extras
    dt = pick_dt(log, td_step) if dt is None else float(dt)
    _check_grid(log, dt, segment, td_step, J_known)
    pb = LogGrid(log, dt, segment, J_known)
    notes = list(log.notes)
    hold = _command_hold(log, td_step, notes)
    grid = np.arange(0, int(round(td_max / dt)) + 1, int(round(td_step / dt)))
    fn = _Jitted(pb, False)
    x, N, sigma = _scan(fn, pb, grid, _x0(pb, False, _b_guess(log, pb, J_known), Ta0), scan_iterations, progress)
    x, cost, Jm, its = _lm(fn, x, N, sigma, iterations)
    sigma = _noise(fn, x, N, pb, sigma)
    x, cost, Jm, more = _lm(fn, x, N, sigma, iterations)
    its += more
    if sinusoid:
        fn, x, cost, Jm, _, more = _with_sinusoid(fn, pb, x, N, sigma, cost, Jm, iterations, notes)
        its += more
    fit = _td_profile(fn, grid, (x, N, cost, Jm, its), sigma, iterations, scan_iterations)
    fn, fit, r, white = _mismatch(fn, pb, grid, fit, sigma, nuisances, iterations, scan_iterations, notes)
    x, N, cost, Jm, its, chi2 = fit
    not_white = any(q > WHITE_LIMIT for q in white.values())
    robust = _sandwich(Jm, r, fn, pb) if not_white else None
    if robust is not None:  # td's profile threshold grows with the residuals' dispersion
        _profile_out(fn, x, grid, chi2, sigma, robust[1] * CHI2_95, scan_iterations)
    est, cond = _estimates(x, Jm, fn, pb, J_known, grid * dt, chi2, N * dt, td_step, hold, notes, robust, not_white)
    rms = {
        name: tuple(float(v) for v in np.sqrt(((e * sg) ** 2).mean(0))) for (name, e), sg in zip(_signals(r, pb), sigma)
    }
    return Fit(
        est,
        (tuple(grid * dt), tuple(float(c) for c in chi2)),
        tuple(float(s) for s in sigma),
        rms,
        cond,
        pb.S,
        pb.L * dt,
        dt,
        log.normalised,
        None if J_known is None else tuple(float(v) for v in J_known),
        x,
        N,
        fn.sine,
        its,
        notes,
        white,
        "classical" if robust is None else "sandwich",
        fn.damping,
        fn.limit,
    )


def _mismatch(fn, pb: LogGrid, grid, fit, sigma, nuisances: bool, iterations: int, scan_iterations: int, notes):
    """The fit's residuals and their whiteness (``_whiteness``); where they are not white and
    ``nuisances``, the fit with a rate damping, then with a torque limit, each kept where it
    lowers the cost beyond chance (``_with_nuisance``), td's profile again with what was kept.
    Returns (fn, fit, residuals, whiteness)."""
    x, N, cost, Jm, its, chi2 = fit
    r = np.asarray(fn.r(x, N, jnp.asarray(sigma)))
    white = _whiteness(r, pb)
    if not nuisances or all(q <= WHITE_LIMIT for q in white.values()):
        return fn, fit, r, white
    kept = False
    for what in NUISANCES:
        fd, xd, cd, Jd, more = _with_nuisance(what, fn, pb, x, N, sigma, cost, Jm, iterations, notes)
        its += more
        if fd is not None:
            fn, x, cost, Jm, kept = fd, xd, cd, Jd, True
    if not kept:
        return fn, (x, N, cost, Jm, its, chi2), r, white
    fit = _td_profile(fn, grid, (x, N, cost, Jm, its), sigma, iterations, scan_iterations)
    r = np.asarray(fn.r(fit[0], fit[1], jnp.asarray(sigma)))
    return fn, fit, r, _whiteness(r, pb)


def _check_grid(log, dt: float, segment: float, td_step: float, J_known) -> None:
    """The fit's grid against the log and the dead-time step, before anything compiles."""
    ratio = td_step / dt
    if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
        raise DSUDEInputError(f"td_step = {td_step:g} s: must be a whole multiple of dt = {dt:g} s")
    if segment < 10 * dt:
        raise DSUDEInputError(f"segment = {segment:g} s: must be at least 10 steps of dt = {dt:g} s")
    if log.normalised and J_known is None:
        raise DSUDEInputError(
            f"{log.source}: the commands are normalised, so J cannot be told from the torque scale; give J (--J)"
        )


def _scan(fn, pb: LogGrid, grid, x0, scan_iterations: int, progress):
    """The noise levels at a middle dead time, then short fits over the td grid with them:
    (the best fit's x, its td in grid steps, the noise levels)."""
    sigma = (math.radians(0.1), math.radians(0.5))
    x1, _, _, _ = _lm(fn, x0, int(grid[len(grid) // 3]), sigma, scan_iterations)
    sigma = _noise(fn, x1, int(grid[len(grid) // 3]), pb, sigma)
    chi2 = np.empty(len(grid))
    fits = []
    for i, N in enumerate(grid):
        xi, c, _, _ = _lm(fn, x1, int(N), sigma, scan_iterations)
        chi2[i] = c
        fits.append(xi)
        if progress:
            progress(i + 1, len(grid))
    best = int(np.argmin(chi2))
    return fits[best], int(grid[best]), sigma


def _with_sinusoid(fn, pb: LogGrid, x, N: int, sigma, cost, Jm, iterations: int, notes: list):
    """The fit with a sinusoidal torque at the matched filter's best frequency, where it lowers
    the cost: (fn, x, cost, Jm, sine, iterations)."""
    f0 = _sine_start(fn, x, N, pb, sigma, Jm)
    if f0 is None:
        return fn, x, cost, Jm, False, 0
    fs = _Jitted(pb, True)
    xs0 = np.concatenate([x[:7], np.zeros(6), np.log(f0), x[7:]])
    xs, cs, Js, its = _lm(fs, xs0, N, sigma, iterations)
    if cs < cost:
        return fs, xs, cs, Js, True, its
    notes.append("a sinusoid at the matched filter's best frequency did not lower the cost")
    return fn, x, cost, Jm, False, its


# What the model lacks that a real airframe often has, in the order the fit tries them: a rate
# damping per axis (-kappa omega in eq. (2): the aerodynamic damping of the rotors' inflow,
# which left out biases J high and Ta low), and a torque limit per axis (the rotors at their
# limit while the log records the command beyond it, which left out biases J high).
NUISANCES = ("damping", "limit")
_NUISANCE_TEXT = {
    "damping": "a rate damping (-c omega, which the simulator does not model)",
    "limit": "a torque limit (the actuator's torque clipped, the logged command beyond it)",
}


def _with_nuisance(what: str, fn, pb: LogGrid, x, N: int, sigma, cost, Jm, iterations: int, notes: list):
    """The fit with ``what`` (of ``NUISANCES``) added, where it lowers the cost by more than
    chance would (chi-squared with 3 degrees of freedom at p = 1e-3, 16.3, times the segment
    sandwich's dispersion: the residuals are not white here, and correlated residuals lower
    any cost by more than white ones would): (fn, x, cost, Jm, iterations), fn None where it
    does not. The torque limit starts at the commands' 95th percentile per axis: from there
    its gradient reaches both ways (a limit above every torque has none)."""
    text = _NUISANCE_TEXT[what]
    robust = _sandwich(Jm, np.asarray(fn.r(x, N, jnp.asarray(sigma))), fn, pb)
    if robust is None:  # correlated residuals lower a cost by more than chi^2 says, and by how much is unknown
        notes.append(
            f"{text} not tried: {pb.S} segments are too few to tell it from chance "
            "(a longer log or a shorter --segment)"
        )
        return None, x, cost, None, 0
    disp = robust[1]
    fd = _Jitted(pb, fn.sine, **{**dict(damping=fn.damping, limit=fn.limit), what: True})
    G = fn.G
    start = np.zeros(3) if what == "damping" else np.log(np.maximum(np.quantile(np.abs(pb.u), 0.95, axis=0), 1e-9))
    xd, cd, Jd, its = _lm(fd, np.concatenate([x[:G], start, x[G:]]), N, sigma, iterations)
    if cost - cd > NUISANCE_CHI2 * disp:
        notes.append(
            f"{text} lowered the cost by {cost - cd:.4g} ({(cost - cd) / disp:.3g} after the residuals' dispersion "
            f"{disp:.3g}): it is fitted, and J and Ta are given with it"
        )
        return fd, xd, cd, Jd, its
    notes.append(f"{text} did not lower the cost beyond chance: not fitted")
    return None, x, cost, None, its


def _td_profile(fn, grid, fit, sigma, iterations: int, scan_iterations: int):
    """td's profile at the final model and noise levels: short refits walking out from the
    estimate until the cost is well past the 95% level; a lower cost on the way moves the
    estimate there (the scan's short fits may rank neighbours wrongly). Returns the fit
    (x, N, cost, Jm, iterations) and the profile (chi2 over the grid, NaN where not reached)."""
    x, N, cost, Jm, its = fit
    for _ in range(6):
        chi2 = np.full(len(grid), np.nan)
        i0 = int(np.searchsorted(grid, N))
        chi2[i0] = cost
        moved = None
        for direction in (-1, 1):
            i = i0 + direction
            while 0 <= i < len(grid):
                chi2[i] = _lm(fn, x, int(grid[i]), sigma, scan_iterations)[1]
                if chi2[i] < cost * (1 - 1e-9) and (moved is None or chi2[i] < chi2[moved]):
                    moved = i
                if chi2[i] > (cost if moved is None else chi2[moved]) + 10 * CHI2_95:
                    break
                i += direction
        if moved is None:
            break
        N = int(grid[moved])
        x, cost, Jm, more = _lm(fn, x, N, sigma, iterations)
        its += more
    return x, N, cost, Jm, its, chi2


def _signals(r, pb: LogGrid) -> list:
    """The residual vector ``r`` split by signal, in ``pb.meas``'s order: (name, (n, 3) in time order)."""
    out, i = [], 0
    for name, *_rest, meas in pb.meas:
        out.append((name, r[i : i + meas.size].reshape(-1, 3)))
        i += meas.size
    return out


def _whiteness(r, pb: LogGrid) -> dict:
    """Ljung-Box's statistic over ``WHITE_LAGS`` lags, over the lags, of each signal's residual
    per axis in time order: about 1 where the residuals are white noise."""
    out, m = {}, WHITE_LAGS
    for name, e in _signals(r, pb):
        n = len(e)
        for a, ax in enumerate(AXES):
            x = e[:, a] - e[:, a].mean()
            v = float(x @ x)
            if n <= 2 * m or v == 0.0:
                continue
            rho = np.array([float(x[:-k] @ x[k:]) / v for k in range(1, m + 1)])
            out[f"{name} {ax}"] = float(n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, m + 1))) / m)
    return out


def _sandwich(Jm, r, fn: _Jitted, pb: LogGrid):
    """The physical parameters' cluster-robust covariance over the segments (each segment one
    cluster: the residuals may be correlated within it and the model wrong), and the
    dispersion (the median ratio of its variances to the classical ones, at least 1); None
    where there are too few segments for it (no more than the parameters)."""
    G, S = fn.G, pb.S
    if S <= G:
        return None
    seg = np.concatenate([np.repeat(m[1], 3) for m in pb.meas])
    A = Jm.T @ Jm
    cov = np.linalg.pinv(A, hermitian=True)
    g = np.stack([Jm[seg == k, :].T @ r[seg == k] for k in range(S)])  # each segment's score
    meat = g.T @ g * (S / (S - 1))
    robust = (cov @ meat @ cov)[:G, :G]
    ratio = np.diag(robust) / np.maximum(np.diag(cov)[:G], 1e-300)
    return robust, max(float(np.median(ratio)), 1.0)


def _profile_out(fn, x, grid, chi2, sigma, limit, iterations) -> None:
    """td's profile filled out from its minimum, each way, until the cost is ``limit`` past it."""
    i0 = int(np.nanargmin(chi2))
    for direction in (-1, 1):
        i = i0 + direction
        while 0 <= i < len(grid):
            if np.isnan(chi2[i]):
                chi2[i] = _lm(fn, x, int(grid[i]), sigma, iterations)[1]
            if chi2[i] > chi2[i0] + limit:
                break
            i += direction


def _noise(fn, x, N, pb: LogGrid, sigma):
    """Each signal's noise level: the RMS of its residual (at least 1e-6)."""
    r = np.asarray(fn.r(x, N, jnp.asarray(sigma)))
    out = [max(float(np.sqrt(np.mean((e * sg) ** 2))), 1e-6) for (_, e), sg in zip(_signals(r, pb), sigma)]
    return tuple(out) + sigma[len(out) :]


def _sine_columns(pb: LogGrid, sigma, freq: float) -> np.ndarray:
    """(n, 6) residual columns of a sinusoidal torque at ``freq`` [Hz] per axis, its sine then
    its cosine amplitude (over J), in the linearised model: a rate error is the torque's
    integral since its segment's start, an angle error the double integral (small angles, no
    coupling). Residual order and scaling as ``residuals``."""
    w = 2 * math.pi * freq
    cols = []
    for (name, s, i, frac, _), sg in zip(pb.meas, sigma):
        ts = pb.t0 + s * pb.L * pb.dt
        t = ts + (i + frac) * pb.dt
        if name == "rate":
            a = (np.cos(w * ts) - np.cos(w * t)) / w
            b = (np.sin(w * t) - np.sin(w * ts)) / w
        else:
            a = np.cos(w * ts) * (t - ts) / w - (np.sin(w * t) - np.sin(w * ts)) / w**2
            b = (np.cos(w * ts) - np.cos(w * t)) / w**2 - np.sin(w * ts) * (t - ts) / w
        block = np.zeros((len(t), 3, 6))
        for ax in range(3):
            block[:, ax, ax], block[:, ax, 3 + ax] = a / sg, b / sg
        cols.append(block.reshape(-1, 6))
    return np.concatenate(cols)


def _sine_start(fn, x, N, pb: LogGrid, sigma, Jm, band=(0.1, 20.0)):
    """Per axis, the frequency [Hz] at which a sinusoidal torque would lower the fit's cost
    most, or None if no axis's best lowers it by 25 (chi-squared units) and by 4x its median
    over the frequencies; an axis without one takes the mean of those with.

    A matched filter through the model: at the fit (J^T r = 0), adding the columns C of a
    sinusoid's two amplitudes (``_sine_columns``) with the other parameters refitted lowers
    the cost by g^T (C^T (I - P) C)^-1 g, g = C^T r, P the projection on the fit's Jacobian.
    Unlike the residual's spectrum it sees a slow sinusoid that the segments' restarts
    absorb in part. The frequencies: from 1.5 periods per log to 0.4 of the measurements'
    Nyquist frequency (an aliased peak is no torque the model can fit), at half the log's
    frequency resolution, where the refit's basin reaches."""
    t = pb.log.t_omega if pb.meas[-1][0] == "rate" else pb.log.t
    span = pb.K * pb.dt
    top = min(band[1], 0.2 / float(np.median(np.diff(t))))
    freqs = np.arange(max(band[0], 1.5 / span), top, 0.5 / span)
    if len(freqs) < 3:
        return None
    r = np.asarray(fn.r(x, N, jnp.asarray(sigma)))
    Q, _ = np.linalg.qr(Jm)
    red = np.zeros((len(freqs), 3))
    for k, f in enumerate(freqs):
        C = _sine_columns(pb, sigma, float(f))
        C = C - Q @ (Q.T @ C)
        for a in range(3):
            c = C[:, [a, 3 + a]]
            g = c.T @ r
            try:
                red[k, a] = float(g @ np.linalg.solve(c.T @ c, g))
            except np.linalg.LinAlgError:
                pass
    best = red.argmax(0)
    peak = red[best, np.arange(3)]
    strong = (peak > 25.0) & (peak > 4 * np.median(red, 0))
    if not strong.any():
        return None
    f0 = freqs[best]
    return np.where(strong, f0, f0[strong].mean())


def _command_hold(log: FlightLog, td_step: float, notes: list) -> float:
    """How far apart the logged commands are [s] where that limits td (0 where it does not), with
    a note that says so. The fit holds each logged command until the next; where the commands
    are logged slower than the measurements, or by an autopilot (normalised: its rate loop runs
    faster than it logs), the commands between two samples are unknown, and a dead time is
    placed no closer than half that period."""
    period = float(np.median(np.diff(log.t_u)))
    meas = min(float(np.median(np.diff(t))) for t in (log.t, log.t_omega) if t is not None)
    if period <= td_step * (1 + 1e-6) or not (log.normalised or period > 1.5 * meas):
        return 0.0
    notes.append(
        f"the commands are logged at {1 / period:.3g} Hz (every {period * 1e3:.3g} ms), slower than the "
        f"{td_step * 1e3:g} ms dead-time grid: the log places td no closer than about +-{period * 500:.3g} ms, "
        "and td's interval is widened by that (the other intervals take the logged commands as held between "
        "samples, and may be too narrow)"
    )
    return period


def _estimates(x, Jm, fn, pb: LogGrid, J_known, td_grid, chi2, td, td_step, hold, notes, robust, not_white):
    """Estimates with standard errors (the physical parameters' block of (J^T J)^-1, the
    segments' states marginalised) and the determined flags; td's interval widened by half the
    command log's period ``hold`` where it limits td (``_command_hold``).

    Where the residuals are not white (``not_white``) and ``robust`` = (the segment sandwich's
    covariance, its dispersion) is given (``_sandwich``): each variance is the larger of the
    two, td's profile threshold is scaled by the dispersion and its interval is at least a grid
    step each way (mismatch can move the profile's minimum by a step and leave its 95% set that
    step alone), and no sinusoid is reported (a
    sinusoid cannot be told from what the model lacks: damping, saturation, flexible modes
    leave torques at the manoeuvre's own frequencies). The nuisances where fitted
    (``_nuisance_estimates``)."""
    sine, damping, G = fn.sine, fn.damping, fn.G
    cov_g, var, cond = _covariance(Jm, G, robust)
    p = _split(x, sine, pb.S, damping, fn.limit)
    std = _split(np.concatenate([np.sqrt(var), np.zeros(len(x) - G)]), sine, pb.S, damping, fn.limit)
    est = {}
    b, sb = np.exp(p["log_b"]), std["log_b"]
    Jk = None if J_known is None else np.asarray(J_known, float)
    for i, ax in enumerate(AXES):
        if pb.normalised:
            scale = b[i] * Jk[i]
            est[f"torque_scale_{ax}"] = _positive(f"torque_scale_{ax}", scale, sb[i], "N m per unit")
        else:
            est[f"J_{ax}"] = _positive(f"J_{ax}", 1.0 / b[i], sb[i], "kg m^2")
    est["Ta"] = _positive("Ta", float(np.exp(p["log_Ta"])), float(std["log_Ta"]), "s")
    J_of = (1.0 / b) if not pb.normalised else Jk
    for i, ax in enumerate(AXES):
        est[f"tau_d_{ax}"] = _additive(f"tau_d_{ax}", p["d"][i], std["d"][i], J_of[i], "N m")
    if sine:
        for i in range(3):
            est.update(_sine_estimates(i, p, std, cov_g, J_of[i], not_white))
    peak = _torque_peak(pb, float(np.exp(p["log_Ta"])), int(round(td / pb.dt))) if fn.limit else None
    est.update(_nuisance_estimates(fn, p, std, b * J_of, J_of, peak))
    est["td"] = _td_estimate(td_grid, chi2, td, td_step, hold, robust, not_white)
    if cond > 1e8:
        notes.append(f"the physical parameters' normalised information matrix has condition number {cond:.3g}")
    return est, cond


def _torque_peak(pb: LogGrid, Ta: float, N: int) -> np.ndarray:
    """The largest actuator torque per axis, in the commands' unit: eq. (5)'s response to the
    held commands delayed N grid steps, as ``simulate`` drives the plant with it."""
    ud = pb.u[np.maximum(np.arange(len(pb.u)) - N, 0)]
    a, tau, peak = math.exp(-pb.dt / Ta), ud[0].copy(), np.abs(ud[0])
    for uk in ud:
        tau = a * tau + (1 - a) * uk
        peak = np.maximum(peak, np.abs(tau))
    return peak


def _nuisance_estimates(fn, p: dict, std: dict, scale, J_of, tau_max) -> dict:
    """The rate damping c = kappa J per axis [N m s/rad], "determined" where above 3 standard
    errors (a negative one is no damping a frame has: other mismatch), and the torque limit per
    axis [N m] (``scale``: N m per unit command), "determined" where its 95% interval lies below
    the largest actuator torque ``tau_max`` (in the commands' unit): some torque reaches it."""
    est = {}
    for i, ax in enumerate(AXES if fn.damping else ()):
        c, sc = float(p["kappa"][i] * J_of[i]), float(std["kappa"][i] * J_of[i])
        why = "" if c > 3 * sc else "not detected (within 3 standard errors of 0)"
        why = "negative: no damping a frame has, other mismatch" if c < -3 * sc else why
        est[f"rate_damping_{ax}"] = Estimate(
            f"rate_damping_{ax}", c, sc, False, c - Z95 * sc, c + Z95 * sc, not why, "N m s/rad", why
        )
    for i, ax in enumerate(AXES if fn.limit else ()):
        L = float(np.exp(p["log_L"][i]))
        e = _positive(f"torque_limit_{ax}", L * float(scale[i]), float(std["log_L"][i]), "N m")
        if not e.hi < tau_max[i] * float(scale[i]):
            e.determined, e.why = False, "not detected (no torque reaches it)"
        est[e.name] = e
    return est


def _covariance(Jm, G: int, robust):
    """The physical parameters' covariance (the first ``G``; the segments' states eliminated),
    their variances (inf where the data barely see them) and the normalised information's
    condition number; with ``robust`` (the sandwich's covariance) each variance the larger."""
    A = Jm.T @ Jm
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    As = A / d[:, None] / d[None, :]
    w, V = np.linalg.eigh(As)
    keep = w > w.max() * 1e-13
    cov = (V[:, keep] / w[keep]) @ V[:, keep].T / d[:, None] / d[None, :]
    # the physical parameters' information with the segments' states eliminated (Schur complement)
    Ag = A[:G, :G]
    if np.all(np.isfinite(cov[:G, :G])):
        try:
            Ag = np.linalg.inv(cov[:G, :G])
        except np.linalg.LinAlgError:  # a direction no residual sees: the pseudo-inverse's
            Ag = np.linalg.pinv(cov[:G, :G], hermitian=True)
    dg = np.sqrt(np.maximum(np.diag(Ag), 1e-300))
    ev = np.linalg.eigvalsh(Ag / dg[:, None] / dg[None, :])
    cond = float(ev.max() / max(ev.min(), 1e-300))
    # a direction the data barely see gives a variance the pseudo-inverse caps (or drops, to
    # zero): a parameter with a share in it is undetermined
    var = np.diag(cov)[:G].copy()
    cov_g = cov[:G, :G]
    if robust is not None:
        extra = np.maximum(var - np.diag(robust[0]), 0.0)
        cov_g = robust[0] + np.diag(extra)
        var = np.diag(cov_g).copy()
    var[~np.isfinite(var)] = np.inf
    var[(np.abs(V[:G, ~keep]) > 1e-3).any(1)] = np.inf
    return cov_g, var, cond


def _sine_estimates(i: int, p: dict, std: dict, cov_g, J: float, not_white: bool) -> dict:
    """Axis i's sinusoid: amplitude, frequency and phase, reported only where the amplitude is
    beyond 3 standard errors of 0 and the residuals are white."""
    ax, G = AXES[i], len(cov_g)
    names, size = _sizes(True)
    off = {n: sum(size[m] for m in names[: names.index(n)]) for n in names}
    al, be = p["alpha"][i], p["beta"][i]
    amp = math.hypot(al, be)
    ia, ib = off["alpha"] + i, off["beta"] + i
    grad = np.zeros(G)
    if amp > 0:
        grad[ia], grad[ib] = al / amp, be / amp
    s_amp = float(np.sqrt(max(grad @ cov_g @ grad, 0.0)))
    seen = amp > 3 * s_amp and not not_white
    e = _additive(f"tau_sin_amp_{ax}", amp, s_amp, J, "N m")
    e.lo = max(e.lo, 0.0)
    if not_white:
        e.determined, e.why = False, "not told from model mismatch (the residuals are not white)"
    elif not seen:
        e.determined, e.why = False, "not detected (amplitude within 3 standard errors of 0)"
    f = _positive(f"tau_sin_freq_{ax}", float(np.exp(p["log_f"][i])), float(std["log_f"][i]), "Hz")
    why = "" if seen else ("no sinusoid reported" if not_white else "no sinusoid detected")
    if not seen:
        f.determined, f.why = False, why
    gph = np.zeros(G)
    if amp > 0:
        gph[ia], gph[ib] = -be / amp**2, al / amp**2
    s_ph = float(np.sqrt(max(gph @ cov_g @ gph, 0.0)))
    phase = float(math.atan2(be, al))
    ph = Estimate(f"tau_sin_phase_{ax}", phase, s_ph, False, phase - Z95 * s_ph, phase + Z95 * s_ph, seen, "rad", why)
    return {e.name: e, f.name: f, ph.name: ph}


def _td_estimate(td_grid, chi2, td: float, td_step: float, hold: float, robust, not_white: bool) -> Estimate:
    """td from its profile: the 95% set (threshold scaled by the sandwich's dispersion), widened by
    half the command hold, and at least a grid step each way where the residuals are not white."""
    inside = td_grid[chi2 <= np.nanmin(chi2) + CHI2_95 * (1.0 if robust is None else robust[1])]
    lo, hi = float(inside.min()), float(inside.max())
    width = max(TD_LIMIT * td, td_step)
    ok, why = True, ""
    if lo <= td_grid[0] + 1e-12 and td > 0 and td - lo > width:
        ok, why = False, "the 95% set reaches the scan's start"
    if hi >= td_grid[-1] - 1e-12:
        ok, why = False, "the 95% set reaches the scan's end (raise --td-max)"
    lo, hi = max(lo - hold / 2, 0.0), hi + hold / 2
    if not_white:
        lo, hi = max(min(lo, td - td_step), 0.0), max(hi, td + td_step)
    if td - lo > width or hi - td > width:
        ok, why = False, f"the 95% set {lo * 1e3:.0f}-{hi * 1e3:.0f} ms is wider than +-{width * 1e3:.0f} ms"
    return Estimate("td", float(td), (hi - lo) / (2 * Z95), False, lo, hi, ok, "s", why)


def _positive(name, value, s_log, unit):
    factor = float(np.exp(min(Z95 * s_log, 700.0)))
    ok = bool(np.isfinite(s_log) and Z95 * s_log <= math.log1p(RELATIVE_LIMIT))
    why = "" if ok else f"95% interval x/ {factor:.3g} around the estimate"
    return Estimate(name, float(value), float(s_log), True, value / factor, value * factor, ok, unit, why)


def _additive(name, accel, s, J, unit):
    v, sv = float(accel * J), float(s * J)
    ok = np.isfinite(s) and Z95 * s <= TORQUE_LIMIT
    why = "" if ok else f"95% interval +-{Z95 * s:.3g} rad/s^2 (over J)"
    return Estimate(name, v, sv, False, v - Z95 * sv, v + Z95 * sv, bool(ok), unit, why)


def simulated(fit: Fit, log: FlightLog):
    """The fit's simulation at the grid (t [s], (S (L + 1)) times, Theta, omega), for the plot."""
    pb = LogGrid(log, fit.dt, fit.segment, fit.J_known)
    with jax.enable_x64(True):
        ys = np.asarray(simulate(jnp.asarray(fit.x), fit.N, pb, fit.sine, fit.damping, fit.limit))
    t = pb.t0 + pb.dt * (np.arange(pb.S)[:, None] * pb.L + np.arange(pb.L + 1)[None])
    return t, ys


# ---------------------------------------------------------------- the airframe file


def airframe_tables(fit: Fit, log: FlightLog, nominal: dict, name: str = "identified", td_step: float = 5e-3):
    """The fit as airframe tables (``airframe.dumps``) and their comments: determined estimates
    as the nominal model, their 95% intervals (widened to at least ``MIN_SPREAD``) as the
    uncertainty, undetermined ones left to the defaults (``nominal``'s value: the caller's
    [airframe] table, ``airframe.PAPER``'s for the command; the default range), the residual RMS
    as the sensor noise."""
    e, nom = fit.estimates, nominal
    comments, left = {}, []
    if fit.normalised:
        J = list(fit.J_known)
        scale = [e[f"torque_scale_{a}"] for a in AXES]
        comments["airframe.J"] = "given (--J): a log of normalised commands determines J / torque scale only"
        J_ok = False
    else:
        Je = [e[f"J_{a}"] for a in AXES]
        J_ok = all(x.determined for x in Je)
        J = [x.value for x in Je] if J_ok else list(nom["J"])
        if not J_ok:
            left.append("J")
    Ta_ok = e["Ta"].determined
    td_ok = e["td"].determined
    tau_ok = [e[f"tau_d_{a}"].determined for a in AXES]
    if not Ta_ok:
        left.append("Ta")
    if not td_ok:
        left.append("td")
    left += [f"tau_d_{a}" for a, ok in zip(AXES, tau_ok) if not ok]
    af = {
        "name": name,
        "J": [_sig(v) for v in J],
        "Ta": _sig(e["Ta"].value if Ta_ok else nom["Ta"]),
        "td": round(e["td"].value if td_ok else nom["td"], 6),
        "tau_d": [_sig(e[f"tau_d_{a}"].value) if ok else 0.0 for a, ok in zip(AXES, tau_ok)],
    }
    tables = {"airframe": af}
    if fit.sine:
        seen = [e[f"tau_sin_amp_{a}"].determined for a in AXES]
        if any(seen):
            tables["disturbance"] = {
                "amp": [_sig(e[f"tau_sin_amp_{a}"].value) if ok else 0.0 for a, ok in zip(AXES, seen)],
                "freq": [_sig(e[f"tau_sin_freq_{a}"].value) if ok else 1.0 for a, ok in zip(AXES, seen)],
                "phase": [_sig(e[f"tau_sin_phase_{a}"].value) if ok else 0.0 for a, ok in zip(AXES, seen)],
            }
            comments["disturbance"] = "the sinusoidal torque found in the log (phase at the log's start)"
    tables["sensors"] = _sensors(fit, log)
    comments["sensors"] = "the fit's residual RMS: the sensors' noise and what the model leaves (an upper bound)"
    unc = _uncertainty(e, J, J_ok, Ta_ok, td_ok, tau_ok, td_step)
    if unc:
        tables["uncertainty"] = unc
        comments["uncertainty"] = (
            "the fit's 95% intervals, widened to at least "
            + ", ".join(f"{k} {v:g}" for k, v in MIN_SPREAD.items())
            + " (J, Ta relative; td [s]; tau_d [rad/s^2] x J); the rest the defaults"
        )
    comments["airframe"] = _head(fit, log, left, scale if fit.normalised else None)
    return tables, comments


def _sensors(fit: Fit, log: FlightLog) -> dict:
    """The identified file's [sensors]: the residual RMS as the noise levels, the log's period."""
    t_meas = log.t_omega if log.omega is not None else log.t
    sensors = {"Theta_std_deg": _sig(math.degrees(float(np.mean(fit.rms["angle"]))))}
    if "rate" in fit.rms:
        sensors["omega_std_deg_s"] = _sig(math.degrees(float(np.mean(fit.rms["rate"]))))
    sensors["period"] = round(float(np.median(np.diff(t_meas))), 4)
    return sensors


def _head(fit: Fit, log: FlightLog, left: list, scale) -> str:
    """The identified file's first comment: the log, what it does not determine, the residuals'
    verdict, the nuisances fitted, the torque scales of normalised commands."""
    head = [f"identified by tuning/identify.py from {os.path.basename(log.source)} ({log.span[1] - log.span[0]:.1f} s)"]
    if left:
        head.append("the log does not determine " + ", ".join(left) + ": the paper's nominal values stand in")
    if not fit.white:
        head.append(fit.residual_line())
    if fit.damping:
        c = ", ".join(f"{a} {fit.estimates[f'rate_damping_{a}'].value:.3g}" for a in AXES)
        head.append(
            f"a rate damping -c omega was fitted (c [N m s/rad]: {c}); the simulator has none (the tuning's "
            "runs fly without it), J and Ta are the fit's with it"
        )
    if fit.limit:
        seen = [(a, fit.estimates[f"torque_limit_{a}"]) for a in AXES]
        found = ", ".join(f"{a} {e.value:.3g}" for a, e in seen if e.determined) or "none reached"
        head.append(
            f"a torque limit was fitted (the log's commands beyond what the rotors gave; [N m]: {found}); "
            "[limits] u_limit is yours to set from it"
        )
    if fit.normalised:
        head.append(
            "torque scale [N m per unit command]: "
            + ", ".join(
                f"{a} {x.value:.4g}" + ("" if x.determined else " (not determined)") for a, x in zip(AXES, scale)
            )
        )
    return "\n".join(head)


def _uncertainty(e: dict, J, J_ok: bool, Ta_ok: bool, td_ok: bool, tau_ok: list, td_step: float) -> dict:
    """The identified file's [uncertainty]: the determined estimates' 95% intervals, widened to
    at least ``MIN_SPREAD``, in the airframe file's forms."""
    unc = {}
    if J_ok:
        Je = [e[f"J_{a}"] for a in AXES]
        w = round(min(max(float(np.expm1(Z95 * max(x.std for x in Je))), MIN_SPREAD["J"]), 0.9), 4)
        # the Inertia sampler's symmetric form, [1 - w, 1 + w] exactly: w rounded, not the ends
        unc["J"] = {"relative": [round(1 - w, 6), round(1 + w, 6)]}
    if Ta_ok:
        f = max(float(np.exp(Z95 * e["Ta"].std)), 1 + MIN_SPREAD["Ta"])
        unc["Ta"] = {"relative": [_sig(1 / f), _sig(f)]}
    if td_ok:
        td, lo, hi = e["td"].value, e["td"].lo, e["td"].hi
        w = max(math.ceil(round(max(td - lo, hi - td) / td_step, 9)) * td_step, MIN_SPREAD["td"])
        unc["td"] = {"offset": [round(-min(w, td), 6), round(w, 6)], "step": td_step}
    if all(tau_ok):
        w = [max(Z95 * e[f"tau_d_{a}"].std, MIN_SPREAD["tau_d"] * Jv) for a, Jv in zip(AXES, J)]
        unc["tau_d"] = {"offset": [[_sig(-x) for x in w], [_sig(x) for x in w]]}
    return unc


MIN_SPREAD = {"J": 0.1, "Ta": 0.2, "td": 0.01, "tau_d": 0.1}  # J, Ta relative; td [s]; tau_d [rad/s^2]


def _sig(v, digits: int = 4) -> float:
    return float(f"{float(v):.{digits}g}")


def plot(fit: Fit, log: FlightLog, path: str) -> None:
    """Measured against simulated angles and rates, each segment started from its fitted state."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    t, ys = simulated(fit, log)
    rows = 2 if log.omega is not None else 1
    fig, ax = plt.subplots(rows, 3, figsize=(13, 3.2 * rows), sharex=True, squeeze=False)
    sets = [(log.t, log.Theta, slice(0, 3), "deg", "angle")]
    if log.omega is not None:
        sets.append((log.t_omega, log.omega, slice(3, 6), "deg/s", "rate"))
    for r, (tm, xm, cols, unit, what) in enumerate(sets):
        for c, axis in enumerate(AXES if what == "angle" else ("p", "q", "r")):
            a = ax[r, c]
            a.plot(tm, np.degrees(xm[:, c]), ".", ms=2, color="0.5", label="measured")
            for s in range(ys.shape[0]):
                a.plot(
                    t[s], np.degrees(ys[s, :, cols][:, c]), "-", lw=1, color="C0", label="simulated" if s == 0 else None
                )
            a.set_title(f"{axis} [{unit}]")
            a.grid(alpha=0.3)
    ax[-1, 0].set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f"identification: td = {fit.estimates['td'].value * 1e3:.0f} ms, {fit.segments} segments")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def to_json(fit: Fit) -> dict:
    """The fit as plain data (the CLI's fit.json)."""
    return dict(
        estimates={k: dict(vars(v)) for k, v in fit.estimates.items()},
        undetermined=fit.undetermined(),
        sinusoid_not_detected=fit.not_detected() if fit.sine else list(AXES),
        td_profile=dict(
            td=list(fit.td_profile[0]), chi2=[None if not np.isfinite(c) else c for c in fit.td_profile[1]]
        ),
        residual_rms=fit.rms,
        condition=fit.condition,
        segments=fit.segments,
        segment=fit.segment,
        dt=fit.dt,
        normalised=fit.normalised,
        J_known=fit.J_known,
        sinusoid=fit.sine,
        rate_damping=fit.damping,
        torque_limit=fit.limit,
        iterations=fit.iterations,
        notes=fit.notes,
        whiteness=dict(lags=WHITE_LAGS, limit=WHITE_LIMIT, white=fit.white, ljung_box_over_lags=fit.whiteness),
        intervals=fit.intervals,
    )


__all__ = [
    "Estimate",
    "Fit",
    "LogGrid",
    "airframe_tables",
    "identify",
    "pick_dt",
    "plot",
    "residuals",
    "simulate",
    "simulated",
    "to_json",
]
