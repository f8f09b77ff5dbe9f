"""The main job as the README runs it, and what the docs ship from it.

Runs ``python tuning/tune.py --preset paper`` (a subprocess, exactly the README's
command) into a fresh folder, then:

- writes benchmarks/results/main_job.json: the run's report.json (with its time by phase,
  compile time apart: the job's ``profile``; an empty compilation cache of its own) and
  report.txt, its wall time, the command and commit (``benchmarks/report.py`` renders the report into
  docs/tuning.md and the headline table into the README), and the profile of a second run of the
  same job on the compilation cache the first one filled (``second_run``: a user's next run);
- copies the run's gains.json to docs/tuned_gains_fleet.json and its response.png and
  margins.png to docs/figures/tuned_response.png and tuned_margins.png.

So the shipped tuned gains and the figures beside them are this command's output.

``--baseline DIR`` times a change instead: the job of another checkout (a baseline commit's
worktree, ``git worktree add --detach DIR REV``, run with its own package) and this one's,
alternately, baseline first, ``--repeats`` times each, every run with an empty compilation
cache of its own. It writes benchmarks/results/main_job_ab.json: each run's checkout, commit,
wall time and profile, the median of each phase and the ratio, and whether every run's
report equals this checkout's first one apart from times (docs/performance.md renders it).
It leaves main_job.json and the shipped gains alone.

    python benchmarks/main_job.py            # 6-7 min on a 2-core AMD EPYC (two runs)
    python benchmarks/main_job.py --no-save  # run and print only
    python benchmarks/main_job.py --baseline /tmp/base --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TIMES = ("profile", "tuning_line", "wall_s", "time_s")  # report keys that hold times, besides "...seconds..."


def run_job(root: str, out: str, cache: str | None = None) -> tuple[float, dict, str]:
    """``root``'s tune.py --preset paper into ``out`` with its own package and the compilation cache
    ``cache`` (None: an empty one of its own): (wall [s], report.json, report.txt); exits where the
    job fails."""
    cmd = [sys.executable, os.path.join(root, "tuning", "tune.py"), "--preset", "paper", "--out", out]
    # an empty compilation cache of its own, as on a fresh machine: the profile's compile times are whole
    env = dict(os.environ, DSUDE_JAX_CACHE=cache or out + "-xla", PYTHONPATH=root)
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, cwd=root, env=env).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"main_job.py: {os.path.relpath(root)}'s tune.py exited {rc}")
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    with open(os.path.join(out, "report.txt")) as f:
        return wall, report, f.read()


def _untimed(x):
    """A report without what holds times (the same job's runs differ only there)."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k not in TIMES and "seconds" not in k}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def ab(baseline: str, repeats: int, save, origin: dict) -> int:
    """Baseline and this checkout's job alternately (``--baseline``)."""
    from provenance import commit

    sides = {"baseline": os.path.abspath(baseline), "this": ROOT}
    runs, reports = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            for side, root in sides.items():
                wall, report, _ = run_job(root, os.path.join(tmp, f"{side}{i}"))
                runs.append(dict(side=side, commit=commit(root), wall_s=round(wall, 1), profile=report["profile"]))
                reports.append(_untimed(report))
                print(f"{side} ({runs[-1]['commit']}): {wall:.0f} s")
    first = reports[1]  # this checkout's first
    for r, rep in zip(runs, reports):
        r["same_report"] = rep == first
    phases = [r["phase"] for r in runs[0]["profile"]]
    med = {}
    for side in sides:
        mine = [r for r in runs if r["side"] == side]
        med[side] = {p: [statistics.median(next(x[k] for x in r["profile"] if x["phase"] == p) for r in mine)
                         for k in ("wall_s", "compile_s")] for p in phases}  # fmt: skip
        med[side]["whole command"] = [statistics.median(r["wall_s"] for r in mine), None]
    save("main_job_ab", dict(job="python tuning/tune.py --preset paper", repeats=repeats, runs=runs, medians=med,
                             same_report=all(r["same_report"] for r in runs)), origin)  # fmt: skip
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-save", action="store_true", help="leave benchmarks/results and docs/ as they are")
    ap.add_argument("--baseline", metavar="DIR", help="another checkout whose job to time beside this one's")
    ap.add_argument("--repeats", type=int, default=2, help="with --baseline: runs of each (default 2)")
    args = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    from provenance import provenance, save

    origin = provenance()  # the commit that runs, not whatever is checked out when it ends
    if args.baseline:
        if not os.path.isfile(os.path.join(args.baseline, "tuning", "tune.py")):
            print(f"main_job.py: --baseline {args.baseline}: not a checkout (no tuning/tune.py)", file=sys.stderr)
            return 2
        if args.repeats < 1:
            print(f"main_job.py: --repeats: an integer >= 1, got {args.repeats}", file=sys.stderr)
            return 2
        return ab(args.baseline, args.repeats, (lambda *a: None) if args.no_save else save, origin)

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        wall, report, text = run_job(ROOT, out)
        print(f"main job: {wall:.0f} s")
        # the same job again on the compilation cache the first one filled: what is left is run time,
        # tracing, and loading the compiled programs
        wall2, report2, _ = run_job(ROOT, os.path.join(tmp, "again"), cache=out + "-xla")
        print(f"again, the cache warm: {wall2:.0f} s")
        if args.no_save:
            return 0
        same = _untimed(report2) == _untimed(report)
        second = dict(wall_s=round(wall2, 1), profile=report2["profile"], same_report=same)
        save("main_job", dict(job="python tuning/tune.py --preset paper", wall_s=round(wall, 1), report=report,
                              report_txt=text, second_run=second), origin)  # fmt: skip
        shutil.copyfile(os.path.join(out, "gains.json"), os.path.join(ROOT, "docs", "tuned_gains_fleet.json"))
        for name in ("response", "margins"):
            shutil.copyfile(
                os.path.join(out, f"{name}.png"), os.path.join(ROOT, "docs", "figures", f"tuned_{name}.png")
            )
        print("wrote docs/tuned_gains_fleet.json, docs/figures/tuned_response.png, docs/figures/tuned_margins.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
