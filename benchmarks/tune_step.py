"""One tune.py step, as Tuner.step runs it against the step it replaced.

Tuner.step takes the candidate's loss (which decides acceptance) from the same
value_and_grad that gives the next step's gradient, does the candidate's linear
checks in numpy while that runs, and shards the starts over the local devices
(one per core, as tune.py sets up). The step before ran on one device:
value_and_grad at z, then a forward evaluation of the candidate, then the
checks (``Tuner(devices=one).step(s, cache=False)``; the same iterates,
tests/test_tuning.py). Timed in this process on the paper preset (dt = 1 ms,
20 s, 4 starts, Table 1's peaks as caps): now, now on one device, and before,
alternating blocks of --steps steps from the same state; medians over --rounds
blocks. tuning/tune.py runs with OPENBLAS_NUM_THREADS=1 (see there); set it
here too for its figures.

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
    kw = dict(
        constraint=T.Constraint55(t["margin"]),
        weights=T.LossWeights(peak=t["peak_weight"], effort=t["effort_weight"], peak_cap=cap),
        optimizer=t["optimizer"],
        learning_rate=t["learning_rate"],
        steps=t["steps"],
        clip=t["clip"],
    )
    tuner, tuner1 = T.Tuner(sc, **kw), T.Tuner(sc, devices=jax.local_devices()[:1], **kw)
    rng = np.random.default_rng(t["seed"])
    starts = [dj.DSUDEGains.table3(), dj.DSUDEGains.table1()]
    z0 = tuner.constraint.params(starts[0])
    while len(starts) < t["starts"]:
        z = dj.DSUDEGains(*(v + 0.2 * rng.standard_normal(np.shape(v)) * np.isfinite(v) for v in z0))
        starts.append(dj.DSUDEGains(*(np.asarray(v) for v in tuner.constraint.gains(z))))
    s0 = tuner.init(starts)
    schemes = {
        f"Tuner.step, {tuner._n_devices} device(s) (now)": (tuner, True),
        "Tuner.step, 1 device": (tuner1, True),
        "Tuner.step(cache=False), 1 device (before)": (tuner1, False),
    }
    for tn, cache in schemes.values():  # compile
        tn.step(s0, cache=cache)

    def block(tn, cache):
        s = s0
        t0 = time.perf_counter()
        for _ in range(args.steps):
            s, _ = tn.step(s, cache=cache)
        jax.block_until_ready(s.z)
        return (time.perf_counter() - t0) / args.steps

    times = {k: [] for k in schemes}
    for _ in range(args.rounds):
        for k, (tn, cache) in schemes.items():
            times[k].append(block(tn, cache))
    med = {k: statistics.median(v) for k, v in times.items()}
    before = med[list(schemes)[-1]]
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}; tune.py --preset paper: "
        f"dt = {sc.dt:g} s, T = {sc.T:g} s, {len(starts)} starts; "
        f"medians of {args.rounds} blocks of {args.steps} steps; "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')} (tuning/tune.py sets 1)"
    )
    for k, v in med.items():
        print(f"{k:45s} {1e3 * v:7.1f} ms/step   before / this {before / v:5.2f}x")


if __name__ == "__main__":
    main()
