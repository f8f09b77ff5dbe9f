"""Forward throughput of the batched rollout vs a numpy implementation of the same model, same process.

For each batch size: sample-steps per second and full 20 s paper-scenario
evaluations per second (metrics only, default dt, float32), the median of
--repeats timed runs after compilation, next to numpy vectorized over the same
batch (timed on a shorter horizon and scaled per step: its cost per step does
not depend on the horizon). Also checks that both give the same RMS.

    python benchmarks/throughput.py [--batches 1 16 256 1024 4096] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import warnings

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import numpy_baseline  # noqa: E402

import dsude_jax as dj  # noqa: E402


def gains_batch(B: int, seed: int = 0) -> dj.DSUDEGains:
    """Table 1 with every gain scaled by a random factor in [0.8, 1.25], per sample and channel."""
    rng = np.random.default_rng(seed)
    g = dj.DSUDEGains.table1()
    return dj.DSUDEGains(*(v * np.exp(rng.uniform(np.log(0.8), np.log(1.25), (B, 3))) for v in g))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--numpy-T", type=float, default=1.0, help="horizon of the numpy timing runs [s]")
    args = ap.parse_args()
    warnings.simplefilter("ignore", dj.DtWarning)

    sc = dj.paper_scenario()
    n_steps = int(round(sc.T / sc.dt))
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}; "
        f"jax {jax.__version__} on {jax.devices()[0].platform} x{jax.device_count()}; numpy {np.__version__}"
    )
    print(
        f"# paper scenario, T = {sc.T:g} s, dt = {sc.dt:g} s ({n_steps} steps), {sc.integrator}, {sc.dtype}, "
        f"metrics only; median of {args.repeats}"
    )
    print(
        f"{'batch':>6s} {'1st call s':>10s} {'jax Msteps/s':>12s} {'jax eval/s':>10s} "
        f"{'numpy Msteps/s':>14s} {'numpy eval/s':>12s} {'ratio':>6s}"
    )
    for B in args.batches:
        g = gains_batch(B)
        if B == 1:
            g = dj.DSUDEGains(*(v[0] for v in g))
        t0 = time.perf_counter()
        dj.evaluate(sc, g).rms.block_until_ready()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            m = dj.evaluate(sc, g)
            m.rms.block_until_ready()
            times.append(time.perf_counter() - t0)
        t_jax = statistics.median(times)

        gn = {k: np.asarray(v) for k, v in (g._asdict().items())}
        np_steps = int(round(args.numpy_T / sc.dt))
        np_times = []
        for _ in range(max(1, args.repeats // 2)):
            t0 = time.perf_counter()
            numpy_baseline.run(gn, B, T=args.numpy_T, dt=sc.dt, window=(0.0, args.numpy_T))
            np_times.append(time.perf_counter() - t0)
        t_np = statistics.median(np_times) * n_steps / np_steps

        jax_rate, np_rate = B * n_steps / t_jax, B * n_steps / t_np
        print(
            f"{B:6d} {compile_s:10.2f} {jax_rate / 1e6:12.2f} {B / t_jax:10.1f} "
            f"{np_rate / 1e6:14.3f} {B / t_np:12.1f} {jax_rate / np_rate:6.1f}",
            flush=True,
        )

    # Same numbers from both implementations (full horizon, a small batch).
    B = 4
    g = gains_batch(B, seed=1)
    m = dj.evaluate(sc, g)
    ref = numpy_baseline.run({k: np.asarray(v) for k, v in g._asdict().items()}, B, dt=sc.dt)
    print(
        f"# cross-check, 4 samples, 20 s: max relative RMS difference jax vs numpy "
        f"{np.max(np.abs(np.asarray(m.rms) / ref - 1)):.1e}"
    )


if __name__ == "__main__":
    main()
