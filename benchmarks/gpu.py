"""The accelerator run: forward throughput, gradient cost, a 1M-airframe Monte Carlo, a 512 x 512 map.

    python benchmarks/gpu.py [--small] [--budget 290] [--out benchmarks/results/gpu.json]

Made for one GPU (it runs on whatever JAX's default backend is; ``--small`` shrinks every
size to check the script on a CPU in a minute). Each part runs in its own process with
its own timeout, so a part that hangs or runs out of memory is recorded as such and the
rest still run; the whole stays within ``--budget`` seconds (default 290). Prints one
table and writes the figures as JSON.

Parts:
- forward: ``evaluate`` on the paper scenario (20 s at 5 ms, 4,000 RK4 steps), batch
  1k, 10k, 100k, 1M or as far as memory and time allow: evaluations/s, median of 3
  calls after the compiling one;
- gradient: ``jax.grad`` of the summed 14-16 s RMS in the gains at batch 4 and 256;
- montecarlo: ``montecarlo.run`` of Table 1 DSUDE on 1,000,000 airframes of the default
  population (chunks of 2^17), wall time and runs/s;
- map: ``stability.region_map`` 512 x 512 (Tf1 vs Ts2), every verdict, seconds per
  verdict (the delay-aware roots are numpy on the host CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

SIZES = {
    "full": dict(forward=[1_000, 10_000, 100_000, 1_000_000], grad=[4, 256], mc=1_000_000, mc_chunk=1 << 17, map=512),
    "small": dict(forward=[100, 1_000], grad=[4, 16], mc=2_000, mc_chunk=1_000, map=24),
}
# Share of the budget each part may take at most (what is left over passes on to the next).
SHARE = {"forward": 0.3, "gradient": 0.15, "montecarlo": 0.25, "map": 0.3}


def _median_time(f, repeats=3):
    import statistics

    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return first, statistics.median(ts)


def _sweep(batches, deadline, measure):
    """measure(B) -> row for each batch size until the deadline passes or one fails (out of
    memory: recorded, and the sweep stops growing)."""
    rows = []
    for B in batches:
        if time.time() > deadline:
            rows.append(dict(batch=B, skipped="time"))
            break
        try:
            rows.append(dict(batch=B, **measure(B)))
        except Exception as e:
            rows.append(dict(batch=B, error=f"{type(e).__name__}: {str(e)[:200]}"))
            break
    return rows


def part_forward(sz, deadline):
    import numpy as np

    import dsude_jax as dj

    sc = dj.paper_scenario()

    def measure(B):
        rng = np.random.default_rng(0)
        g = dj.DSUDEGains(*(v * np.exp(rng.uniform(-0.2, 0.2, (B, 3))) for v in dj.DSUDEGains.table1()))
        first, t = _median_time(lambda: dj.evaluate(sc, g).rms)
        return dict(first_s=round(first, 3), median_s=round(t, 4), evals_per_s=round(B / t, 1))

    return _sweep(sz["forward"], deadline, measure)


def part_gradient(sz, deadline):
    import jax
    import jax.numpy as jnp

    import dsude_jax as dj

    sc = dj.paper_scenario()

    def measure(B):
        g = dj.DSUDEGains(*(jnp.full((B, 3), v, jnp.float32) for v in dj.DSUDEGains.table1()))
        fn = jax.jit(jax.grad(lambda g: jnp.sum(dj.evaluate(sc, g).rms)))
        _, t = _median_time(lambda: fn(g))
        _, fwd = _median_time(lambda: dj.evaluate(sc, g).rms)
        return dict(grad_s=round(t, 4), forward_s=round(fwd, 4), ratio=round(t / fwd, 2))

    return _sweep(sz["grad"], deadline, measure)


def part_montecarlo(sz, deadline):
    import dsude_jax as dj
    from dsude_jax import montecarlo as mc
    from dsude_jax import uncertainty as U

    sc = dj.paper_scenario(noise_period=5e-3)
    cfg = [mc.Config("table1", dj.DSUDEGains.table1())]
    n, chunk = sz["mc"], sz["mc_chunk"]
    t0 = time.perf_counter()
    res = mc.run(sc, cfg, U.default_population(), n, seed=0, chunk=chunk, should_stop=lambda: time.time() > deadline)
    wall = time.perf_counter() - t0
    done = int(len(res["index"])) if res else 0
    fails = int((res["table1/status"] != 0).sum()) if res else 0
    return [dict(n=n, done=done, chunk=chunk, wall_s=round(wall, 1), runs_per_s=round(done / wall, 1), failures=fails)]


def part_map(sz, deadline):
    from dsude_jax import stability as st

    n = sz["map"]
    t0 = time.perf_counter()
    m = st.region_map("Ts2", (1e-4, 1.0), "Tf1", (1e-3, 1.0), n=n)
    wall = time.perf_counter() - t0
    s = m.summary()
    return [
        dict(
            n=n,
            wall_s=round(wall, 1),
            **{f"{k}_s": round(v, 1) for k, v in m.seconds.items()},
            cells=s["points"],
            unresolved=s["simulation unresolved"],
            groups=len(m.sim_groups),
        )
    ]


PARTS = {"forward": part_forward, "gradient": part_gradient, "montecarlo": part_montecarlo, "map": part_map}


def child(name: str, small: bool, seconds: float) -> None:
    import jax

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)  # host devices matter only where the backend is the CPU
    deadline = time.time() + 0.8 * seconds  # leave room to finish the step in progress
    rows = PARTS[name](SIZES["small" if small else "full"], deadline)
    info = dict(backend=jax.default_backend(), device=str(jax.devices()[0].device_kind), devices=jax.device_count())
    print("RESULT " + json.dumps(dict(rows=rows, **info)), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="tiny sizes: check the script on a CPU")
    ap.add_argument("--budget", type=float, default=290.0, help="seconds for all parts together (default 290)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "gpu.json"))
    ap.add_argument("--part", choices=sorted(PARTS), help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.part:
        child(args.part, args.small, args.seconds)
        return 0

    import jax

    start = time.perf_counter()
    results = dict(
        date=time.strftime("%Y-%m-%d %H:%M"),
        host=platform.node(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        command=" ".join(["python", "benchmarks/gpu.py", *sys.argv[1:]]),
        parts={},
    )
    carry = 0.0
    for name, share in SHARE.items():
        left = args.budget - (time.perf_counter() - start)
        seconds = min(left, share * args.budget + carry)
        if seconds < 10:
            results["parts"][name] = dict(skipped="budget spent")
            continue
        t0 = time.perf_counter()
        cmd = [sys.executable, __file__, "--part", name, "--seconds", str(seconds)]
        cmd += ["--small"] if args.small else []
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds)
            line = next((x for x in p.stdout.splitlines() if x.startswith("RESULT ")), None)
            if p.returncode == 0 and line:
                results["parts"][name] = json.loads(line[len("RESULT ") :])
            else:
                results["parts"][name] = dict(error=f"exit {p.returncode}: {p.stderr[-500:]}")
        except subprocess.TimeoutExpired:
            results["parts"][name] = dict(error=f"timed out after {seconds:.0f} s")
        used = time.perf_counter() - t0
        results["parts"][name]["wall_s"] = round(used, 1)
        carry = max(0.0, share * args.budget + carry - used)

    devs = {v.get("device") for v in results["parts"].values() if isinstance(v, dict) and v.get("device")}
    results["device"] = ", ".join(sorted(devs)) or "unknown"
    print(f"# {results['date']} {results['host']}: {results['device']}; jax {results['jax']}; {results['command']}")
    print(f"{'part':<11s} {'size':>9s} {'figure':<60s}")
    for name, v in results["parts"].items():
        if "rows" not in v:
            print(f"{name:<11s} {'':>9s} {v.get('error') or v.get('skipped')}")
            continue
        for r in v["rows"]:
            size = r.get("batch") or r.get("n")
            rest = ", ".join(f"{k} {x}" for k, x in r.items() if k not in ("batch", "n"))
            print(f"{name:<11s} {size:>9} {rest}")
    print(f"total {time.perf_counter() - start:.0f} s")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
