"""Plain numpy implementations of the same model, vectorized over the batch: the speed baselines.

Same equations (docs/model.md), DSUDE with measured xi, one td for the whole
batch; arrays are (B, 3). Written separately from dsude_jax so the benchmark
also cross-checks the numbers. Two schemes:

- ``scheme="stage"``: dsude_jax's own RK4 with the stage-exact dead-time
  buffer (stage k reads stage k of the step one dead time back, and piecewise
  references switch by the step's midpoint), so it meets the accuracy bar at
  the same coarse dt. The strict baseline: same algorithm, other runtime.
- ``scheme="plain"``: the straightforward RK4 of the performance issue: one
  command per step goes into the ring buffer and the delayed command is held
  over the step's stages; references switch at the true time. Its error is
  first order in dt, so it needs a much finer dt for the same accuracy
  (``python benchmarks/numpy_baseline.py`` prints how fine).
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
    scheme="stage",
    peak_after=None,
):
    """RMS over the window per sample and channel, (B, 3) [rad]. gains: name -> (B, 3) or scalar.

    With ``peak_after`` (s) also the peak |error| on the step grid from then on, (B, 3) [rad].
    """
    if scheme not in ("stage", "plain"):
        raise ValueError(f"scheme must be 'stage' or 'plain', got {scheme!r}")
    plain = scheme == "plain"
    g = {k: np.broadcast_to(np.asarray(v, dtype), (B, 3)) for k, v in gains.items()}
    J = np.asarray(J, dtype)
    tau_d = np.asarray(tau_d, dtype)
    n_steps, N = int(round(T / dt)), int(round(td / dt))
    L = max(N, 1)
    hist = np.zeros((L, 4, B, 3), dtype)  # plain: only [:, 0] is used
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
    n_peak = n_steps + 1 if peak_after is None else int(round(peak_after / dt))
    sse = np.zeros((B, 3), dtype)
    peak = np.zeros((B, 3), dtype)
    for n in range(n_steps):
        t = n * dt
        past = hist[(n - N) % L]
        if plain:  # the delayed command of the step start, held; the true time picks the branch
            k1, u1 = f(y, t, t, past[0])
            k2, _ = f([a + 0.5 * dt * b for a, b in zip(y, k1)], t + 0.5 * dt, t + 0.5 * dt, past[0])
            k3, _ = f([a + 0.5 * dt * b for a, b in zip(y, k2)], t + 0.5 * dt, t + 0.5 * dt, past[0])
            k4, _ = f([a + dt * b for a, b in zip(y, k3)], t + dt, t + dt, past[0])
            hist[n % L, 0] = u1
        else:
            seg = t + 0.5 * dt
            k1, u1 = f(y, t, seg, past[0])
            k2, u2 = f([a + 0.5 * dt * b for a, b in zip(y, k1)], t + 0.5 * dt, seg, past[1])
            k3, u3 = f([a + 0.5 * dt * b for a, b in zip(y, k2)], t + 0.5 * dt, seg, past[2])
            k4, u4 = f([a + dt * b for a, b in zip(y, k3)], t + dt, seg, past[3])
            hist[n % L] = (u1, u2, u3, u4)
        y = [a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(y, k1, k2, k3, k4)]
        m = n + 1
        if n0 <= m <= n1 or m >= n_peak:
            e = y[0] - reference(m * dt, m * dt + (0.0 if plain else 0.5 * dt))[0]
            if n0 <= m <= n1:
                sse += (0.5 if m in (n0, n1) else 1.0) * dt * e * e
            if m >= n_peak:
                peak = np.maximum(peak, np.abs(e))
    rms = np.sqrt(sse / (window[1] - window[0]))
    return rms if peak_after is None else (rms, peak)


def main():
    """Accuracy of both schemes vs dt: worst relative error of the 14-16 s RMS and of the
    peak |error| after 5 s against the dt -> 0 limit (dsude_jax, RK4 at dt = 5e-5), float64,
    over the gain sets benchmarks/throughput.py times (Table 1 scaled by 0.8-1.25 per gain)."""
    import argparse
    import platform
    import warnings

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--batch", type=int, default=8, help="gain sets checked")
    ap.add_argument("--dts", type=float, nargs="+", default=[5e-3, 2e-3, 1e-3, 5e-4, 2.5e-4, 1e-4])
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import dsude_jax as dj

    dj.runtime.configure(cpu_flags=True, compilation_cache=True)
    warnings.simplefilter("ignore", dj.DtWarning)
    print(f"# {platform.node()}: numpy {np.__version__}, jax {jax.__version__}, float64, batch {args.batch}")
    rng = np.random.default_rng(0)
    g = {
        k: v * np.exp(rng.uniform(np.log(0.8), np.log(1.25), (args.batch, 3)))
        for k, v in dj.DSUDEGains.table1()._asdict().items()
    }
    sc = dj.paper_scenario(dtype="float64", dt_check="off")
    lim = dj.evaluate(sc.replace(dt=5e-5), dj.DSUDEGains(**g))
    rms0, peak0 = np.asarray(lim.rms), np.asarray(lim.peak)
    print(f"{'scheme':6s} {'dt':>8s} {'rms err':>9s} {'peak err':>9s}  within 0.5%")
    for scheme in ("stage", "plain"):
        for dt in args.dts:
            rms, peak = run(g, args.batch, dt=dt, dtype=np.float64, scheme=scheme, peak_after=sc.peak_after)
            er, ep = np.max(np.abs(rms / rms0 - 1)), np.max(np.abs(peak / peak0 - 1))
            print(f"{scheme:6s} {dt:8.1e} {er:9.2e} {ep:9.2e}  {'yes' if max(er, ep) <= 5e-3 else 'no'}", flush=True)


if __name__ == "__main__":
    main()
