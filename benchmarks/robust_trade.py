"""What robustness costs the typical airframe: the main job's robust loop over its margin.

Runs ``tuning/tune.py`` (the README's main job, or ``--airframe FILE``) once with the robust
loop off (``tuning.adversarial_rounds=0``), then, for each margin, resumes a copy of that
run with the loop on and ``tuning.adversarial_margin`` set (``--resume`` continues from the
main search's last checkpoint, so every margin starts from the same gains, bit for bit).
Per run, from its report.json: the fleet median RMS and the failures of the Monte Carlo check
(10,000 fresh airframes, seed 0), the worst peak the report's worst-case search finds (the
combined search, 4096 simulations, seed 0), the robust rounds and the command's wall time.

Writes benchmarks/results/robust_trade.json (benchmarks/report.py renders it into
docs/tuning.md) and docs/figures/robust_trade.png: the fleet median against the worst peak
found, one point per margin.

    python benchmarks/robust_trade.py                         # the paper's airframe: the main job, then once per margin
    python benchmarks/robust_trade.py --margins 0.75 0.5 --no-save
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


def run(out: str, sets: list[str], airframe: str | None, resume: bool) -> tuple[dict, float]:
    cmd = [sys.executable, os.path.join(ROOT, "tuning", "tune.py"), "--preset", "paper", "--out", out, "--no-progress"]
    cmd += ["--airframe", airframe] if airframe else []
    cmd += [x for s in sets for x in ("--set", s)] + (["--resume"] if resume else [])
    t = time.perf_counter()
    rc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL).returncode
    wall = time.perf_counter() - t
    if rc != 0:
        raise SystemExit(f"robust_trade.py: {' '.join(cmd)} exited {rc}")
    with open(os.path.join(out, "report.json")) as f:
        return json.load(f), wall


def row(rep: dict, margin: float | None, wall: float) -> dict:
    mc, w = rep["mc"]["tuned"], rep["worst"]["tuned"]
    rounds = rep.get("robust", {}).get("rounds", [])
    return dict(
        margin=margin,
        rms_p50=mc["rms_p50"],
        failures=mc["failures"],
        n=mc["n"],
        worst_peak_deg=None if w["diverged"] else max(w["peak_deg"]),
        worst_failed=w["failed"],
        rounds=len(rounds),
        converged=bool(rounds) and rounds[-1]["converged"],
        nominal_rms=rep["nominal"]["tuned"]["rms"],
        wall_s=round(wall, 1),
    )


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for c, name in enumerate(("roll", "pitch", "yaw")):
        x = [r["worst_peak_deg"] for r in rows]
        y = [r["rms_p50"][c] for r in rows]
        ax.plot(x, y, "o-", label=name)
        if c == 2:
            for r, xi, yi in zip(rows, x, y):
                label = "no loop" if r["margin"] is None else f"margin {r['margin']:g}"
                ax.annotate(label, (xi, yi), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.axvline(20.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("worst peak the report's search finds [deg] (dashed: the 20 deg failure limit)")
    ax.set_ylabel("fleet median RMS 14-16 s [deg]")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--margins", type=float, nargs="+", default=[1.0, 0.9, 0.75, 0.6, 0.5])
    ap.add_argument("--airframe", help="airframe file (default: the paper's)")
    ap.add_argument("--no-save", action="store_true", help="print only")
    args = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    from provenance import provenance, save

    origin = provenance()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base")
        rep, wall = run(base, ["tuning.adversarial_rounds=0"], args.airframe, resume=False)
        rows.append(row(rep, None, wall))
        print(rows[-1], flush=True)
        for m in args.margins:
            out = os.path.join(tmp, f"m{m:g}")
            shutil.copytree(base, out)
            rep, wall = run(out, [f"tuning.adversarial_margin={m}"], args.airframe, resume=True)
            rows.append(row(rep, m, wall))
            print(rows[-1], flush=True)
    if args.no_save:
        return 0
    save("robust_trade", dict(airframe=args.airframe or "paper", rows=rows), origin)
    plot(rows, os.path.join(ROOT, "docs", "figures", "robust_trade.png"))
    print("wrote docs/figures/robust_trade.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
