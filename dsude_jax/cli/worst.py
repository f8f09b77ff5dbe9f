"""worst.py: the worst airframe of the population for given gains, found by search.

Searches the population's support (every sampled parameter inside its bounds, td
on its grid) for the airframe whose run comes closest to failing. The default,
--method combined, is the tune job's verifier (dsude_jax.studies.worst.combined_search):
--sims simulations spent on a screen of the box's corners, CMA-ES from the corner
it points to, and gradient ascent through the simulator from the best airframes
found; the same search on every machine. Gradient ascent alone, random sampling
and CMA-ES alone run for --budget seconds instead (--method). A run fails when its
peak |error| after peak_after exceeds the limit (the Monte Carlo run's
peak_limit_deg, 20 deg), or it diverges.

Examples:
  worst.py --config rdsude                              # RDSUDE, Table 1, the paper's population
  worst.py --gains runs/tune/gains.json --out runs/worst  # tuned gains ("tuned")
  worst.py --airframe examples/airframes/heavy_slow.toml --gains runs/heavy/gains.json
  worst.py --config table1 --measure rms --limit-deg 1  # the RMS over rms_window against 1 deg
  worst.py --gains runs/tune/gains.json --method cma --budget 50   # CMA-ES alone, 50 s

Configurations (--config) are named as montecarlo.py --configs names them: table1,
table3, rdsude, bsude, pid, tuned (DSUDE with --gains), or CONTROLLER:GAINS.
--set population.NAME.KEY=VALUE changes a sampler as in montecarlo.py.

Writes --out/worst.json: the airframes found, worst first, each {"params": {...}
(the Monte Carlo results' param/* fields), "peak_deg": [r, p, y], "score",
"failed", "noise_key": the sensor noise's key data, to simulate it again; a
diverged run's peak is null}, the simulations it took (forward and gradient
apart, by stage for the combined search; the first failure's counts) and, where
it found failures, "where": the coordinates the failures lie at the worse end of.
Exit codes: 0 done (failure found or not), 2 bad input, 130 interrupted (what was
found so far is written).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from .common import ConfigError, add_airframe_argument, check_keys, merge_config, stop_on_sigint

METHODS = ("combined", "gradient", "random", "cma")
PRESETS = {
    "paper": {
        "scenario": {},
        "population": {},
        "search": {
            "method": "combined",
            "sims": 4096,  # combined: simulations in all
            "starts": 16,  # gradient (and combined's gradient stage): starts in one batch
            "batch": 64,  # random, cma (and combined's screen and CMA-ES): runs per batch
            "learning_rate": 0.05,
            "measure": "peak",
            "limit_deg": 20.0,  # the Monte Carlo run's peak_limit_deg
            "budget": 60.0,
            "seed": 0,
            "keep": 10,
        },
    }
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="worst.py", description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ap.add_argument("--config", default=None, help="configuration to search against (default: tuned with "
                    "--gains, else table1)")  # fmt: skip
    ap.add_argument("--gains", help="gains.json (from tune.py): the 'tuned' configuration")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="starting settings (default paper)")
    ap.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one setting, repeatable")
    add_airframe_argument(ap)
    ap.add_argument("--method", choices=METHODS, help="search (default combined)")
    ap.add_argument("--sims", type=int, metavar="N", help="combined: simulations in all (default 4096)")
    ap.add_argument("--budget", type=float, metavar="SECONDS", help="the other methods' wall time (default 60)")
    ap.add_argument("--starts", type=int, help="gradient search: starts in one batch (default 16)")
    ap.add_argument("--measure", choices=("peak", "rms"), help="what is pushed towards its limit (default peak)")
    ap.add_argument("--limit-deg", type=float, help="the peak (or RMS) that fails [deg] (default 20)")
    ap.add_argument("--seed", type=int, help="seed of the population draws the search starts from (default 0)")
    ap.add_argument("--out", default="runs/worst", help="run folder (default runs/worst)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def load_config(args) -> dict:
    cfg = merge_config(PRESETS[args.preset], None, args.set, "search.starts=32")
    s = cfg["search"]
    for flag, key in (("method", "method"), ("budget", "budget"), ("starts", "starts"), ("measure", "measure"),
                      ("limit_deg", "limit_deg"), ("seed", "seed"), ("sims", "sims")):  # fmt: skip
        if getattr(args, flag) is not None:
            s[key] = getattr(args, flag)
    from .montecarlo import SCENARIO_KEYS

    check_keys(cfg, "scenario", SCENARIO_KEYS)
    check_keys(cfg, "search", PRESETS["paper"]["search"])
    if s["method"] not in METHODS:
        raise ConfigError(f"search.method: one of {list(METHODS)}, got {s['method']!r}")
    if s["measure"] not in ("peak", "rms"):
        raise ConfigError(f"search.measure: 'peak' or 'rms', got {s['measure']!r}")
    for name, lo in (("starts", 1), ("batch", 2), ("seed", 0), ("keep", 1), ("sims", 1)):
        if not isinstance(s[name], int) or isinstance(s[name], bool) or s[name] < lo:
            raise ConfigError(f"search.{name}: must be an integer >= {lo}, got {s[name]!r}")
    if s["method"] == "combined" and s["sims"] < s["batch"]:
        raise ConfigError(f"--sims: at least search.batch = {s['batch']} simulations, got {s['sims']}")
    for name in ("learning_rate", "limit_deg", "budget"):
        v = s[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            label = "--budget" if name == "budget" else f"search.{name}"
            raise ConfigError(f"{label}: must be a number > 0, got {v!r}")
    return cfg


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = load_config(args)
        if args.gains and not os.path.isfile(args.gains):
            raise ConfigError(f"--gains {args.gains}: no such file")
        out = args.out
        try:
            os.makedirs(out, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"--out {out}: cannot write there ({e.strerror})") from None
    except ConfigError as e:
        print(f"worst.py: {e}", file=sys.stderr)
        return 2

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    from .montecarlo import make_configs, resolve

    name = args.config or ("tuned" if args.gains else "table1")
    try:
        (config,) = make_configs([name], args.gains)
        af, sc, pop = resolve(cfg, args.airframe)
        from dsude_jax.studies import worst as W

        s = cfg["search"]
        problem = W.Problem(sc, config.gains, pop, config.controller, s["measure"], s["limit_deg"], config.name)
    except (ConfigError, dj.DSUDEInputError) as e:
        msg = str(e).replace("run.configs", "--config")
        print(f"worst.py: {msg}", file=sys.stderr)
        return 2
    return run_job(problem, config, af, cfg, out, not args.no_progress)


def run_job(problem, config, af, cfg: dict, out: str, progress: bool) -> int:
    import numpy as np
    from tqdm import tqdm

    from dsude_jax.studies import worst as W

    s = cfg["search"]
    combined = s["method"] == "combined"
    total, unit = (s["sims"], "sim") if combined else (round(s["budget"]), "s")
    bar = tqdm(total=total, disable=not progress, desc=f"worst case ({s['method']})", unit=unit)

    def on_progress(found):
        bar.n = min(found.simulations if combined else round(found.seconds), bar.total)
        failed = int(sum(int(f.sum()) for f in found.failed))
        bar.set_postfix(sims=found.simulations, failed=failed, worst=f"{max(x.max() for x in found.score):.3f}",
                        refresh=False)  # fmt: skip
        bar.refresh()

    message = "worst.py: interrupted; finishing this round, then writing what was found (Ctrl-C again to abort)"
    kw = dict(seed=s["seed"], progress=on_progress)
    try:
        with stop_on_sigint(message) as stop:
            kw["should_stop"] = lambda: bool(stop)
            if combined:
                found = W.combined_search(problem, sims=s["sims"], batch=s["batch"], starts=s["starts"],
                                          learning_rate=s["learning_rate"], **kw)  # fmt: skip
            elif s["method"] == "gradient":
                kw["budget_s"] = s["budget"]
                found = W.gradient_search(problem, starts=s["starts"], learning_rate=s["learning_rate"], **kw)
            elif s["method"] == "random":
                found = W.random_search(problem, batch=s["batch"], budget_s=s["budget"], **kw)
            else:
                found = W.cma_search(problem, batch=s["batch"], budget_s=s["budget"], **kw)
    finally:
        bar.close()
    report = {
        "command": "worst.py " + " ".join(sys.argv[1:]),
        "config": config.name,
        "controller": config.controller,
        "gains": {k: [float(x) for x in np.broadcast_to(v, (3,))] for k, v in config.gains._asdict().items()},
        "airframe": af.describe(),
        "method": s["method"],
        "measure": s["measure"],
        "limit_deg": s["limit_deg"],
        "seed": s["seed"],
        **({"sims": s["sims"]} if combined else {"budget_s": s["budget"]}),
        "dt": problem.scenario.dt,
        "interrupted": bool(stop),
        **found.summary(),
        "airframes": found.worst(s["keep"]),
    }
    failing = [a for a in report["airframes"] if a["failed"]]
    report["where"] = W.where_failures(problem.support, found.effects, failing)
    with open(os.path.join(out, "worst.json"), "w") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    print(format_report(report))
    print(f"wrote {out}/worst.json")
    return 130 if stop else 0


def format_report(rep: dict) -> str:
    """The search's outcome as a few lines: counts, the worst airframe's peak and its main parameters."""
    sims = rep["simulations"]
    stages = (
        " (" + " + ".join(f"{s['simulations']} {s['stage']}" for s in rep["stages"]) + ")" if "stages" in rep else ""
    )
    lines = [
        f"{rep['config']} ({rep['controller']}): {rep['method']} search, {rep['seconds']:.0f} s, "
        f"{sims['forward']} forward + {sims['gradient']} gradient simulations{stages}, "
        f"{rep['failing_simulations']} failing",
    ]
    ff = rep["first_failure"]
    lines.append(
        "first failure: none found"
        if ff is None
        else f"first failure after {ff['forward']} forward + {ff['gradient']} gradient simulations "
        f"({ff['seconds']:.1f} s)"
    )
    if rep["airframes"]:
        w = rep["airframes"][0]
        p = w["params"]
        show = [f"{k} = {_short(p[k])}" for k in ("td", "Ta", "J", "rate_limit", "u_limit") if k in p]
        lines.append(
            f"worst found: peak {_short(w['peak_deg'])} deg ({'FAILS' if w['failed'] else 'passes'} the "
            f"{rep['limit_deg']:g} deg limit"
            + ("" if rep["measure"] == "peak" else "; measure rms")
            + "): "
            + ", ".join(show)
        )
    for c in rep.get("where", []):
        axis = "" if c["axis"] is None else f"[{'rpy'[c['axis']]}]"
        lines.append(
            f"failures at the {c['worse']} end of {c['field']}{axis}: {c['range'][0]:.4g}..{c['range'][1]:.4g} "
            f"of {c['box'][0]:.4g}..{c['box'][1]:.4g}"
        )
    return "\n".join(lines)


def _short(v) -> str:
    if any(x is None for x in v):
        return "diverged"
    if len(set(round(x, 12) for x in v)) == 1:
        return f"{v[0]:.4g}"
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


if __name__ == "__main__":
    raise SystemExit(main())
