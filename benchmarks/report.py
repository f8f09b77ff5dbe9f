"""Render the benchmark tables of docs/ (performance.md, worst_case.md, stability.md,
tuning.md) and the README's throughput line and main-job table from the results in benchmarks/results/.

Each table sits between ``<!-- report:NAME -->`` and ``<!-- /report:NAME -->`` in a
page and is replaced with one rendered from ``benchmarks/results/<json>.json``, under a
line giving the command, commit, date, machine and versions that produced it. A result
that is missing leaves its table saying so. The prose around the tables is not
touched.

    python benchmarks/report.py [--check]

``--check`` writes nothing and exits 1 if a page is not what the results render.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
PAGES = [
    os.path.join(HERE, "..", "docs", "performance.md"),
    os.path.join(HERE, "..", "docs", "worst_case.md"),
    os.path.join(HERE, "..", "docs", "stability.md"),
    os.path.join(HERE, "..", "docs", "tuning.md"),
    os.path.join(HERE, "..", "README.md"),
]


def _table(head: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _origin(d: dict) -> str:
    versions = d.get("versions") or f"jax {d.get('jax', '?')}"
    at = f" at commit {d['commit']}" if d.get("commit") else ""
    return f"`{d['command']}`{at}, {d['date']}, {d['machine']}; {versions}."


def throughput(d: dict) -> str:
    rows = d["rows"]
    counts = list(rows)
    head = ["batch"] + [f"{n} device{'s' * (n != '1')} [eval/s]" for n in counts]
    head += ["numpy [eval/s]", "best / numpy", "plain numpy [eval/s]", "best / plain", "latency, 1 device [ms]"]
    out = []
    for i, first in enumerate(rows[counts[0]]):
        cells = [rows[n][i] for n in counts]
        best = max(cells, key=lambda r: r["jax"])
        out.append(
            [first["B"]]
            + [f"{c['jax']:.0f}" for c in cells]
            + [
                f"{best['numpy']:.1f}",
                f"{best['jax'] / best['numpy']:.1f}x",
                f"{best['plain']:.2f}",
                f"{best['jax'] / best['plain']:.0f}x",
                f"{first['latency_ms']:.2f}",
            ]
        )
    s = d["setup"]
    note = (
        f"Paper scenario, T = {s['T']:g} s, dt = {s['dt']:g} s, {s['integrator']}, {s['dtype']}, metrics only; "
        f"medians of {s['repeats']}; numpy in the same process as each JAX figure; plain numpy at dt = "
        f"{s['plain_dt']:g} s; JAX and the stage-exact numpy agree to "
        f"{max(d['check'].values()):.0e} in the RMS."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def throughput_brief(d: dict) -> str:
    """The README's line: forward evaluations per second against the same algorithm in numpy."""
    rows = d["rows"]
    best = {}
    for n, rs in rows.items():
        for r in rs:
            if r["jax"] > best.get(r["B"], {}).get("jax", 0):
                best[r["B"]] = dict(r, devices=n)
    head = ["batch", "eval/s (best device count)", "same RK4 in numpy [eval/s]", "ratio"]
    out = [[b, f"{r['jax']:.0f} ({r['devices']})", f"{r['numpy']:.1f}", f"{r['jax'] / r['numpy']:.0f}x"]
           for b, r in sorted(best.items())]  # fmt: skip
    return f"Forward throughput, {d['machine']} ({d['command']}, {d['date']}):\n\n{_table(head, out)}"


