"""Which integrator meets the accuracy bar on the Monte Carlo population, at the runner's dt?

The accuracy bar (README, Numerics) is 0.5% of the dt -> 0 limit on the 14-16 s
RMS and on the peak |error| after 5 s. ``dt_study.py`` checks it on the
nominal airframe; a population adds what the nominal run lacks: random
dead times and lags, saturation and slew-limit kinks inside steps, sensor
noise and a random torque. Here N samples of the default population run
under Table 1 gains with each fixed-step scheme at the Monte Carlo dt (5 ms),
RK4 also at 2.5 ms, and as the limit RK4 at 0.5 ms, all in float64 with the
same noise realization (the noise period stays 5 ms). Prints per scheme the largest and the 99th-percentile relative
error over the samples (every sample and channel), how many samples changed
status, the share of airframes with a peak off by more than 0.5%, and the
worst case's actuator parameters.

    python benchmarks/mc_accuracy.py [--n 512] [--runs rk4:5e-3 ...] [--drop TorqueLimit ...]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument(
        "--runs", nargs="+", default=["rk4:5e-3", "rk4:2.5e-3", "rk3:5e-3", "heun:5e-3"], help="SCHEME:DT pairs"
    )
    ap.add_argument("--drop", action="append", default=[], metavar="SAMPLER", help="leave a sampler out, repeatable")
    args = ap.parse_args()

    import numpy as np

    import dsude_jax as dj
    from dsude_jax import montecarlo as mc
    from dsude_jax import uncertainty as U

    dj.runtime.configure(**dj.runtime.CLI)
    warnings.simplefilter("ignore", dj.DtWarning)
    dt = 5e-3
    sc = dj.paper_scenario(noise_period=5e-3, dtype="float64", max_delay_steps=16)
    g = dj.DSUDEGains.table1()
    pop = U.Population(tuple(c for c in U.default_population().components if type(c).__name__ not in args.drop))
    draws, keys = U.sample_batch(pop, sc, 0, np.arange(args.n))
    batch = U.apply(sc, draws, keys)
    print(
        f"# {platform.machine()}, jax {jax.__version__}, float64; {args.n} samples of "
        f"{', '.join(d['sampler'] for d in pop.describe())}; "
        f"Table 1; limit: rk4 at dt = {dt / 10:g} s (max_delay_steps scaled)"
    )
    ref = dj.evaluate(batch.replace(dt=dt / 10, max_delay_steps=16 * 10), g)
    ok = np.asarray(ref.ok)
    print(f"# reference: {ok.sum()} of {args.n} samples stay OK")
    cols = ("RMS max", "RMS p99", "peak max", "peak p99")
    print(f"{'scheme':8s} {'dt':>6s} " + " ".join(f"{c:>9s}" for c in cols) + f" {'status changed':>15s}")
    for run in args.runs:
        integ, step = run.split(":")
        step = float(step)
        m = dj.evaluate(batch.replace(dt=step, integrator=integ, max_delay_steps=int(round(16 * dt / step))), g)
        c = mc.compare_metrics(m, ref)
        i, ch = c["worst_peak"]
        worst = {k: float(np.asarray(v)[i, ch]) for k, v in draws.items()}
        worst = {k: worst.get(k, float("inf")) for k in ("td", "Ta", "u_limit", "rate_limit")}
        r, p = c["rms"], c["peak"]
        print(
            f"{integ:8s} {step:6g} {r['max']:9.2e} {r['p99']:9.2e} "
            f"{p['max']:9.2e} {p['p99']:9.2e} {c['status_changed']:15d}   "
            f"{p['share_over_0.5%']:.1%} of airframes with a peak off by > 0.5%; worst: channel {ch}, "
            f"td {worst['td']:g} s, Ta {worst['Ta']:.3f} s, u_limit {worst['u_limit']:.2f} N m, "
            f"rate_limit {worst['rate_limit']:.0f} N m/s"
        )
    print("# bar: 5.00e-03 on RMS and peak")


if __name__ == "__main__":
    main()
