"""What XLA CPU's one-kernel loops (dsude_jax.use_cpu_loop_kernels) change, call by call.

Runs the same calls in two fresh processes, the option off and on (one host
device each, compilation cache off), and prints the median wall time of each
after its first call and the ratio off / on:

- ``evaluate`` (the forward, metrics only) at a few batch sizes;
- the gradient of the summed 14-16 s RMS w.r.t. the 24 gains, at small batches
  (the tuner's) and at 256 (each with the reverse-mode scheme that
  rollout.reverse_mode picks: the checkpointed scan off, adjoint.scan on);
- ``simulate`` (full trajectory), saving every step at batch 1 and every 10th
  at batch 64: a loop that stacks one packed row per saved step (see
  rollout.simulate and actuator.delay_write).

    python benchmarks/dev/cpu_loops.py [--repeats 5]
"""

import argparse
import json
import os
import platform
import subprocess
import sys

CHILD = r"""
import dataclasses, json, statistics, sys, time, warnings
import jax, jax.numpy as jnp, numpy as np
import dsude_jax as dj
loops = __import__("os").environ.get("DSUDE_JAX_CPU_LOOPS") == "1"  # child_env: "on" or "off"
dj.runtime.configure(cpu_flags=True, compilation_cache=True, loop_kernels=loops)
warnings.simplefilter("ignore", dj.DtWarning)
repeats = int(sys.argv[1])
sc = dj.paper_scenario()

def gains(B):
    rng = np.random.default_rng(0)
    g = dj.DSUDEGains(*(np.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (B, 3))), np.float32)
                        for v in dj.DSUDEGains.table1()))
    return dj.DSUDEGains(*(v[0] for v in g)) if B == 1 else g

def timed(f):
    jax.block_until_ready(f())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter(); jax.block_until_ready(f()); ts.append(time.perf_counter() - t0)
    return statistics.median(ts)

loss = lambda g: jnp.sum(dj.evaluate(sc, g).rms)
grad = jax.jit(jax.grad(loss))
out = {}
for B in (1, 16, 256):
    g = gains(B)
    out[f"evaluate, batch {B}"] = timed(lambda: dj.evaluate(sc, g).rms)
for B in (4, 16, 256):
    g = gains(B)
    out[f"gradient, batch {B}"] = timed(lambda: grad(g))
for B, se in ((1, 1), (64, 10)):
    s, g = dataclasses.replace(sc, save_every=se), gains(B)
    out[f"simulate, batch {B}, save_every {se}"] = timed(lambda: dj.simulate(s, g).Theta)
print(json.dumps(dict(on=dj.devices.use_cpu_loop_kernels(), jax=jax.__version__, times=out)))
"""


def run(setting, repeats):
    env = dict(os.environ, DSUDE_JAX_CACHE="0", DSUDE_JAX_CPU_LOOPS=setting)
    env.pop("XLA_FLAGS", None)
    res = subprocess.run([sys.executable, "-c", CHILD, str(repeats)], capture_output=True, text=True, env=env)
    if res.returncode:
        raise SystemExit(res.stderr[-3000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    off, on = run("0", args.repeats), run("1", args.repeats)
    assert on["on"] and not off["on"]
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {on['jax']}; 1 device; paper scenario, 20 s, float32; "
        f"medians of {args.repeats} after the first call"
    )
    print(f"{'call':38s} {'off [ms]':>10s} {'on [ms]':>10s} {'off / on':>9s}")
    for name, t_off in off["times"].items():
        t_on = on["times"][name]
        print(f"{name:38s} {1e3 * t_off:10.1f} {1e3 * t_on:10.1f} {t_off / t_on:9.2f}")


if __name__ == "__main__":
    main()