def tricks(d: dict) -> str:
    paths = {"montecarlo": "Monte Carlo", "tune_paper": "tune (paper)", "tune_nominal": "tune (nominal)"}
    if "tune_cma" in d["all_on"]:
        paths["tune_cma"] = "tune (paper, CMA-ES)"
    head = ["trick", "where", "switched off"] + [f"{v}: off / on" for v in paths.values()] + ["kept"]
    out = []
    for r in d["rows"]:
        g = r["gain"]
        best = max(g.values()) if g else 0.0
        out.append(
            [r["what"], f"`{r['where']}`", "per process" if r["switched"] == "process" else "per call"]
            + [f"{g[p]:.2f}" if p in g else "-" for p in paths]
            + ["yes" if best >= 1.10 else "**not on this machine** (< 1.10 on every path)"]
        )
    on = d["all_on"]
    note = (
        f"All tricks on: Monte Carlo {d['mc_n'] / on['montecarlo']:.0f} runs/s ({d['mc_n']} airframes per call, "
        f"{d['devices']} devices), tune step {on['tune_paper']:.2f} s (paper preset) and "
        f"{on['tune_nominal']:.2f} s (nominal preset)"
        + (f", CMA-ES step {on['tune_cma']:.2f} s (paper preset)" if "tune_cma" in on else "")
        + ". A ratio is the time with the trick off over the time "
        f"with every trick on: medians over {d['rounds']} rounds (per process) or {d['repeats']} alternating "
        'calls (per call); "-": the trick does not act on that path.'
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def montecarlo(d: dict) -> str:
    head = ["runs", "devices", "wall [s]", "runs/s", "one airframe per call [ms/run]", "ratio", "peak RSS [MB]"]
    row = [
        f"{d['n']:,}",
        d["devices"],
        f"{d['wall_s']:.1f}",
        f"{d['runs_per_s']:.0f}",
        f"{d['baseline_ms_per_run']:.1f}",
        f"{d['ratio']:.0f}x",
        f"{d['peak_rss_mb']:.0f}",
    ]
    note = (
        f"Default population, Table 1, chunks of {d['chunk']}; baseline: the same jitted rollout one airframe "
        f"per call, median of {d['baseline_n']}, in the same process, same RMS to 1e-4."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, [row])}"


