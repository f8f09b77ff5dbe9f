"""One tune.py step, as Tuner.step runs it against the two-simulation step it replaced.

Tuner.step takes the candidate's loss (which decides acceptance) from the same
value_and_grad that gives the next step's gradient, and does the candidate's
linear checks in numpy while that runs; ``Tuner.step(s, cache=False)`` is the
step before: value_and_grad at z, then a forward evaluation of the candidate,
then the checks (the same iterates, tests/test_tuning.py). Both timed in this
process on the paper preset (dt = 1 ms, 20 s, 4 starts, Table 1's peaks as
caps), alternating blocks of --steps steps from the same state; medians over
--rounds blocks. tuning/tune.py runs with OPENBLAS_NUM_THREADS=1 (see there);
set it here too for its figures.

    OPENBLAS_NUM_THREADS=1 python benchmarks/tune_step.py [--steps 10] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10, help="steps per timed block")
    ap.add_argument("--rounds", type=int, default=5, help="blocks per scheme, alternating")
    args = ap.parse_args()
    import dsude_jax as dj

    dj.use_host_devices()  # as tune.py does
    dj.use_cpu_loop_kernels()
    import jax
    import numpy as np

    from dsude_jax import tuning as T
    from dsude_jax.tune_cli import PRESETS

    warnings.simplefilter("ignore", dj.DtWarning)
    cfg = copy.deepcopy(PRESETS["paper"])
    t = cfg["tuning"]
    sc = T._scenario_from(cfg)
    peak1 = np.degrees(np.asarray(dj.evaluate(sc, dj.DSUDEGains.table1()).peak))
    cap = tuple(peak1 * t["peak_cap_factor"])
    tuner = T.Tuner(
        sc,
        constraint=T.Constraint55(t["margin"]),
        weights=T.LossWeights(peak=t["peak_weight"], effort=t["effort_weight"], peak_cap=cap),
        optimizer=t["optimizer"],
        learning_rate=t["learning_rate"],
        steps=t["steps"],
        clip=t["clip"],
    )
    rng = np.random.default_rng(t["seed"])
    starts = [dj.DSUDEGains.table3(), dj.DSUDEGains.table1()]
    z0 = tuner.constraint.params(starts[0])
    while len(starts) < t["starts"]:
        z = dj.DSUDEGains(*(v + 0.2 * rng.standard_normal(np.shape(v)) * np.isfinite(v) for v in z0))
        starts.append(dj.DSUDEGains(*(np.asarray(v) for v in tuner.constraint.gains(z))))
    s0 = tuner.init(starts)
    for cache in (True, False):  # compile both
        tuner.step(s0, cache=cache)

    def block(cache):
        s = s0
        t0 = time.perf_counter()
        for _ in range(args.steps):
            s, _ = tuner.step(s, cache=cache)
        jax.block_until_ready(s.z)
        return (time.perf_counter() - t0) / args.steps

    times = {True: [], False: []}
    for _ in range(args.rounds):
        for cache in (True, False):
            times[cache].append(block(cache))
    new, old = statistics.median(times[True]), statistics.median(times[False])
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}; tune.py --preset paper: "
        f"dt = {sc.dt:g} s, T = {sc.T:g} s, {len(starts)} starts; "
        f"medians of {args.rounds} blocks of {args.steps} steps; "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')} (tuning/tune.py sets 1)"
    )
    print(f"Tuner.step (one simulation)          {1e3 * new:7.1f} ms/step")
    print(f"Tuner.step(cache=False) (two, before) {1e3 * old:7.1f} ms/step")
    print(f"before / now: {old / new:.2f}x")


if __name__ == "__main__":
    main()
