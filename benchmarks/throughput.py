"""Forward throughput of the batched rollout vs numpy implementations of the same model.

For each device count (a fresh process each, since JAX fixes it at start-up:
1 device, then one host device per core via XLA_FLAGS) and each batch size:
full 20 s paper-scenario evaluations per second (metrics only, default dt,
float32), the median of --repeats timed runs after the first call (compile +
run), and in the same process two numpy implementations vectorized over the
same batch (benchmarks/numpy_baseline.py), each timed on a few hundred steps
and scaled to the full horizon:

- "numpy": the same RK4 with the same stage-exact delay at the same dt (the
  same algorithm in another runtime; the strict comparison);
- "plain": the straightforward RK4 of the performance issue (delayed command
  held over each step) at --plain-dt (default 5e-4, the dt the issue quotes
  for it). There its RMS is within 0.5% of the dt -> 0 limit but its peaks are
  not (`python benchmarks/numpy_baseline.py` prints both), so the ratio to it
  is a lower bound on the speed-up at equal accuracy.

Also checks that the stage-exact numpy and dsude_jax give the same RMS.

    python benchmarks/throughput.py [--batches 1 16 256 1024 4096] [--repeats 5] [--plain-dt 5e-4] [--codegen on|off]
                                    [--cpu-chunk 128] [--save]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

from child_env import child_env
from provenance import save

CHILD = r"""
import json, os, statistics, sys, time, warnings
sys.path.insert(0, sys.argv[1])
import numpy as np, jax
import numpy_baseline
import dsude_jax as dj
loops = __import__("os").environ.get("DSUDE_JAX_CPU_LOOPS") == "1"  # child_env: "on" or "off"
dj.runtime.configure(cpu_flags=True, compilation_cache=True, loop_kernels=loops)
warnings.simplefilter("ignore", dj.DtWarning)
batches, repeats, numpy_T, plain_dt = json.loads(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
opts = dj.Options(cpu_chunk=int(sys.argv[6]))
sc = dj.paper_scenario()
n_steps = int(round(sc.T / sc.dt))

def gains_batch(B, seed=0):
    rng = np.random.default_rng(seed)
    return dj.DSUDEGains(*(v * np.exp(rng.uniform(np.log(0.8), np.log(1.25), (B, 3))) for v in dj.DSUDEGains.table1()))

print(json.dumps(dict(devices=jax.device_count(), platform=jax.devices()[0].platform, jax=jax.__version__,
                      numpy=np.__version__, dt=sc.dt, T=sc.T, integrator=sc.integrator, dtype=sc.dtype,
                      codegen=dj.devices.use_cpu_codegen_flags())), flush=True)
for B in batches:
    g = gains_batch(B)
    if B == 1:
        g = dj.DSUDEGains(*(v[0] for v in g))
    run = lambda g=g: jax.block_until_ready(dj.evaluate(sc, g, options=opts).rms)
    t0 = time.perf_counter(); run(); first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter(); run(); ts.append(time.perf_counter() - t0)
    t_jax = statistics.median(ts)
    gn = {k: np.asarray(v) for k, v in g._asdict().items()}
    rates = {}
    for name, dt, scheme in (("numpy", sc.dt, "stage"), ("plain", plain_dt, "plain")):
        # the same number of timed steps for both, scaled to the full horizon at that dt
        T_run = numpy_T * dt / sc.dt
        np_ts = []
        for _ in range(max(1, repeats // 2)):
            t0 = time.perf_counter()
            numpy_baseline.run(gn, B, T=T_run, dt=dt, window=(0.0, T_run), scheme=scheme)
            np_ts.append(time.perf_counter() - t0)
        rates[name] = B / (statistics.median(np_ts) * int(round(sc.T / dt)) / int(round(T_run / dt)))
    print(json.dumps(dict(B=B, first=first, jax=B / t_jax, latency_ms=1e3 * t_jax, **rates)), flush=True)
g = gains_batch(4, seed=1)
m = dj.evaluate(sc, g)
ref = numpy_baseline.run({k: np.asarray(v) for k, v in g._asdict().items()}, 4, dt=sc.dt)
print(json.dumps(dict(check=float(np.max(np.abs(np.asarray(m.rms) / ref - 1))))), flush=True)
"""


def run_child(n_dev, args):
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}").strip()
    env = child_env(args.cpu_loops, args.codegen, flags)
    cmd = [
        sys.executable,
        "-c",
        CHILD,
        os.path.dirname(os.path.abspath(__file__)),
        json.dumps(args.batches),
        str(args.repeats),
        str(args.numpy_T),
        str(args.plain_dt),
        str(args.cpu_chunk),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode:
        raise SystemExit(res.stderr[-3000:])
    return [json.loads(line) for line in res.stdout.strip().splitlines()]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--cpu-chunk", type=int, default=128, help="dsude_jax.Options.cpu_chunk (0: the whole batch in one pass)"
    )
    ap.add_argument("--numpy-T", type=float, default=1.0, help="horizon of the numpy timing runs at the default dt [s]")
    ap.add_argument("--plain-dt", type=float, default=5e-4, help="dt of the plain numpy RK4 [s]")
    ap.add_argument(
        "--devices",
        type=int,
        nargs="+",
        default=[1, os.cpu_count() or 1],
        help="host device counts to compare (one process each)",
    )
    ap.add_argument(
        "--cpu-loops",
        choices=("on", "off"),
        default="on",
        help="XLA CPU one-kernel loops (dsude_jax.use_cpu_loop_kernels), as the command-line tools use them",
    )
    ap.add_argument(
        "--codegen",
        choices=("on", "off"),
        default="on",
        help="XLA CPU code-generation flags (dsude_jax.sim.devices.CPU_CODEGEN_FLAGS) as import sets them, or off",
    )
    ap.add_argument("--save", action="store_true", help="write benchmarks/results/throughput.json")
    args = ap.parse_args()
    results = {n: run_child(n, args) for n in dict.fromkeys(args.devices)}
    info = next(iter(results.values()))[0]
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}; "
        f"jax {info['jax']} ({info['platform']}), numpy {info['numpy']}"
    )
    print(
        f"# paper scenario, T = {info['T']:g} s, dt = {info['dt']:g} s, {info['integrator']}, {info['dtype']}, "
        f"metrics only; medians of {args.repeats}; numpy measured in the same process as each JAX figure; "
        f"plain numpy at dt = {args.plain_dt:g} s; CPU loop kernels {args.cpu_loops}; "
        f"XLA CPU flags {', '.join(info['codegen']) or 'none'}"
    )
    n_first = args.devices[0]
    head = "".join(f" {f'{n} dev eval/s':>13s} {'(1st s)':>8s}" for n in results)
    print(
        f"{'batch':>6s}{head} {'numpy eval/s':>12s} {'best/numpy':>10s} {'plain eval/s':>12s} {'best/plain':>10s} "
        f"{'speedup':>8s} {'latency ms':>10s}"
    )
    for i, B in enumerate(args.batches):
        rows = {n: r[1 + i] for n, r in results.items()}
        best = max(rows.values(), key=lambda r: r["jax"])
        cells = "".join(f" {rows[n]['jax']:13.1f} {rows[n]['first']:8.2f}" for n in results)
        speedup = best["jax"] / rows[n_first]["jax"]
        print(
            f"{B:6d}{cells} {best['numpy']:12.1f} {best['jax'] / best['numpy']:10.1f} "
            f"{best['plain']:12.2f} {best['jax'] / best['plain']:10.1f} {speedup:8.2f} "
            f"{rows[n_first]['latency_ms']:10.2f}"
        )
    for n, r in results.items():
        print(f"# {n} device(s): max relative RMS difference jax vs numpy, 4 samples, 20 s: {r[-1]['check']:.1e}")
    print("# speedup = best device count / first; latency = one call's wall time on the first device count")
    if args.save:
        save(
            "throughput",
            dict(
                setup=dict(info, repeats=args.repeats, plain_dt=args.plain_dt, cpu_loops=args.cpu_loops),
                rows={str(n): r[1:-1] for n, r in results.items()},
                check={str(n): r[-1]["check"] for n, r in results.items()},
            ),
        )


if __name__ == "__main__":
    main()
