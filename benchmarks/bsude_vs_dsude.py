"""The paper's design argument, measured: dynamic-surface filters (DSUDE) vs exact
virtual-control derivatives (back-stepping UDE, derivatives by jax.jvp), same gains.

Prints, in one run: nominal accuracy on the paper's scenario; the largest dead
time each tolerates (a batch over td on a 5 ms grid, per actuator lag Ta: the
first td at which the run fails or still errs by more than 3 deg after 5 s);
and the cost, evaluations per second at batch 1024 (median of 3), both at the
default dt in the same process.

    python benchmarks/bsude_vs_dsude.py
"""

from __future__ import annotations

import os
import statistics
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main() -> None:
    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import jax
    import numpy as np

    warnings.simplefilter("ignore", dj.DtWarning)
    g = dj.DSUDEGains.table1()
    sc = dj.paper_scenario()
    print(f"jax {jax.__version__}, {jax.device_count()} {jax.devices()[0].platform} devices; dt {sc.dt}, {sc.dtype}")
    print("\nnominal (Table 1 gains): RMS 14-16 s and peak after 5 s [deg], roll pitch yaw")
    for c in ("dsude", "bsude", "rdsude"):
        out = dj.simulate(sc, g, c)
        m = out.metrics
        t, e = np.asarray(out.t), np.abs(np.asarray(out.error))
        late = t >= sc.peak_after
        t_peak = t[late][np.argmax(e[late], axis=0)]
        print(
            f"  {c:7s} RMS {np.round(np.degrees(m.rms), 4)}  peak {np.round(np.degrees(m.peak), 4)} "
            f"at t = {np.round(t_peak, 2)} s  max |u_a| {np.round(np.asarray(m.u_max), 2)} N m"
        )

    tds = np.round(np.arange(0.0, 0.201, 0.005), 4)
    print("\nlargest tolerated dead time [s] (fail or peak after 5 s > 3 deg beyond it)")
    print(f"  {'Ta [s]':>7s}  {'dsude':>7s}  {'bsude':>7s}  {'rdsude':>7s}")
    for Ta in (0.02, 0.05, 0.1, 0.15):
        row = []
        for c in ("dsude", "bsude", "rdsude"):
            m = dj.evaluate(sc.replace(td=tds[:, None], Ta=Ta, max_delay_steps=64), g, c)
            bad = (np.asarray(m.status) != dj.OK) | (np.degrees(np.max(np.asarray(m.peak), axis=1)) > 3.0)
            first_bad = int(np.argmax(bad)) if bad.any() else len(tds)
            row.append("none" if first_bad == 0 else f"{tds[first_bad - 1]:.3f}")
        print(f"  {Ta:7.2f}  " + "  ".join(f"{x:>7s}" for x in row))

    print("\ncost: evaluations/s at batch 1024 (median of 3)")
    rng = np.random.default_rng(0)
    gb = dj.DSUDEGains(*(v * np.exp(rng.uniform(-0.1, 0.1, (1024, 3))) for v in g))
    rates = {}
    for c in ("dsude", "bsude"):
        jax.block_until_ready(dj.evaluate(sc, gb, c).rms)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(dj.evaluate(sc, gb, c).rms)
            ts.append(time.perf_counter() - t0)
        rates[c] = 1024 / statistics.median(ts)
        print(f"  {c:7s} {rates[c]:7.0f} eval/s")
    print(f"  bsude / dsude cost: {rates['dsude'] / rates['bsude']:.2f}x")


if __name__ == "__main__":
    main()
