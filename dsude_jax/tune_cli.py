"""tune.py: tune DSUDE gains by gradient descent through the simulator, inside (55).

Minimizes the 14-16 s RMS tracking error [deg, summed over channels] of the
simulated attitude loop by optax steps on an unconstrained parameterization of
the gains that cannot leave the paper's stability conditions (55). Every
accepted candidate is also stable by the delay-aware linear check and in the
nonlinear simulation, and resolved by the run's dt; others are undone and that
start's step halved. Several starting points are optimized at once.

Examples:
  tune.py --preset paper                     # the paper's scenario, Table 1/3 starts
  tune.py --preset paper --steps 50 --out runs/quick
  tune.py --config my.toml --set tuning.learning_rate=0.02
  tune.py --preset paper --out runs/a --resume   # continue an interrupted run

Outputs in --out: gains.json (dsude_jax.DSUDEGains.load reads it), history.csv,
report.txt (before/after: RMS, peaks, (55) margins, delay-aware root, simulation),
loss.png, errors.png, checkpoint.npz. Ctrl-C stops cleanly and writes them with
the best gains so far. Exit codes: 0 done, 2 bad configuration, 130 interrupted.

Config file (TOML), every key optional:
  [scenario]   Ta, td, dt, T, J, tau_d, integrator, rms_window, peak_after
  [tuning]     steps, learning_rate, optimizer (adam|adamw|sgd|lion|rmsprop|adabelief),
               schedule (constant|cosine), clip, margin, starts, seed,
               controller (dsude|rdsude|bsude|pid; pid tunes PIDGains in log scale from
               PIDGains.hand_placed(), candidates checked by simulation only),
               peak_weight, effort_weight, peak_cap_factor, baseline_seconds (-1: same wall
               time as the gradient run), robust (K > 0: tune for a population of K
               uncertain airframes: inertia +-20%, Ta 30-70 ms, td 30-50 ms, disturbance
               +-50%), risk (mean|cvar over that population)
"""

from __future__ import annotations

import argparse
import sys

from .cli_common import ConfigError, check_keys, merge_config

PRESETS = {
    "paper": {
        "scenario": {"dt": 1e-3},
        "tuning": {
            "steps": 150,
            "learning_rate": 0.05,
            "optimizer": "adam",
            "schedule": "constant",
            "clip": 1.0,
            "margin": 0.05,
            "starts": 4,
            "seed": 0,
            "controller": "dsude",
            "peak_weight": 0.0,
            "effort_weight": 0.0,
            "peak_cap_factor": 1.0,
            "baseline_seconds": 0.0,
            "robust": 0,
            "risk": "mean",
        },
    }
}
SCENARIO_KEYS = {"Ta", "td", "dt", "T", "J", "tau_d", "integrator", "rms_window", "peak_after"}


def load_config(args) -> dict:
    cfg = merge_config(PRESETS[args.preset], args.config, args.set, "tuning.steps=50")
    for flag, name in (
        ("steps", "steps"),
        ("lr", "learning_rate"),
        ("starts", "starts"),
        ("seed", "seed"),
        ("optimizer", "optimizer"),
    ):
        if getattr(args, flag) is not None:
            cfg["tuning"][name] = getattr(args, flag)
    check_keys(cfg, "scenario", SCENARIO_KEYS)
    check_keys(cfg, "tuning", PRESETS["paper"]["tuning"])
    t = cfg["tuning"]
    for name, lo in (("steps", 1), ("starts", 1)):
        if not isinstance(t[name], int) or t[name] < lo:
            raise ConfigError(f"tuning.{name}: must be an integer >= {lo}, got {t[name]!r}")
    if not 0 <= t["margin"] < 1:
        raise ConfigError(f"tuning.margin: allowed range [0, 1), got {t['margin']!r}")
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="tune.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="starting configuration (default paper)")
    ap.add_argument("--config", help="TOML file overriding the preset")
    ap.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one key, repeatable")
    ap.add_argument("--out", default="runs/tune", help="run folder (default runs/tune)")
    ap.add_argument("--steps", type=int, help="optimizer steps")
    ap.add_argument("--lr", type=float, help="learning rate (on log-gains)")
    ap.add_argument("--starts", type=int, help="starting points optimized at once")
    ap.add_argument("--optimizer", help="optax optimizer name")
    ap.add_argument("--seed", type=int, help="seed of the random starts (default 0)")
    ap.add_argument("--gains", help="gains.json to start from (default: Table 1 and Table 3)")
    ap.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.npz")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args)
    except ConfigError as e:
        print(f"tune.py: {e}", file=sys.stderr)
        return 2

    import dsude_jax as dj

    dj.use_host_devices()
    dj.use_cpu_loop_kernels()
    from dsude_jax.tuning import run_tuning

    try:
        return run_tuning(cfg, args.out, gains_file=args.gains, resume=args.resume, progress=not args.no_progress)
    except dj.DSUDEInputError as e:
        print(f"tune.py: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
