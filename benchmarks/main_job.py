"""The main job as the README runs it, and what the docs ship from it.

Runs ``python tuning/tune.py --preset paper`` (a subprocess, exactly the README's
command) into a fresh folder, then:

- writes benchmarks/results/main_job.json: the run's report.json (with its time by phase,
  compile time apart: the job's ``profile``; an empty compilation cache of its own) and
  report.txt, its wall time, the command and commit (``benchmarks/report.py`` renders the report into
  docs/tuning.md and the headline table into the README);
- copies the run's gains.json to docs/tuned_gains_fleet.json and its response.png and
  margins.png to docs/figures/tuned_response.png and tuned_margins.png.

So the shipped tuned gains and the figures beside them are this command's output.

    python benchmarks/main_job.py            # about 10 min on a 2-core CPU
    python benchmarks/main_job.py --no-save  # run and print only
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--no-save", action="store_true", help="leave benchmarks/results and docs/ as they are")
    args = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    from provenance import provenance, save

    origin = provenance()  # the commit that runs, not whatever is checked out when it ends

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        cmd = [sys.executable, os.path.join(ROOT, "tuning", "tune.py"), "--preset", "paper", "--out", out]
        # an empty compilation cache of its own, as on a fresh machine: the profile's compile times are whole
        env = dict(os.environ, DSUDE_JAX_CACHE=os.path.join(tmp, "xla"))
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        wall = time.perf_counter() - t0
        if rc != 0:
            print(f"main_job.py: tune.py exited {rc}", file=sys.stderr)
            return rc
        with open(os.path.join(out, "report.json")) as f:
            report = json.load(f)
        with open(os.path.join(out, "report.txt")) as f:
            text = f.read()
        print(f"main job: {wall:.0f} s")
        if args.no_save:
            return 0
        save("main_job", dict(job="python tuning/tune.py --preset paper", wall_s=round(wall, 1), report=report,
                              report_txt=text), origin)  # fmt: skip
        shutil.copyfile(os.path.join(out, "gains.json"), os.path.join(ROOT, "docs", "tuned_gains_fleet.json"))
        for name in ("response", "margins"):
            shutil.copyfile(
                os.path.join(out, f"{name}.png"), os.path.join(ROOT, "docs", "figures", f"tuned_{name}.png")
            )
        print("wrote docs/tuned_gains_fleet.json, docs/figures/tuned_response.png, docs/figures/tuned_margins.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
