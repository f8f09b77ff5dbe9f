"""What each CPU-specific trick buys on the main paths: a Monte Carlo chunk and a tune.py step.

Each setting runs in a fresh process (XLA reads its flags once, JAX fixes its
devices once): every trick on, as the command-line tools run (``runtime.CLI``),
then each trick off alone. In each process, after a compiling call:

- **Monte Carlo**: ``evaluate`` on --mc-n airframes drawn from the default
  population (paper scenario, Table 1, noise every 5 ms), what one chunk of
  ``tuning/montecarlo.py`` runs; median of --repeats calls [runs/s];
- **tune**: one step of the gradient method of ``tuning/tune.py --preset paper``
  (4 gain sets on the nominal airframe and 31 members, loss, gradient and the
  linear checks); median of --repeats steps [s/step].

The settings cycle --rounds times, so that a drift of the machine shows up as a
spread rather than as a difference; the gain of a trick is the median over
rounds of (time with it off) / (time with all on) in the same round.
Results go to benchmarks/results/tricks.json (``python benchmarks/report.py``
renders them into docs/performance.md).

    python benchmarks/tricks.py [--mc-n 4096] [--repeats 3] [--rounds 2] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from child_env import child_env
from results import save

CHILD = r"""
import copy, json, os, statistics, sys, time, warnings
setting, mc_n, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
import dsude_jax as dj
cfg_rt = dict(dj.runtime.CLI)
if setting == "host_devices":
    cfg_rt["host_devices"] = 1
if setting == "loop_kernels":
    cfg_rt["loop_kernels"] = False
dj.runtime.configure(**cfg_rt)
import jax, numpy as np
from dsude_jax import uncertainty as U
from dsude_jax.sim import scenario as scenario_mod
from dsude_jax.cli import tune_job
from dsude_jax.cli.tune import PRESETS
warnings.simplefilter("ignore", dj.DtWarning)
if setting == "fast_trig":
    scenario_mod.FAST_TRIG_FROM = 10**9
opts = dj.Options(
    reverse="checkpoint" if setting == "adjoint" else "auto", cpu_chunk=0 if setting == "cpu_chunk" else 128
)

def med(f):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter(); f(); ts.append(time.perf_counter() - t0)
    return statistics.median(ts)

sc = dj.paper_scenario(noise_period=5e-3)
draws, keys = U.sample_batch(U.default_population(), sc, 0, np.arange(mc_n))
batch = U.apply(sc, draws, keys)
g = dj.DSUDEGains.table1()
mc = med(lambda: jax.block_until_ready(dj.evaluate(batch, g, options=opts).rms))

cfg = copy.deepcopy(PRESETS["paper"])
sc_t = tune_job.scenario_from(cfg)
tuner, _ = tune_job.build_tuner(cfg, sc_t, U.population_from_config(cfg["population"]))
tuner.options = opts
tuner.__post_init__()
state = [tuner.init(tune_job.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()]))]

def step():
    state[0] = tuner.step(state[0])[0]

tune = med(step)
print("OUT", json.dumps({"montecarlo_s": mc, "tune_s": tune, "devices": jax.device_count()}))
"""

# name: (what it is, where it lives, the environment of the process with it off)
TRICKS = {
    "host_devices": ("one JAX CPU device per core", "devices.use_host_devices", {}),
    "loop_kernels": ("XLA CPU one-kernel while loops", "devices.use_cpu_loop_kernels", {}),
    "cpu_fusion": ("XLA CPU multi-output fusion", "devices.use_cpu_multi_output_fusion", {"DSUDE_JAX_CPU_FUSION": "0"}),
    "codegen": ("XLA CPU 512-bit vectors, region-analysis copy insertion", "devices.use_cpu_codegen_flags", {}),
    "adjoint": ("our reverse-mode scan instead of jax.checkpoint", "Options.reverse, adjoint.scan", {}),
    "cpu_chunk": ("sequential chunks of 128 samples per CPU device", "Options.cpu_chunk", {}),
    "fast_trig": ("our sin and cos from batch 32 on", "trig.sincos, scenario.FAST_TRIG_FROM", {}),
}


def run_child(setting: str, args) -> dict:
    extra = TRICKS[setting][2] if setting in TRICKS else {}
    env = child_env(codegen="off" if setting == "codegen" else "on", **extra)
    env.pop("DSUDE_JAX_CACHE")  # compile times are not measured here; reuse the cache
    env["OPENBLAS_NUM_THREADS"] = "1"
    r = subprocess.run(
        [sys.executable, "-c", CHILD, setting, str(args.mc_n), str(args.repeats)],
        env=env,
        capture_output=True,
        text=True,
        cwd=os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."),
    )
    line = next((x for x in r.stdout.splitlines() if x.startswith("OUT ")), None)
    if line is None:
        raise SystemExit(f"tricks.py: setting {setting} failed:\n{r.stderr[-3000:]}")
    return json.loads(line[4:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mc-n", type=int, default=4096, help="airframes per Monte Carlo call")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per path and process")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", action="append", choices=sorted(TRICKS), help="measure only these tricks")
    args = ap.parse_args()
    names = args.only or list(TRICKS)
    raw = {k: [] for k in ["all"] + names}
    for r in range(args.rounds):
        for k in raw:
            raw[k].append(run_child(k, args))
            print(f"round {r + 1}: {k:12s} {json.dumps(raw[k][-1])}", flush=True)
    rows = []
    for k in names:
        gain = {
            path: statistics.median(off[f"{path}_s"] / on[f"{path}_s"] for off, on in zip(raw[k], raw["all"]))
            for path in ("montecarlo", "tune")
        }
        rows.append(dict(trick=k, what=TRICKS[k][0], where=TRICKS[k][1], **{f"{p}_gain": v for p, v in gain.items()}))
        print(f"{k:12s} Monte Carlo {gain['montecarlo']:.2f}x   tune step {gain['tune']:.2f}x")
    base = raw["all"]
    save(
        "tricks",
        dict(
            mc_n=args.mc_n,
            all_on=dict(
                montecarlo_runs_per_s=statistics.median(args.mc_n / x["montecarlo_s"] for x in base),
                tune_s_per_step=statistics.median(x["tune_s"] for x in base),
                devices=base[0]["devices"],
            ),
            rows=rows,
            raw=raw,
        ),
    )


if __name__ == "__main__":
    main()
