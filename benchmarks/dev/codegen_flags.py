"""What each of XLA's CPU code-generation flags (dsude_jax.sim.devices.CPU_CODEGEN_FLAGS) buys.

For each setting (neither flag, each alone, both) a fresh process, since XLA
reads its flags once: it compiles the forward and the reverse-mode gradient of
the summed 14-16 s RMS of the paper scenario at --batch on one device (cache
off, loop kernels on), then times the two alternately for --seconds and prints
medians and compile times. --rounds repeats the settings in turn, so that a
drift of the machine shows up as a spread rather than as a difference.

    python benchmarks/dev/codegen_flags.py [--batch 128] [--seconds 15] [--rounds 2]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))  # child_env
from child_env import child_env  # noqa: E402

CHILD = r"""
import json, statistics, sys, time, warnings
import dsude_jax as dj
dj.runtime.configure(loop_kernels=True, cpu_flags=True, compilation_cache=True)
import jax, jax.numpy as jnp, numpy as np
warnings.simplefilter("ignore", dj.DtWarning)
B, seconds = int(sys.argv[1]), float(sys.argv[2])
sc = dj.paper_scenario()
rng = np.random.default_rng(0)
g = dj.DSUDEGains(*(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (B, 3))), jnp.float32)
                    for v in dj.DSUDEGains.table1()))
loss = lambda g: jnp.sum(dj.evaluate(sc, g, devices=jax.devices()[:1]).rms)
out = {}
fns = {}
for name, f in (("forward", loss), ("gradient", jax.grad(loss))):
    t0 = time.perf_counter()
    fns[name] = jax.jit(f).lower(g).compile()
    out[name + "_compile"] = time.perf_counter() - t0
ts = {k: [] for k in fns}
end = time.perf_counter() + seconds
while time.perf_counter() < end or len(ts["forward"]) < 5:
    for k, f in fns.items():
        t0 = time.perf_counter(); jax.block_until_ready(f(g)); ts[k].append(time.perf_counter() - t0)
out.update({k: statistics.median(v) for k, v in ts.items()}, runs=len(ts["forward"]))
print("OUT", json.dumps(out))
"""

SETTINGS = {
    "neither": [],
    "vector width": ["xla_cpu_prefer_vector_width"],
    "region analysis": ["xla_cpu_copy_insertion_use_region_analysis"],
    "both": ["xla_cpu_prefer_vector_width", "xla_cpu_copy_insertion_use_region_analysis"],
}


def run(keys, args):
    from dsude_jax.sim.devices import CPU_CODEGEN_FLAGS

    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not any(k in f for k in CPU_CODEGEN_FLAGS)]
    # import's choice off (codegen "off"): the flags by hand instead
    env = child_env("on", "off", " ".join(flags + [f"--{k}={CPU_CODEGEN_FLAGS[k]}" for k in keys]))
    res = subprocess.run(
        [sys.executable, "-c", CHILD, str(args.batch), str(args.seconds)], capture_output=True, text=True, env=env
    )
    if res.returncode:
        raise SystemExit(res.stderr[-3000:])
    return json.loads(res.stdout.split("OUT", 1)[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--seconds", type=float, default=15.0, help="alternating timing per setting")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    import jax

    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}; one device; batch {args.batch}; "
        f"paper scenario, float32; CPU loop kernels on; cache off; medians of alternating runs, {args.seconds:g} s"
    )
    print(f"{'setting':16s} {'round':>5s} {'forward [ms]':>13s} {'gradient [ms]':>14s} {'compile f/g [s]':>16s} runs")
    results = {name: [] for name in SETTINGS}
    for r in range(args.rounds):
        for name, keys in SETTINGS.items():
            o = run(keys, args)
            results[name].append(o)
            print(
                f"{name:16s} {r + 1:5d} {o['forward'] * 1e3:13.1f} {o['gradient'] * 1e3:14.1f} "
                f"{o['forward_compile']:7.1f} / {o['gradient_compile']:4.1f} {o['runs']:5d}",
                flush=True,
            )
    keys = ("forward", "gradient")
    med = {n: {k: statistics.median(o[k] for o in rows) for k in keys} for n, rows in results.items()}
    for name, m in med.items():
        f, g = (m[k] / med["neither"][k] for k in keys)
        print(f"# {name}: forward {f:.3f}x, gradient {g:.3f}x the time with neither (medians over the rounds)")


if __name__ == "__main__":
    main()