def tuners(d: dict) -> str:
    head = ["preset", "method", "median best loss", "min", "max", "median wall [s]"]
    out = []
    for preset, rows in d["results"].items():
        for name, r in rows.items():
            losses = sorted(x["best_loss"] for x in r)
            walls = sorted(x["wall_s"] for x in r)
            out.append(
                [
                    preset,
                    name,
                    f"{losses[len(losses) // 2]:.4f}",
                    f"{losses[0]:.4f}",
                    f"{losses[-1]:.4f}",
                    f"{walls[len(walls) // 2]:.0f}",
                ]
            )
    ratios = ", ".join(f"default / {k} {v:.3f}" for k, v in d["ratios"].items())
    note = (
        "Best loss per seed at one wall-clock budget (lower is better); median best loss of the default "
        f"method over another's, the largest over the presets (below 1: the default wins on both): {ratios}."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def worst_case(d: dict) -> str:
    head = ["gains", "method", "falsification rate", "simulations to first failure", "seconds to it",
            "simulations run", "seconds run", "worst peak found [deg], median", "largest"]  # fmt: skip
    names = {"often": "RDSUDE, Table 1 (often)", "rarely": "tuned, td to 70 ms (rarely)", "tuned": "tuned"}
    out = []
    for case, rows in d["table"].items():
        for method, r in rows.items():
            n = r["sims_to_first_failure"]
            sec = r["seconds_to_first_failure"]
            out.append(
                [
                    names.get(case, case),
                    method,
                    f"{round(r['falsification_rate'] * d['seeds'])} of {d['seeds']}",
                    "-" if n is None else f"{n:.0f}",
                    "-" if sec is None else f"{sec:.1f}",
                    f"{r['sims_median']:.0f}",
                    f"{r['seconds_median']:.0f}",
                    _peak(r["worst_peak_deg_median"]),
                    _peak(r["worst_peak_deg_max"]),
                ]
            )
    note = (
        f"combined: {d['sims']} simulations per gains and seed; the others {d['budget_s']:g} s of wall time "
        f"(programs compiled first); {d['seeds']} seeds; gradient: {d['starts']} starts in a batch; random, "
        f"CMA-ES and the combined search's screen and CMA-ES: batches of {d['batch']}. Simulations count forward "
        "and gradient runs alike (to the first failure: medians over the seeds that found one; run: medians "
        "over all seeds)."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def _peak(x) -> str:
    """A worst peak [deg]; a diverged run's is infinite."""
    return "diverged" if x is None or x == float("inf") else f"{x:.2f}"


def worst_case_calibration(d: dict) -> str:
    lo, hi = d["wilson95"]
    head = ["population", "draws", "failures", "rate", "Wilson 95 %", "largest peak [deg]", "wall [s]"]
    row = [f"default, td {1e3 * 0.02:.0f}-{1e3 * d['td_high']:.0f} ms", f"{d['n']:,}", d["failures"],
           f"{100 * d['rate']:.3f} %", f"[{100 * lo:.3f}, {100 * hi:.3f}] %", f"{d['max_peak_deg']:.1f}",
           f"{d['wall_s']:.0f}"]  # fmt: skip
    return f"{_origin(d)} The rare case's failure rate by sampling.\n\n{_table(head, [row])}"


def trajectory_verdict(d: dict) -> str:
    n, sim = d["cells"], d["simulated"]
    pct = lambda k: f"{d[k]:,} ({100 * d[k] / max(sim, 1):.1f} %)"  # noqa: E731
    rows = [
        ["cells simulated", f"{sim:,} of {n:,}"],
        ["exponent < 0 and run finite, agrees with simulated 'converged'", pct("agree_cells")],
        ["delay-aware root about hover < 0, agrees with 'converged'", f"{100 * d['local_agreement']:.1f} %"],
        ["locally stable (root < 0), not converging", f"{d['locally_stable_not_converging']:,}"],
        ["... of those, flagged by the exponent (>= 0 or run failed)", f"{d['of_those_flagged']:,}"],
        ["exponent < 0, not converging", f"{d['exponent_stable_sim_not']:,}"],
        ["exponent >= 0, converging", f"{d['exponent_unstable_sim_converged']:,}"],
    ]
    secs = ", ".join(f"{k} {v:.0f} s" for k, v in d["seconds"].items())
    note = f"{d['n']} x {d['n']} map of Ts2 x Tf1, the other gains Table 1, the paper scenario; seconds: {secs}."
    return f"{_origin(d)} {note}\n\n{_table(['', 'cells'], rows)}"


def main_job(d: dict) -> str:
    """docs/tuning.md: the main job's report.txt as it wrote it."""
    body = "\n".join("    " + line if line else "" for line in d["report_txt"].rstrip("\n").splitlines())
    return f"{_origin(d)} The whole command took {d['wall_s']:.0f} s; `report.txt`:\n\n{body}"


def main_job_profile(d: dict) -> str:
    """docs/performance.md: the main job's time by phase, and how much of it went to compiling."""
    rows = d["report"].get("profile")
    if not rows:
        return f"{_origin(d)} The stored run predates the job's profile; `python benchmarks/main_job.py` writes one."
    total = sum(r["wall_s"] for r in rows)
    second = d.get("second_run")
    again = {r["phase"]: r for r in second["profile"]} if second else {}
    cell = lambda r: "-" if r is None else f"{r['wall_s']:.1f} ({r['compile_s']:.1f})"  # noqa: E731
    out = [[r["phase"], f"{r['wall_s']:.1f}", f"{r['compile_s']:.1f}", f"{100 * r['wall_s'] / total:.0f} %"]
           + ([cell(again.get(r["phase"]))] if second else []) for r in rows]  # fmt: skip
    sums = lambda rs: dict(wall_s=sum(r["wall_s"] for r in rs), compile_s=sum(r["compile_s"] for r in rs))  # noqa: E731
    out.append(["all phases", f"{total:.1f}", f"{sums(rows)['compile_s']:.1f}", "100 %"]
               + ([cell(sums(second["profile"]))] if second else []))  # fmt: skip
    note = (
        f"`python tuning/tune.py --preset paper`, its compilation cache empty (the benchmark's own folder); "
        f"the whole command {d['wall_s']:.0f} s, with the process's start and imports."
    )
    head = ["phase", "wall [s]", "of it compiling [s]", "share"]
    if second:
        note += (
            f" Then the same command again on the cache the first run filled: {second['wall_s']:.0f} s, its "
            f"report {'equal to' if second['same_report'] else 'NOT equal to'} the first's apart from times; "
            "what it still spends compiling is tracing, lowering and loading the cached programs."
        )
        head.append("second run: wall (compiling) [s]")
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def main_job_ab(d: dict) -> str:
    """docs/performance.md: the main job of a baseline checkout and of this one, by phase (medians)."""
    med, runs = d["medians"], d["runs"]
    commits = {side: sorted({r["commit"] for r in runs if r["side"] == side}) for side in med}
    cell = lambda v: f"{v[0]:.1f}" + ("" if v[1] is None else f" ({v[1]:.1f})")  # noqa: E731
    out = [[p, cell(med["baseline"][p]), cell(med["this"][p]), f"{med['this'][p][0] / med['baseline'][p][0]:.2f}"]
           for p in med["this"]]  # fmt: skip
    walls = {s: ", ".join(f"{r['wall_s']:.0f}" for r in runs if r["side"] == s) for s in med}
    note = (
        f"`{d['job']}` of the baseline ({', '.join(commits['baseline'])}) and of this checkout "
        f"({', '.join(commits['this'])}), alternately, {d['repeats']} runs each, every run with an empty "
        f"compilation cache; medians, wall time with its compiling in brackets [s]; whole commands "
        f"{walls['baseline']} s and {walls['this']} s. {same(d)}"
    )
    return f"{_origin(d)} {note}\n\n{_table(['phase', 'baseline', 'this', 'this / baseline'], out)}"


def same(d: dict) -> str:
    """Whether the A/B's reports equal this checkout's first one apart from times, side by side."""
    if d["same_report"]:
        return "Every run's report equals this checkout's first one apart from times: yes."
    by = {s: all(r["same_report"] for r in d["runs"] if r["side"] == s) for s in ("this", "baseline")}
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    return (
        f"Reports equal to this checkout's first one apart from times: this checkout's runs {yes(by['this'])}, "
        f"the baseline's {yes(by['baseline'])} (the change moves the job's numbers)."
    )


def main_job_brief(d: dict) -> str:
    """The README's table: the main job's report on Table 1, Table 3 and the tuned gains."""
    rep = d["report"]
    names = [k for k in ("Table 1", "Table 3", "tuned") if k in rep["nominal"]]
    f = lambda xs, p=3: " / ".join(f"{x:.{p}f}" for x in xs)  # noqa: E731
    rows = [
        ["nominal RMS 14-16 s [deg] (r, p, y)"] + [f(rep["nominal"][k]["rms"]) for k in names],
        ["nominal overshoot [deg]"] + [f(rep["nominal"][k]["overshoot"], 2) for k in names],
        ["slowest mode [1/s], least zeta"] + [f"{rep['linear'][k]['slowest']:.2f}, {rep['linear'][k]['zeta']:.2f}"
                                              for k in names],
        ["delay margin linear / simulated"] + [
            f"{rep['linear'][k]['delay_margin_linear'] * 1e3:.0f} / {rep['delay'][k]['delay_margin_sim'] * 1e3:.0f} ms"
            for k in names
        ],
    ]  # fmt: skip
    mc = rep.get("mc") or {}
    if mc:
        n = max(r["n"] for r in mc.values())

        def fails(r):  # a reference that failed early stopped there: the count says of how many
            of = "" if r["n"] == n else f" of {r['n']:,}"
            return f"{r['failures']:,}{of}" + (f" ({100 * r['failures'] / r['n']:.0f} %)" if r["failures"] else "")

        rows.append([f"{n:,} fresh airframes: failures"] + [fails(mc[k]) if k in mc else "-" for k in names])
        rows.append(["their median RMS [deg]"] + [f(mc[k]["rms_p50"]) if k in mc and mc[k]["rms_p50"] else "-"
                                                  for k in names])  # fmt: skip
    worst = rep.get("worst") or {}
    if worst:
        cell = lambda r: (
            "diverged" if r["diverged"] else f"{max(r['peak_deg']):.1f}" + (" (fails)" if r["failed"] else "")
        )  # noqa: E731
        rows.append(["worst airframe found: peak [deg]"] + [cell(worst[k]) if k in worst else "-" for k in names])
    return (
        f"{_origin(d)} {d['wall_s']:.0f} s for the whole command; every figure in "
        f"[docs/tuning.md](docs/tuning.md).\n\n{_table([''] + names, rows)}"
    )


def robust_trade(d: dict) -> str:
    """docs/tuning.md: the robust loop's margin against the fleet median and the worst peak found."""
    head = ["robust loop", "fleet median RMS [deg] (r, p, y)", "Monte Carlo failures", "worst peak found [deg]",
            "rounds", "nominal RMS [deg]"]  # fmt: skip
    out = []
    for r in d["rows"]:
        name = "off" if r["margin"] is None else f"margin {r['margin']:g} ({20 * r['margin']:g} deg)"
        peak = "diverged" if r["worst_peak_deg"] is None else f"{r['worst_peak_deg']:.1f}"
        rounds = "-" if r["margin"] is None else f"{r['rounds']}" + ("" if r["converged"] else " (cap)")
        out.append([name, " / ".join(f"{x:.3f}" for x in r["rms_p50"]), f"{r['failures']} of {r['n']:,}",
                    peak + (" (fails)" if r["worst_failed"] else ""), rounds,
                    " / ".join(f"{x:.4f}" for x in r["nominal_rms"])])  # fmt: skip
    note = (
        f"Airframe: {d['airframe']}. Each margin resumes the loop-off run's main search (the same gains before "
        "the loop); the worst peak is the report's combined search (4096 simulations, seed 0)."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def margin_seeds(d: dict) -> str:
    """docs/tuning.md: the report's margin verdict over its search's seed, per gain file."""
    head = ["gains", "seeds", "worst found: median closeness", "max (peak [deg])", "past the margin", "failures"]
    out, sims = [], 0
    for name, r in d["sets"].items():
        seeds = [x["seed"] for x in r["rows"]]
        top = max(r["rows"], key=lambda x: x["closeness"])
        peak = "diverged" if any(p is None for p in top["peak_deg"]) else f"{max(top['peak_deg']):.1f}"
        run = seeds == list(range(seeds[0], seeds[-1] + 1))
        span = f"{seeds[0]}-{seeds[-1]}" if run else ", ".join(map(str, seeds))
        out.append([f"`{name}`", span, f"{r['median']:.3f}", f"{r['max']:.3f} ({peak}, seed {top['seed']})",
                    f"{r['past_margin']} of {len(seeds)}", f"{r['failed']} of {len(seeds)}"])  # fmt: skip
        sims, margin = r["sims"], r["margin"]
    note = (
        f"Airframe: {d['airframe']}. Each seed is the report's combined search ({sims} simulations, the Monte "
        f"Carlo check's scenario); the margin is closeness {margin:g}."
    )
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


def unconfigured(d: dict) -> str:
    rows, batches = d["rows"], [str(b) for b in d["batches"]]
    names = {
        "none": "import dsude_jax only",
        "cli": "runtime.configure(**runtime.CLI)",
        "host_devices": "host_devices alone",
        "loop_kernels": "loop_kernels alone",
        "cpu_flags": "cpu_flags alone",
    }
    base = rows["none"]

    def cell(r, b, key="one call", ref=None):
        ref = ref if ref is not None else base[b]["one call"]
        return f"{r[b][key]:.0f} ({r[b][key] / ref:.2f}x)"

    out = [[names[k], rows[k]["devices"]] + [cell(rows[k], b) for b in batches] for k in names if k in rows]
    for part, n in (("halves", 2), ("quarters", 4)):
        out.append([f"import only, the batch in {n} calls in flight", base["devices"]] + [
            cell(base, b, part) for b in batches
        ])  # fmt: skip
    head = ["process settings", "devices"] + [f"batch {b}: eval/s (vs import only)" for b in batches]
    note = f"Paper scenario, metrics only, float32; each row a fresh process, median of {d['repeats']} calls."
    return f"{_origin(d)} {note}\n\n{_table(head, out)}"


RENDER = {
    "throughput": throughput,
    "throughput_brief": throughput_brief,
    "tricks": tricks,
    "montecarlo": montecarlo,
    "tuners": tuners,
    "worst_case": worst_case,
    "worst_case_calibration": worst_case_calibration,
    "trajectory_verdict": trajectory_verdict,
    "main_job": main_job,
    "main_job_brief": main_job_brief,
    "main_job_profile": main_job_profile,
    "main_job_ab": main_job_ab,
    "unconfigured": unconfigured,
    "robust_trade": robust_trade,
    "margin_seeds": margin_seeds,
}
SOURCE = {
    "throughput_brief": "throughput",
    "main_job_brief": "main_job",
    "main_job_profile": "main_job",
}  # a table rendered from another table's result


def render(page: str) -> str:
    def one(m):
        name = m.group(1)
        if name not in RENDER:
            raise SystemExit(f"report.py: a page names an unknown table {name!r}")
        path = os.path.join(RESULTS, f"{SOURCE.get(name, name)}.json")
        if os.path.exists(path):
            with open(path) as f:
                body = RENDER[name](json.load(f))
        else:
            body = f"(No result yet: benchmarks/results/{SOURCE.get(name, name)}.json is missing.)"
        return f"<!-- report:{name} -->\n{body}\n<!-- /report:{name} -->"

    return re.sub(r"<!-- report:(\w+) -->.*?<!-- /report:\1 -->", one, page, flags=re.S)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/performance.md is out of date")
    args = ap.parse_args(argv)
    stale = []
    for path in PAGES:
        with open(path) as f:
            page = f.read()
        new = render(page)
        if new == page:
            continue
        stale.append(os.path.relpath(path))
        if not args.check:
            with open(path, "w") as f:
                f.write(new)
            print(f"wrote {os.path.relpath(path)}")
    if args.check and stale:
        print(f"report.py: {', '.join(stale)} differ from what benchmarks/results/ renders", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
