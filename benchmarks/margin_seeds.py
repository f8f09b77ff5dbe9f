"""How much the report's margin verdict rests on its search's seed.

The tune job's target "worst airframe found within the margin" is one combined search
(``tuning.worst_sims`` simulations, seed ``check_seed``) of the tuned gains, at the Monte Carlo
check's scenario (``tune.checks.worst_search``, what the report runs). Another seed searches
the same box and finds other airframes. Per gain file, this runs that search with each of
``--seeds`` and records the closeness to failing of the worst airframe each one found, its peak,
and whether it is past the margin (``tuning.adversarial_margin``) or fails. The robust loop's
buffer (``tuning.adversarial_buffer``) and its clean searches (``tuning.clean_searches``) are
there so that a user's search with another seed agrees with the report's verdict; this is the
measure of whether they do. Writes benchmarks/results/margin_seeds.json (benchmarks/report.py
renders it into docs/tuning.md).

    python benchmarks/margin_seeds.py                                 # docs/tuned_gains_fleet.json, seeds 0-15
    python benchmarks/margin_seeds.py --gains runs/tune/gains.json old=/tmp/old.json --seeds 0 1 2 --no-save
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)


def searched(path: str, seeds: list[int], airframe: str | None) -> dict:
    """The report's search of the gains in ``path`` with each seed: closeness, peak, failed, seconds."""
    import numpy as np

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)  # the tune job's process settings: its devices, its bits
    from dsude_jax import tune
    from dsude_jax.tune.checks import worst_search
    from dsude_jax.tune.problem import resolve

    cfg = tune.TuneConfig.preset("paper")
    jb = resolve(cfg, airframe)
    t = jb.cfg.tuning
    g = dj.DSUDEGains.load(path)
    rows = []
    for s in seeds:
        t0 = time.perf_counter()
        _, found = worst_search(jb.cfg, jb, g, t.controller, s, int(t.worst_sims), "tuned")
        w = found.worst(1)[0]
        rows.append(
            dict(
                seed=s,
                closeness=float(w["score"]),
                peak_deg=w["peak_deg"],
                failed=bool(w["failed"]),
                past_margin=bool(w["score"] > t.adversarial_margin),
                seconds=round(time.perf_counter() - t0, 1),
            )
        )
        print(f"{path} seed {s}: closeness {w['score']:.3f}, {rows[-1]['seconds']} s", flush=True)
    c = np.asarray([r["closeness"] for r in rows])
    return dict(
        gains=os.path.relpath(path, ROOT) if os.path.abspath(path).startswith(os.path.abspath(ROOT)) else path,
        margin=float(t.adversarial_margin),
        aim=float(t.aim),
        sims=int(t.worst_sims),
        rows=rows,
        median=float(np.median(c)),
        max=float(c.max()),
        past_margin=int(sum(r["past_margin"] for r in rows)),
        failed=int(sum(r["failed"] for r in rows)),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--gains", nargs="+", default=[os.path.join(ROOT, "docs", "tuned_gains_fleet.json")],
        help="gains files (DSUDEGains.load), each NAME=PATH or PATH",
    )  # fmt: skip
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(16)))
    ap.add_argument("--airframe", help="airframe file (default: the paper's)")
    ap.add_argument("--no-save", action="store_true", help="print only")
    args = ap.parse_args(argv)
    named = {}
    for item in args.gains:
        name, _, path = item.rpartition("=")
        if not os.path.exists(path):
            print(f"margin_seeds.py: --gains: no file {path}", file=sys.stderr)
            return 2
        named[name or os.path.relpath(path, ROOT)] = path
    sys.path.insert(0, HERE)
    from provenance import provenance, save

    origin = provenance()
    out = {name: searched(path, args.seeds, args.airframe) for name, path in named.items()}
    for name, r in out.items():
        print(f"{name}: median {r['median']:.3f}, max {r['max']:.3f}, past the margin {r['past_margin']} "
              f"of {len(r['rows'])}, failures {r['failed']}")  # fmt: skip
    if not args.no_save:
        save("margin_seeds", dict(airframe=args.airframe or "paper", sets=out), origin)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
