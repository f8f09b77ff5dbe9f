"""What each CPU-specific trick buys on the main paths: a Monte Carlo chunk and tune.py steps.

Paths, each timed after a compiling call:

- **Monte Carlo**: ``evaluate`` on --mc-n airframes drawn from the default
  population (paper scenario, Table 1, noise every 5 ms), one chunk of
  ``tuning/montecarlo.py`` [s per call];
- **tune (paper)**: one step of the gradient method of ``tuning/tune.py --preset
  paper`` (4 gain sets on the nominal airframe and 31 members: loss, gradient,
  linear checks) [s per step];
- **tune (nominal)**: the same on ``--preset nominal`` (4 gain sets, one airframe,
  dt 1 ms) [s per step];
- **tune (paper, CMA-ES)**: one step of the CMA-ES phase that opens the job's default (hybrid)
  method: a generation of candidates on the nominal airframe and the members, their linear
  checks [s per step].

Tricks set per process (XLA reads its flags once, JAX fixes its devices once)
run in a process of their own beside one with every trick on, as the
command-line tools run (``runtime.CLI``); the settings cycle --rounds times,
in alternating order, and the gain is the median over rounds of (time off) /
(time on) against the all-on process of the same round. Tricks chosen per call
(options and the static configuration) are timed in the all-on process itself,
on and off alternately, --repeats times each; the gain is the median ratio.

Results go to benchmarks/results/tricks.json; ``python benchmarks/report.py``
renders them into docs/performance.md.

    python benchmarks/tricks.py [--mc-n 4096] [--repeats 5] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from child_env import child_env
from provenance import save

CHILD = r"""
import contextlib, copy, json, statistics, sys, time, warnings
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
from dsude_jax import tune
from dsude_jax.tune import problem
from dsude_jax.sim import scenario as scenario_mod
from dsude_jax.studies import stability
from dsude_jax.studies import tuning as tuning_mod
warnings.simplefilter("ignore", dj.DtWarning)
ON = dj.Options()

@contextlib.contextmanager
def variant(name):
    # A per-call trick switched off: an option, or a rule of the static configuration.
    saved = scenario_mod.FAST_TRIG_FROM, stability.SPLIT_AT
    if name == "fast_trig":
        scenario_mod.FAST_TRIG_FROM = 10**9
    if name == "linalg_split":
        stability.SPLIT_AT = 10**9
    try:
        reverse = "checkpoint" if name == "adjoint" else "auto"
        yield dj.Options(reverse=reverse, cpu_chunk=0 if name == "cpu_chunk" else 128)
    finally:
        scenario_mod.FAST_TRIG_FROM, stability.SPLIT_AT = saved

def timed(f):
    t0 = time.perf_counter(); f(); return time.perf_counter() - t0

sc = dj.paper_scenario(noise_period=5e-3)
draws, keys = U.sample_batch(U.default_population(), sc, 0, np.arange(mc_n))
batch = U.apply(sc, draws, keys)
g = dj.DSUDEGains.table1()

def mc_call(name):
    def run():
        with variant(name) as opts:  # prepare, which reads the static rules, runs on every call
            jax.block_until_ready(dj.evaluate(batch, g, options=opts).rms)
    return run

def tune_call(preset, name, cma=False):
    with variant(name) as opts:
        jb = tune.resolve(tune.TuneConfig.preset(preset))
        cfg = jb.cfg
        tuner, _ = problem.build_tuner(cfg, jb.sc, jb.pop)
        tuner.options = opts
        tuner.__post_init__()
        starts = problem.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
        if cma:
            method = tuning_mod.CMASearch(tuner, popsize=cfg.tuning.popsize, sigma=cfg.tuning.sigma)
        else:
            method = tuner
        state = [method.init(starts)]
        def step():
            state[0] = method.step(state[0])[0]
        step()  # compile under the variant: the static configuration is fixed when traced
    def run():
        with variant(name):
            step()
    return run

PATHS = {
    "montecarlo": (mc_call, ("cpu_chunk", "fast_trig")),
    "tune_paper": (lambda n: tune_call("paper", n), ("adjoint", "fast_trig", "linalg_split")),
    "tune_nominal": (lambda n: tune_call("nominal", n), ("adjoint", "linalg_split")),
    "tune_cma": (lambda n: tune_call("paper", n, cma=True), ("fast_trig", "linalg_split")),
}
out = {"devices": jax.device_count()}
for path, (make, tricks) in PATHS.items():
    base = make(None)
    base()
    out[path] = statistics.median(timed(base) for _ in range(repeats))
    if setting != "all":
        continue
    for trick in tricks:
        off = make(trick)
        off()
        ratios = [timed(off) / timed(base) for _ in range(repeats)]
        out[f"{trick}/{path}"] = statistics.median(ratios)
print("OUT", json.dumps(out))
"""

# name: (what it is, where it lives, how it is switched off)
TRICKS = {
    "host_devices": ("one JAX CPU device per core", "runtime.configure(host_devices=)", "process"),
    "loop_kernels": ("XLA CPU one-kernel while loops", "runtime.configure(loop_kernels=)", "process"),
    "cpu_fusion": ("XLA CPU multi-output fusion", "devices.use_cpu_multi_output_fusion", "process"),
    "codegen": ("XLA CPU 512-bit vectors, region-analysis copy insertion", "devices.CPU_CODEGEN_FLAGS", "process"),
    "adjoint": ("our reverse-mode scan instead of jax.checkpoint", "Options.reverse, adjoint.scan", "call"),
    "cpu_chunk": ("sequential chunks of 128 samples per CPU device", "Options.cpu_chunk", "call"),
    "fast_trig": ("our sin and cos from batch 32 on", "trig.sincos, scenario.FAST_TRIG_FROM", "call"),
    "linalg_split": ("the linear checks' LAPACK stacks split across threads", "stability.per_matrix", "call"),
}
PATHS = ("montecarlo", "tune_paper", "tune_nominal", "tune_cma")


def run_child(setting: str, args) -> dict:
    extra = {"DSUDE_JAX_CPU_FUSION": "0"} if setting == "cpu_fusion" else {}
    env = child_env(codegen="off" if setting == "codegen" else "on", **extra)
    env.pop("DSUDE_JAX_CACHE")  # compile times are not measured here; reuse the cache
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
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per path (and per variant)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    per_process = [k for k, v in TRICKS.items() if v[2] == "process"]
    raw = {k: [] for k in ["all"] + per_process}
    for r in range(args.rounds):
        order = list(raw) if r % 2 == 0 else list(raw)[::-1]
        for k in order:
            raw[k].append(run_child(k, args))
            print(f"round {r + 1}: {k:12s} {json.dumps(raw[k][-1])}", flush=True)
    rows = []
    for k, (what, where, how) in TRICKS.items():
        gain = {}
        for path in PATHS:
            if how == "process":
                gain[path] = statistics.median(off[path] / on[path] for off, on in zip(raw[k], raw["all"]))
            elif f"{k}/{path}" in raw["all"][0]:
                gain[path] = statistics.median(x[f"{k}/{path}"] for x in raw["all"])
        rows.append(dict(trick=k, what=what, where=where, switched=how, gain=gain))
        print(f"{k:14s} " + "   ".join(f"{p} {v:.2f}x" for p, v in gain.items()))
    base = raw["all"]
    save(
        "tricks",
        dict(
            mc_n=args.mc_n,
            repeats=args.repeats,
            rounds=args.rounds,
            all_on={p: statistics.median(x[p] for x in base) for p in PATHS},
            devices=base[0]["devices"],
            rows=rows,
            raw=raw,
        ),
    )


if __name__ == "__main__":
    main()
