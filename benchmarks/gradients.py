"""Cost and memory of the gradient of the RMS loss w.r.t. all 24 gains, next to the forward pass.

Runs each measurement in a fresh subprocess so that peak memory (ru_maxrss, from
the OS) belongs to it alone: the forward pass at batch B, then the reverse-mode
gradient of the summed 14-16 s RMS at the same B over the full 20 s paper
scenario (default dt, float32). Prints times (median of --repeats after
compilation), compile times, and the gradient / forward ratio.

    python benchmarks/gradients.py [--batch 256] [--repeats 3] [--cpu-loops on|off]
                                   [--reverse auto|adjoint|checkpoint] [--codegen on|off]
"""

import argparse
import json
import os
import platform
import subprocess
import sys

from child_env import child_env

CHILD = r"""
import json, resource, statistics, sys, time, warnings
import jax, jax.numpy as jnp, numpy as np
import dsude_jax as dj
loops = __import__("os").environ.get("DSUDE_JAX_CPU_LOOPS") == "1"  # child_env: "on" or "off"
dj.runtime.configure(cpu_flags=True, compilation_cache=True, loop_kernels=loops)
warnings.simplefilter("ignore", dj.DtWarning)
mode, B, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
opts = dj.Options(reverse=sys.argv[4])
sc = dj.paper_scenario()
rng = np.random.default_rng(0)
scale = lambda v: jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (B, 3))), jnp.float32)
g = dj.DSUDEGains(*(scale(v) for v in dj.DSUDEGains.table1()))
if mode == "forward":
    fn = jax.jit(lambda g: jnp.sum(dj.evaluate(sc, g, options=opts).rms))
else:
    fn = jax.jit(jax.grad(lambda g: jnp.sum(dj.evaluate(sc, g, options=opts).rms)))
t0 = time.perf_counter(); jax.block_until_ready(fn(g)); first = time.perf_counter() - t0
ts = []
for _ in range(repeats):
    t0 = time.perf_counter(); out = jax.block_until_ready(fn(g)); ts.append(time.perf_counter() - t0)
finite = bool(all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(out)))
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(dict(first=first, time=statistics.median(ts), rss_mb=rss, finite=finite,
                      codegen=dj.devices.use_cpu_codegen_flags())))
"""

# The XLA_FLAGS this process started with: importing dsude_jax below adds its own
# to os.environ, and each child must choose them afresh (see run).
USER_XLA_FLAGS = os.environ.get("XLA_FLAGS")


def run(mode, B, repeats, cpu_loops, reverse, codegen):
    env = child_env(cpu_loops, codegen, USER_XLA_FLAGS)
    res = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(B), str(repeats), reverse], capture_output=True, text=True, env=env
    )
    if res.returncode:
        raise SystemExit(res.stderr[-3000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--cpu-loops",
        choices=("on", "off"),
        default="on",
        help="XLA CPU one-kernel loops (dsude_jax.use_cpu_loop_kernels), as the command-line tools use them",
    )
    ap.add_argument(
        "--reverse",
        choices=("auto", "adjoint", "checkpoint"),
        default="auto",
        help="reverse-mode scheme (dsude_jax.Options.reverse; auto: adjoint with the loop kernels on)",
    )
    ap.add_argument(
        "--codegen",
        choices=("on", "off"),
        default="on",
        help="XLA CPU code-generation flags (dsude_jax.sim.devices.CPU_CODEGEN_FLAGS) as import sets them, or off",
    )
    args = ap.parse_args()
    import jax

    import dsude_jax as dj

    dj.runtime.configure(cpu_flags=True, compilation_cache=True)
    sc = dj.paper_scenario()
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}; batch {args.batch}; "
        f"paper scenario {sc.T:g} s at dt = {sc.dt:g} s, {sc.integrator}, {sc.dtype}; 24 gains; "
        f"CPU loop kernels {args.cpu_loops}; reverse mode {args.reverse}"
    )
    fwd = run("forward", args.batch, args.repeats, args.cpu_loops, args.reverse, args.codegen)
    grad = run("grad", args.batch, args.repeats, args.cpu_loops, args.reverse, args.codegen)
    print(f"# XLA CPU flags {', '.join(fwd['codegen']) or 'none'}")
    for name, r in (("forward", fwd), ("gradient", grad)):
        print(
            f"{name:9s} first call {r['first']:6.2f} s   run {r['time']:7.3f} s   "
            f"peak RSS {r['rss_mb']:7.0f} MB   finite {r['finite']}"
        )
    print(f"gradient / forward time: {grad['time'] / fwd['time']:.2f}x")


if __name__ == "__main__":
    main()
