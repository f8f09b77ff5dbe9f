"""A user's own script against the tools: ``dj.evaluate`` with nothing configured beside
``dj.runtime.configure(**dj.runtime.CLI)``, each in a fresh process, and what of the gain
the engine could take without process flags.

Per batch size: full 20 s paper-scenario evaluations per second (metrics only, float32),
median of --repeats calls after the first, in a child process that (a) only imports
dsude_jax, (b) asks for ``runtime.CLI`` (host devices, loop kernels, XLA CPU flags), (c)
each setting of CLI alone. And in (a): the batch split in halves and quarters dispatched
back to back before waiting, the work split that host devices give, tried on the one
device there is (whether XLA's CPU client runs two programs of one device at once).
Writes benchmarks/results/unconfigured.json (rendered into docs/performance.md).

    python benchmarks/unconfigured.py [--batches 256 1024] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from child_env import child_env
from provenance import save

CHILD = r"""
import json, statistics, sys, time, warnings
import numpy as np, jax
import dsude_jax as dj
setting, batches, repeats = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
if setting == "cli":
    dj.runtime.configure(**dj.runtime.CLI)
elif setting != "none":
    dj.runtime.configure(**{setting: True})
warnings.simplefilter("ignore")
sc = dj.paper_scenario()

def gains(B):
    rng = np.random.default_rng(0)
    return dj.DSUDEGains(*(v * np.exp(rng.uniform(np.log(0.8), np.log(1.25), (B, 3))).astype(np.float32)
                           for v in dj.DSUDEGains.table1()))

def rate(B, k):
    g = gains(B)
    parts = [dj.DSUDEGains(*(v[i * B // k:(i + 1) * B // k] for v in g)) for i in range(k)]
    run = lambda: [jax.block_until_ready(o.rms) for o in [dj.evaluate(sc, p) for p in parts]]
    run()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter(); run(); ts.append(time.perf_counter() - t)
    return B / statistics.median(ts)

out = {"devices": jax.device_count()}
for B in batches:
    out[str(B)] = {"one call": rate(B, 1)}
    if setting == "none":
        out[str(B)]["halves"] = rate(B, 2)
        out[str(B)]["quarters"] = rate(B, 4)
print("OUT" + json.dumps(out))
"""

SETTINGS = ("none", "cli", "host_devices", "loop_kernels", "cpu_flags")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)
    rows = {}
    for setting in SETTINGS:
        # the user's environment, not the tools': no loop kernels unless the setting asks
        env = child_env("off", "on")
        env.pop("DSUDE_JAX_CPU_LOOPS")
        res = subprocess.run(
            [sys.executable, "-c", CHILD, setting, json.dumps(args.batches), str(args.repeats)],
            capture_output=True, text=True, env=env, cwd=os.path.dirname(os.path.abspath(__file__)),
        )  # fmt: skip
        if res.returncode:
            raise SystemExit(f"unconfigured.py: {setting} failed:\n{res.stderr[-3000:]}")
        rows[setting] = json.loads(res.stdout.split("OUT", 1)[1])
        print(setting, rows[setting], flush=True)
    if not args.no_save:
        save("unconfigured", dict(batches=args.batches, repeats=args.repeats, rows=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
