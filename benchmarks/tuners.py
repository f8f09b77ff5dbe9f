"""Tuning methods at equal wall time, on the same loss, constraints and admissibility checks.

For each preset of tune.py (nominal: the nominal airframe at 1 ms; robust: the
paper preset, the nominal airframe and 31 of the default population at 5 ms)
and each seed, the default method (tune.py's, "hybrid": CMA-ES then gradient
steps from its best points) runs its configured steps; its wall time is then
the budget of each other method:

- adam: plain gradient descent as tune.py ran it before (optax Adam from 4
  starts, Table 1 / Table 3 and perturbations, lr 0.05, backtracking);
- random: the (1 + 16) random search in log-gains;
- cma: CMA-ES alone (the ``cma`` package, popsize 16);
- cma+grad at the same split is the default itself.

Programs are compiled before the clock starts (one warm-up step per method).
Each method's result is its best admissible loss. Prints one table and, last,
``default/random R1 default/cma R2``: the median best loss of the default over
that of the other method, the worse (larger) of the two presets; below 1 means
the default wins. Writes benchmarks/results/tuners.json.

    python benchmarks/tuners.py                 # both presets, 3 seeds (about 25 minutes on 2 cores)
    python benchmarks/tuners.py --seeds 1 --presets nominal
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--presets", default="nominal,robust")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "tuners.json"))
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from provenance import provenance

    origin = provenance()  # the commit that runs, not whatever is checked out when it ends

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import numpy as np

    from dsude_jax import tune
    from dsude_jax.studies import tuning as tu
    from dsude_jax.tune import problem

    names = {"nominal": "nominal", "robust": "paper"}
    results = {}
    for preset in args.presets.split(","):
        rows = {m: [] for m in ("default", "adam", "random", "cma")}
        for seed in range(args.seeds):
            jb = tune.resolve(tune.TuneConfig.preset(names[preset], seed=seed))
            cfg, sc, pop = jb.cfg, jb.sc, jb.pop
            tuner, default = problem.build_tuner(cfg, sc, pop)
            t = cfg.tuning
            methods = {
                "default": default,
                "adam": tu.Tuner(
                    tuner.scenario,
                    weights=tuner.weights,
                    learning_rate=0.05,
                    alpha_max=tuner.alpha_max,
                    damping_min=tuner.damping_min,
                    corner_damping_min=tuner.corner_damping_min,
                    delay_factor=tuner.delay_factor,
                    nominal_weight=tuner.nominal_weight,
                ),
                "random": tu.RandomSearch(tuner, popsize=t.popsize, sigma=t.sigma, seed=seed),
                "cma": tu.CMASearch(tuner, popsize=t.popsize, sigma=t.sigma, seed=seed),
            }
            starts = problem.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
            for m in methods.values():  # compile every program before any clock starts
                s = m.init(starts)
                s, _ = m.step(s)
            if isinstance(default, tu.HybridSearch):  # and the gradient phase's
                d = tu.HybridSearch(tuner, sample_steps=1, popsize=t.popsize, sigma=t.sigma, keep=t.starts)
                s = d.init(starts)
                for _ in range(2):
                    s, _ = d.step(s)
            budget = None
            for name in ("default", "adam", "random", "cma"):
                m = methods[name]
                t0 = time.perf_counter()
                s = m.init(starts)
                n_cand = 0
                while (budget is None and s.step < t.steps) or (
                    budget is not None and time.perf_counter() - t0 < budget
                ):
                    s, info = m.step(s)
                    n_cand += len(info["loss"])
                wall = time.perf_counter() - t0
                if budget is None:
                    budget = wall
                _, best = m.best(s)
                rows[name].append(dict(seed=seed, best_loss=best, wall_s=wall, steps=int(s.step), candidates=n_cand))
                print(
                    f"{preset:8s} seed {seed} {name:8s} best {best:.4f}  {s.step:4d} steps  {wall:6.1f} s", flush=True
                )
        results[preset] = rows

    print()
    print(f"{'preset':8s} {'method':8s} {'median best loss':>17s} {'min':>8s} {'max':>8s} {'steps':>6s} {'wall s':>7s}")
    med = {}
    for preset, rows in results.items():
        for name, r in rows.items():
            losses = [x["best_loss"] for x in r]
            med[(preset, name)] = float(np.median(losses))
            print(
                f"{preset:8s} {name:8s} {np.median(losses):17.4f} {min(losses):8.4f} {max(losses):8.4f} "
                f"{int(np.median([x['steps'] for x in r])):6d} {np.median([x['wall_s'] for x in r]):7.1f}"
            )
    ratio = {other: max(med[(p, "default")] / med[(p, other)] for p in results) for other in ("random", "cma", "adam")}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(
            dict(
                **origin,
                results=results,
                median=[dict(preset=p, method=m, best_loss=v) for (p, m), v in med.items()],
                ratios=ratio,
            ),
            f,
            indent=1,
        )
    print(f"default/random {ratio['random']:.3f} default/cma {ratio['cma']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
