"""A plain numpy implementation of the same model, vectorized over the batch: the speed baseline.

Same equations (EQUATIONS.md), same RK4 with the stage-exact dead-time buffer,
DSUDE with measured xi, one td for the whole batch; arrays are (B, 3). Written
separately from dsude_jax so the benchmark also cross-checks the numbers.
"""

from __future__ import annotations

import numpy as np

D2R = np.pi / 180


def reference(t, seg):
    th = 30 * D2R * np.sin(2 * np.pi * t / 10)
    thd = 30 * D2R * 2 * np.pi / 10 * np.cos(2 * np.pi * t / 10)
    if seg >= 8.0:
        ps = 20 * D2R * np.sin(2 * np.pi * (t - 8) / 8) + 10 * D2R
        psd = 20 * D2R * 2 * np.pi / 8 * np.cos(2 * np.pi * (t - 8) / 8)
    else:
        ps, psd = 10 * D2R, 0.0
    return np.array([10 * D2R, th, ps]), np.array([0.0, thd, psd])


def run(
    gains: dict,
    B: int,
    T=20.0,
    dt=2.5e-3,
    Ta=0.05,
    td=0.04,
    J=(0.1025, 0.0859, 0.115),
    tau_d=(0.05, 0.02, 0.01),
    window=(14.0, 16.0),
    dtype=np.float32,
):
    """RMS over the window per sample and channel, (B, 3) [rad]. gains: name -> (B, 3) or scalar."""
    g = {k: np.broadcast_to(np.asarray(v, dtype), (B, 3)) for k, v in gains.items()}
    J = np.asarray(J, dtype)
    tau_d = np.asarray(tau_d, dtype)
    n_steps, N = int(round(T / dt)), int(round(td / dt))
    L = max(N, 1)
    hist = np.zeros((L, 4, B, 3), dtype)
    Theta, omega, tau = (np.zeros((B, 3), dtype) for _ in range(3))
    I1, I2, I3 = (np.zeros((B, 3), dtype) for _ in range(3))
    x1d, x1d_dot = reference(0.0, 0.0)
    s1 = x1d - Theta
    x2d = g["k1"] * s1 + x1d_dot + s1 / g["Tf1"]
    s2 = x2d - omega
    xid = g["k2"] * s2 + s2 / g["Tf2"]
    y = [Theta, omega, tau, I1, x2d, I2, xid, I3]

    def f(y, t, seg, u_del):
        Theta, omega, tau, I1, x2d, I2, xid, I3 = y
        x1d, x1d_dot = reference(t, seg)
        s1 = x1d - Theta
        f1h = -(s1 + g["k1"] * I1) / g["Tf1"]
        x2z = g["k1"] * s1 + x1d_dot - f1h
        x2d_dot = (x2z - x2d) / g["Ts2"]
        s2 = x2d - omega
        f2h = -(s2 + g["k2"] * I2) / g["Tf2"]
        xiz = g["k2"] * s2 + x2d_dot - f2h
        xid_dot = (xiz - xid) / g["Ts3"]
        xi = tau / J
        s3 = xid - xi
        fah = -(Ta / g["Tfa"]) * (s3 + g["k3"] * I3)
        u_a = J * (Ta * g["k3"] * s3 + Ta * xid_dot + xi - fah)
        phi, th = Theta[:, 0], Theta[:, 1]
        p, q, r = omega[:, 0], omega[:, 1], omega[:, 2]
        a = q * np.sin(phi) + r * np.cos(phi)
        dTheta = np.stack([p + a * np.tan(th), q * np.cos(phi) - r * np.sin(phi), a / np.cos(th)], -1)
        coup = np.stack([(J[1] - J[2]) * q * r, (J[2] - J[0]) * p * r, (J[0] - J[1]) * p * q], -1)
        domega = (tau + coup + tau_d) / J
        ud = u_a if N == 0 else u_del
        dtau = (-tau + ud) / Ta
        return [dTheta, domega, dtau, s1, x2d_dot, s2, xid_dot, s3], u_a

    n0, n1 = int(round(window[0] / dt)), int(round(window[1] / dt))
    sse = np.zeros((B, 3), dtype)
    for n in range(n_steps):
        t = n * dt
        seg = t + 0.5 * dt
        past = hist[(n - N) % L]
        k1, u1 = f(y, t, seg, past[0])
        k2, u2 = f([a + 0.5 * dt * b for a, b in zip(y, k1)], t + 0.5 * dt, seg, past[1])
        k3, u3 = f([a + 0.5 * dt * b for a, b in zip(y, k2)], t + 0.5 * dt, seg, past[2])
        k4, u4 = f([a + dt * b for a, b in zip(y, k3)], t + dt, seg, past[3])
        y = [a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(y, k1, k2, k3, k4)]
        hist[n % L] = (u1, u2, u3, u4)
        m = n + 1
        if n0 <= m <= n1:
            e = y[0] - reference(m * dt, m * dt + 0.5 * dt)[0]
            sse += (0.5 if m in (n0, n1) else 1.0) * dt * e * e
    return np.sqrt(sse / (window[1] - window[0]))
