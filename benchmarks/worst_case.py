"""Worst-case search: the combined verifier (a budget of simulations) against gradient ascent,
random sampling and CMA-ES at equal wall time.

Three gain sets on the paper's airframe (dsude_jax.studies.worst, the objective of
tuning/worst.py: the peak |error| after 5 s over the 20 deg failure limit):

- often: RDSUDE with Table 1's gains on the default population (about 4.5 %
  of its draws fail, docs/montecarlo.md);
- rarely: tuned gains (benchmarks/data/worst_case_gains.json) on the default
  population with the dead time's range widened to 20-70 ms (``--rare-td-high``;
  its failure rate in 100,000 draws is measured by ``--calibrate``);
- tuned: the same gains on the default population (0 failures in 10,000 draws).

The gains are a main job's output frozen with the results measured on them (an
earlier version of the job, best loss 2.3711; docs/tuned_gains_fleet.json is what
the job writes today): the rare case is calibrated for them, and a benchmark whose
gains moved with every change to the tuner would not compare from run to run.

For each case and seed the gradient, random and CMA-ES searches get the same budget
of wall time, their programs compiled before the clock starts; the combined search
(``studies.worst.combined_search``, the tune job's verifier) gets a budget of
``--sims`` simulations instead, the same on every machine, and its wall time is
reported. Each starts from the seed's draws. Per method and case: the falsification
rate (the share of seeds that found a failure), the median simulations and seconds
to the first failure (over the seeds that found one), the median simulations run,
and the median and largest worst peak found. Writes benchmarks/results/worst_case.json
(benchmarks/report.py renders it into docs/worst_case.md).

    python benchmarks/worst_case.py                      # 3 cases x 4 methods x 3 seeds (about 30 min)
    python benchmarks/worst_case.py --cases tuned --seeds 1 --budget 20
    python benchmarks/worst_case.py --calibrate 100000   # the rare case's failure rate by sampling
    python benchmarks/worst_case.py --cases tuned --tuned-gains runs/tune/gains.json --no-save
    python benchmarks/worst_case.py --cases tuned --airframe examples/airframes/heavy_slow.toml \
        --tuned-gains runs/heavy/gains.json --no-save     # another airframe's population
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
CASES = ("often", "rarely", "tuned")
METHODS = ("combined", "gradient", "random", "cma")


def problem(case: str, rare_td_high: float, tuned_gains: str | None = None, airframe: str | None = None):
    import dsude_jax as dj
    from dsude_jax.studies import worst as W
    from dsude_jax.studies.uncertainty import population_from_config

    tuned = dj.DSUDEGains.load(tuned_gains or os.path.join(ROOT, "benchmarks", "data", "worst_case_gains.json"))
    if airframe:  # the tuned case on the airframe's own population, as the tune job checks it
        from dsude_jax import tune
        from dsude_jax.tune.problem import mc_scenario

        if case != "tuned":
            raise SystemExit("worst_case.py: --airframe runs the tuned case only (--cases tuned)")
        jb = tune.resolve(tune.TuneConfig.preset("paper"), airframe)
        return W.Problem(mc_scenario(jb), tuned, jb.pop, "dsude", name="tuned")
    sc = dj.paper_scenario(noise_period=5e-3)
    if case == "often":
        return W.Problem(sc, dj.DSUDEGains.table1(), population_from_config({}), "rdsude", name="rdsude")
    if case == "rarely":
        pop = population_from_config({"DeadTime": {"high": rare_td_high}})
        return W.Problem(sc, tuned, pop, "dsude", name="tuned")
    return W.Problem(sc, tuned, population_from_config({}), "dsude", name="tuned")


def calibrate(n: int, rare_td_high: float, chunk: int = 4096) -> dict:
    """The rare case's failure rate over n population draws (the Monte Carlo run's own code)."""
    import numpy as np

    from dsude_jax.studies import montecarlo as mc

    p = problem("rarely", rare_td_high)
    res = mc.run(p.nominal, [mc.Config("tuned", p.gains, "dsude")], p.pop, n, seed=0, chunk=chunk)
    bad = mc.failed(res, "tuned", p.limit_deg)
    lo, hi = mc.wilson(int(bad.sum()), n)
    peak = np.degrees(np.asarray(res["tuned/peak"])).max(axis=1)
    return dict(n=n, failures=int(bad.sum()), rate=float(bad.mean()), wilson95=[lo, hi],
                max_peak_deg=float(np.nanmax(peak)), td_high=rare_td_high)  # fmt: skip


def run_method(p, method: str, seed: int, budget: float, starts: int, batch: int, sims: int):
    from dsude_jax.studies import worst as W

    if method == "combined":
        W.combined_search(p, sims=2 * batch, seed=seed + 1000, batch=batch, starts=starts)  # compile
        return W.combined_search(p, sims=sims, seed=seed, batch=batch, starts=starts)
    if method == "gradient":
        W.gradient_search(p, starts=starts, seed=seed + 1000, rounds=1, budget_s=None)  # compile
        return W.gradient_search(p, starts=starts, seed=seed, budget_s=budget)
    search = W.random_search if method == "random" else W.cma_search
    search(p, batch=batch, seed=seed + 1000, rounds=1, budget_s=None)  # compile
    return search(p, batch=batch, seed=seed, budget_s=budget)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=45.0, help="seconds per method, case and seed (but combined)")
    ap.add_argument("--sims", type=int, default=4096, help="combined: simulations per case and seed")
    ap.add_argument("--starts", type=int, default=16, help="gradient search: starts in one batch")
    ap.add_argument("--batch", type=int, default=64, help="random and CMA-ES: runs per batch")
    ap.add_argument("--rare-td-high", type=float, default=0.07)
    ap.add_argument(
        "--tuned-gains",
        help="gains.json of the rarely and tuned cases (default: benchmarks/data/worst_case_gains.json)",
    )
    ap.add_argument("--airframe", help="airframe file: the tuned case on its population (default: the paper's)")
    ap.add_argument("--calibrate", type=int, metavar="N", help="only: the rare case's failure rate over N draws")
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import numpy as np
    from provenance import save

    if args.calibrate:
        t = time.perf_counter()
        cal = calibrate(args.calibrate, args.rare_td_high)
        cal["wall_s"] = round(time.perf_counter() - t, 1)
        print(cal)
        if not args.no_save:
            save("worst_case_calibration", cal)
        return 0

    cases, methods = args.cases.split(","), args.methods.split(",")
    runs = {c: {m: [] for m in methods} for c in cases}
    for case in cases:
        p = problem(case, args.rare_td_high, args.tuned_gains, args.airframe)
        for seed in range(args.seeds):
            for method in methods:
                f = run_method(p, method, seed, args.budget, args.starts, args.batch, args.sims)
                s = f.summary()
                worst = f.worst(1)[0]
                peak = float("inf") if worst["diverged"] else max(worst["peak_deg"])  # inf: diverged
                row = dict(seed=seed, **s, worst_peak_deg=peak, worst_params=worst["params"])
                runs[case][method].append(row)
                ff = s["first_failure"]
                first = "none" if ff is None else ff
                print(f"{case:7s} {method:8s} seed {seed}: {s['simulations']}, first failure {first}, "
                      f"worst peak {row['worst_peak_deg']:.2f} deg", flush=True)  # fmt: skip
    table = {}
    for case in cases:
        table[case] = {}
        for method in methods:
            rows = runs[case][method]
            hits = [r["first_failure"] for r in rows if r["first_failure"] is not None]
            peaks = [r["worst_peak_deg"] for r in rows]
            table[case][method] = dict(
                falsification_rate=len(hits) / len(rows),
                sims_to_first_failure=float(np.median([h["forward"] + h["gradient"] for h in hits])) if hits else None,
                seconds_to_first_failure=float(np.median([h["seconds"] for h in hits])) if hits else None,
                sims_median=float(np.median([sum(r["simulations"].values()) for r in rows])),
                seconds_median=float(np.median([r["seconds"] for r in rows])),
                worst_peak_deg_median=float(np.median(peaks)),
                worst_peak_deg_max=float(np.max(peaks)),
            )
            print(case, method, table[case][method])
    if not args.no_save:
        save(
            "worst_case",
            dict(
                budget_s=args.budget,
                sims=args.sims,
                seeds=args.seeds,
                starts=args.starts,
                batch=args.batch,
                rare_td_high=args.rare_td_high,
                table=table,
                runs=runs,
            ),  # fmt: skip
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
