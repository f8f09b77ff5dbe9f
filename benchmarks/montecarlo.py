"""Monte Carlo throughput: N full 20 s paper-scenario runs under the default population.

Runs ``dsude_jax.studies.montecarlo.run`` (Table 1, DSUDE, every uncertainty model at
its default, sensor noise redrawn every 5 ms) over all host devices, chunked,
and reports wall time, runs/s and peak memory from the OS. Baseline, in the
same process: the same runs one airframe at a time (the jitted single-sample
rollout in a Python loop, what a one-case-at-a-time tool does), timed on
--baseline-n samples after its compile.

    python benchmarks/montecarlo.py [--n 100000] [--chunk 16384] [--baseline-n 200] [--drop SensorNoise ...]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from provenance import save  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--baseline-n", type=int, default=200)
    ap.add_argument("--devices", type=int, default=None, help="host CPU devices (default: one per core)")
    ap.add_argument("--drop", action="append", default=[], metavar="SAMPLER", help="leave a sampler out, repeatable")
    args = ap.parse_args()

    import dsude_jax as dj

    dj.runtime.configure(host_devices=args.devices or True, loop_kernels=True, cpu_flags=True, compilation_cache=True)
    import jax
    import numpy as np

    from dsude_jax import montecarlo as mc
    from dsude_jax import uncertainty as U

    warnings.simplefilter("ignore", dj.DtWarning)
    sc = dj.paper_scenario(noise_period=5e-3)
    pop = U.Population(tuple(c for c in U.default_population().components if type(c).__name__ not in args.drop))
    cfg = mc.Config("table1", dj.DSUDEGains.table1())
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cores, {platform.python_version()}; jax {jax.__version__}, "
        f"{jax.device_count()} {jax.devices()[0].platform} devices; dt {sc.dt}, T {sc.T}, {sc.integrator}, "
        f"{sc.dtype}; chunk {args.chunk}"
    )
    print("population:", ", ".join(d["sampler"] for d in pop.describe()))

    # Compile once on a tiny run (same chunk shape), then time the full run.
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        mc.run(sc, [cfg], pop, min(args.chunk, args.n), seed=99, chunk=args.chunk, out=os.path.join(tmp, "w"))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = mc.run(sc, [cfg], pop, args.n, seed=0, chunk=args.chunk, out=os.path.join(tmp, "run"))
        wall = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    s = mc.summarize(res)["configs"]["table1"]
    print(
        f"project: {args.n} runs in {wall:.1f} s = {args.n / wall:.0f} runs/s "
        f"(first chunk incl. compile {first:.1f} s); "
        f"peak RSS {rss_mb:.0f} MB; failures {s['failures']} ({s['failure_rate'] * 100:.2f}%)"
    )

    # Baseline: one airframe per call, same sampler, same jitted rollout.
    draws, keys = U.sample_batch(pop, sc, 0, np.arange(args.baseline_n + 1))
    sc_b = sc.replace(max_delay_steps=16)
    one = lambda i: U.apply(sc_b, {k: v[i : i + 1] for k, v in draws.items()}, keys[i : i + 1])  # noqa: E731
    jax.block_until_ready(dj.evaluate(one(args.baseline_n), cfg.gains, devices=jax.devices()[:1]).rms)
    ts = []
    for i in range(args.baseline_n):
        t0 = time.perf_counter()
        m = dj.evaluate(one(i), cfg.gains, devices=jax.devices()[:1])
        jax.block_until_ready(m.rms)
        ts.append(time.perf_counter() - t0)
        np.testing.assert_allclose(np.asarray(m.rms)[0], res["table1/rms"][i], rtol=1e-4)
    per = statistics.median(ts)
    print(
        f"baseline (one airframe per call, median of {args.baseline_n}): "
        f"{per * 1e3:.1f} ms/run = {1 / per:.0f} runs/s; "
        f"ratio {args.n / wall * per:.0f}x; same RMS as the batched run (rtol 1e-4)"
    )
    save(
        "montecarlo",
        dict(
            n=args.n,
            chunk=args.chunk,
            devices=jax.device_count(),
            wall_s=wall,
            runs_per_s=args.n / wall,
            first_chunk_s=first,
            peak_rss_mb=rss_mb,
            failures=int(s["failures"]),
            baseline_n=args.baseline_n,
            baseline_ms_per_run=per * 1e3,
            ratio=args.n / wall * per,
        ),
    )


if __name__ == "__main__":
    main()
