"""One tune.py step on the paper preset, the batch sharded over the local devices against one device.

Tuner runs every (gain set, member) pair of a step as one batch sharded over
the local devices (one per core, as tune.py sets up), each sample's loss and
gradient its own, combined on the host. Timed in this process on the paper
preset (the nominal airframe and 31 of the population, dt 5 ms, 16 s): the
gradient step (4 starts) and the CMA-ES step (16 candidates), each with all
devices and with one, alternating blocks of --steps steps from the same
state; medians over --rounds blocks. Process settings as tune.py's
(runtime.CLI), numpy's BLAS on one thread included: the linear checks'
eigenvalues run while the simulation does.

    python benchmarks/dev/tune_step.py [--steps 5] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5, help="steps per timed block")
    ap.add_argument("--rounds", type=int, default=5, help="blocks per scheme, alternating")
    args = ap.parse_args()
    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import jax

    from dsude_jax import tune
    from dsude_jax.studies import tuning as tu
    from dsude_jax.tune import problem

    jb = tune.resolve(tune.TuneConfig.preset("paper"))
    cfg, sc, pop = jb.cfg, jb.sc, jb.pop
    tuner, _ = problem.build_tuner(cfg, sc, pop)
    one = copy.copy(tuner)
    one.devices = jax.local_devices()[:1]
    one.__post_init__()
    t = cfg.tuning
    starts = problem.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
    schemes = {}
    for label, tn in ((f"{len(jax.local_devices())} devices", tuner), ("1 device", one)):
        schemes[f"gradient step, {label}"] = tn
        schemes[f"CMA-ES step, {label}"] = tu.CMASearch(tn, popsize=t.popsize, sigma=t.sigma)
    states = {k: m.init(starts) for k, m in schemes.items()}
    for k, m in schemes.items():  # compile
        m.step(states[k])

    def block(k):
        s = states[k]
        t0 = time.perf_counter()
        for _ in range(args.steps):
            s, _ = schemes[k].step(s)
        return (time.perf_counter() - t0) / args.steps

    times = {k: [] for k in schemes}
    for _ in range(args.rounds):
        for k in schemes:
            times[k].append(block(k))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"# {platform.machine()}: {os.cpu_count()} CPUs; jax {jax.__version__}; tune.py --preset paper: "
        f"{tuner.K} airframes, dt = {tuner.scenario.dt:g} s, T = {tuner.scenario.T:g} s; "
        f"medians of {args.rounds} blocks of {args.steps} steps"
    )
    for k, v in med.items():
        base = med[k.split(",")[0] + ", 1 device"]
        print(f"{k:32s} {1e3 * v:8.1f} ms/step   one device / this {base / v:5.2f}x")


if __name__ == "__main__":
    main()
