"""One robust-loop tuning step of the main job, on a run's adversarial set, in this checkout or another.

Builds the robust loop's Tuner as ``tune.robust`` does (the paper preset's 32 members, the
first ``--held`` airframes of ``--robust``'s adversarial set as the guard, held at the
search's scenario) and times ``Tuner.score(grad=True)`` on the run's gains, the call each of
the loop's gradient steps makes, and a CMA-ES step and a gradient step of the main tuning
(4 starts) beside it: medians of ``--rounds`` blocks of 5; then a round's search of the gains
(``tuning.falsify_sims`` simulations), the median of ``--rounds`` seeds. ``--root DIR`` imports the package
of another checkout (a baseline's worktree) instead of this one's, so that two commits'
steps compare on one host, run by run.

    python benchmarks/dev/robust_step.py --robust runs/tune/robust.json
    python benchmarks/dev/robust_step.py --robust runs/tune/robust.json --root /tmp/base
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robust", required=True, help="a run's robust.json (its adversarial set and gains)")
    ap.add_argument("--held", type=int, default=25, help="airframes of the set the guard holds (default 25)")
    ap.add_argument("--rounds", type=int, default=5, help="timed blocks of 5 calls each (default 5)")
    ap.add_argument("--root", default=os.path.join(HERE, "..", ".."), help="the checkout whose package runs")
    args = ap.parse_args(argv)
    if not os.path.exists(args.robust):
        print(f"robust_step.py: --robust: no file {args.robust}", file=sys.stderr)
        return 2
    sys.path.insert(0, os.path.abspath(args.root))
    import numpy as np

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    from dsude_jax import tune
    from dsude_jax.studies import tuning as tu
    from dsude_jax.tune import problem, robust
    from dsude_jax.tune.baselines import reference_gains
    from dsude_jax.tune.checks import worst_search

    with open(args.robust) as f:
        saved = json.load(f)
    jb = tune.resolve(tune.TuneConfig.preset("paper"))
    cfg, t = jb.cfg, jb.cfg.tuning
    g = dj.DSUDEGains(**{k: np.asarray(v) for k, v in saved["gains"].items()})
    p, _ = worst_search(cfg, jb, g, t.controller, 0, int(t.worst_batch), "tuned")  # the search's scenario
    loop = robust._Loop(cfg, jb, reference_gains(jb, None), g)
    loop.added = saved["added"][: args.held]
    loop.hold(p.scenario)
    tn = loop.tuner
    z = tn.stack([g])
    main, _ = problem.build_tuner(cfg, jb.sc, jb.pop)
    starts = problem.starts_for(cfg, main, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
    cma = tu.CMASearch(main, popsize=t.popsize, sigma=t.sigma)
    s_cma, s_adam = cma.init(starts), main.init(starts)
    calls = {
        "robust step (Tuner.score, grad)": lambda: tn.score(z, grad=True),
        "CMA-ES step (16 candidates)": lambda: cma.step(s_cma),
        "gradient step (4 starts)": lambda: main.step(s_adam),
    }
    for f in calls.values():  # compile
        f()
    times = {k: [] for k in calls}
    for _ in range(args.rounds):
        for k, f in calls.items():
            t0 = time.perf_counter()
            for _ in range(5):
                f()
            times[k].append((time.perf_counter() - t0) / 5)
    # the loop's other half: one round's search of the gains (seeds 1, 2, ...: the loop's own)
    search = f"falsify search ({t.falsify_sims} simulations)"
    times[search] = []
    for seed in range(args.rounds + 1):
        t0 = time.perf_counter()
        worst_search(cfg, jb, g, t.controller, 1 + seed, int(t.falsify_sims), "tuned")
        if seed:  # the first compiles
            times[search].append(time.perf_counter() - t0)
    print(f"# {os.path.abspath(args.root)}: {len(loop.added)} guard airframes, medians of {args.rounds} blocks of 5"
          f" (the search: of {args.rounds} searches)")  # fmt: skip
    for k, v in times.items():
        print(f"{k:34s} {1e3 * statistics.median(v):7.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
