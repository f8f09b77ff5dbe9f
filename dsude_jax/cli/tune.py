"""tune.py: tune DSUDE gains through the simulator, for a fleet of uncertain airframes, inside (55).

The airframe is --airframe FILE (examples/airframes/, docs/airframes.md: the
nominal model, the uncertainty around it, limits, sensors, the manoeuvre), the
paper's without it. By default (preset paper) each gain set is scored on the
nominal airframe and on 31 airframes drawn from its population
(dsude_jax.studies.uncertainty: inertia, actuator lag and dead time, torques,
sensor noise, initial state, limits; the controller knows only the nominal
model), on a loss that sees the whole response: the RMS over the manoeuvre's
window (14-16 s on the paper's), the overshoot, the peak after the switch,
the IAE, command effort and rate, and a damping floor on the delay-aware
linear loop's dominant modes (dsude_jax.studies.tuning.LossWeights). The gains stay
inside (55) by construction; a candidate that the simulation, the delay-aware
linear check (at the nominal td and at 1.5x it), the damping floor or the
run's dt refuses is not accepted. The method (tuning.method) is CMA-ES
followed by gradient steps from its best points ("hybrid"), or "adam",
"cma", "random" alone. Preset nominal tunes for the nominal airframe only.

Then the robust loop (tuning.adversarial_rounds, 8 at most): a worst-case
search of the population's support (dsude_jax.studies.worst.combined_search)
on the gains; the airframes it finds above the margin (closeness 0.75, a
15 deg peak against the 20 deg limit) join the members, held to the margin by
a hinge; more gradient steps; until a search finds nothing above the margin.

The report puts Table 1, Table 3, the baseline (--gains: the gains flown today)
and the tuned gains side by side: nominal RMS, overshoot and peak after the
switch; slowest mode and least damping ratio of the delay-aware loop; delay
margins (linear and simulated); a Monte Carlo check on 10,000 fresh
airframes of the population (failures with a Wilson interval, median and p95
RMS); the worst airframe a search of 4096 simulations finds (a seed the robust
loop did not use), and where the failures lie if it finds any; then the
targets, met or not, against the baseline (without --gains: Table 1, and
Table 3 for the nominal RMS on the paper's airframe), each target about
failures naming the check behind it. A failure found by any check is NOT MET
and a warning on stderr. Where the baseline does not pass the tuner's checks
on the airframe, the report says so and the search starts from the least
slowed version of it that does.

Examples:
  tune.py --preset paper                     # the fleet, the whole response
  tune.py --airframe examples/airframes/heavy_slow.toml --gains flown.json
  tune.py --preset nominal                   # the nominal airframe only
  tune.py --preset paper --set tuning.check_n=2000 --out runs/quick
  tune.py --config my.toml --set tuning.population=63
  tune.py --preset paper --out runs/a --resume   # continue an interrupted run

Outputs in --out: gains.json (dsude_jax.DSUDEGains.load reads it; its
"verified" block says what checked them), report.txt, report.json,
history.csv, loss.png, response.png, margins.png, checkpoint.npz, robust.json
(the robust loop's rounds and airframes). Ctrl-C stops cleanly after the step
in progress (in the robust loop: drops the round in progress) and writes them
with the best gains so far (the checks are skipped); --resume continues. Exit
codes: 0 done, 2 bad configuration or input, 130 interrupted.

Config file (TOML), every key optional:
  [scenario]   J, Ta, td, tau_d: the airframe's nominal model (its relative
               uncertainty follows); dt, T, integrator, rms_window, peak_after: the
               report's nominal run (dt 1 ms; the rest from the airframe's manoeuvre)
  [population] samplers as in montecarlo.py, over the airframe's ("SensorNoise = false"
               drops one)
  [tuning]     method (hybrid|adam|cma|random), steps (all steps; hybrid: the
               first sample_steps are CMA-ES), popsize, sigma (CMA / random step in
               log-gains), starts (gradient starts; hybrid: CMA's best points),
               learning_rate, optimizer (adam|adamw|sgd|lion|rmsprop|adabelief),
               schedule (constant|cosine), clip, margin ((55) margin), seed,
               controller (dsude|rdsude|bsude|pid), dt (tuning dt; the population
               runs at 5 ms), horizon (tuning runs end there, default: the end
               of the RMS window, or T where the switch comes after it), population (K airframes, 0: nominal only),
               population_seed, risk (mean|cvar), nominal_weight, switch_at (default:
               the airframe's reference.switch_at),
               rms_weights, overshoot_weight, peak_weight, iae_weight,
               effort_weight, rate_weight, damping_weight, damping_floor, corner_floor,
               slow_weight, slow_floor (dsude_jax.studies.tuning.LossWeights), peak_cap_factor,
               nominal_rms_cap_factor (the nominal airframe's RMS capped at this share
               of Table 3's, hinge weight 10), alpha_max, damping_min,
               corner_damping_min, delay_factor (admissibility: dsude_jax.studies.tuning.Tuner),
               check_n (0: no Monte Carlo check), check_seed, check_peak_limit_deg,
               worst_sims (the report's worst-case search per gain set, in simulations; 0: none),
               worst_batch, worst_starts (dsude_jax.studies.worst.combined_search),
               adversarial_rounds (the robust loop's round cap, 0: off), adversarial_members
               (airframes added per round), adversarial_sample_steps (CMA-ES steps per round,
               0: none), adversarial_steps (gradient steps after them),
               adversarial_margin (the closeness to failing they are held to: 0.75, a 15 deg
               peak against the 20 deg limit), adversarial_buffer (the hinge holds the airframes
               found this far inside the margin), adversarial_weight (the hinge's), falsify_sims
               (each round's search)
"""

from __future__ import annotations

import argparse
import sys

from .common import ConfigError, add_airframe_argument, add_config_arguments, check_keys, merge_config

# tuning.* keys that set a field of the library's classes (studies.tuning), which own
# their defaults: key -> (class name, field). build_tuner passes each by this map.
FIELDS = {
    "rms_weights": ("LossWeights", "channels"),
    "overshoot_weight": ("LossWeights", "overshoot"),
    "peak_weight": ("LossWeights", "peak"),
    "iae_weight": ("LossWeights", "iae"),
    "effort_weight": ("LossWeights", "effort"),
    "rate_weight": ("LossWeights", "rate"),
    "damping_weight": ("LossWeights", "damping"),
    "damping_floor": ("LossWeights", "damping_floor"),
    "corner_floor": ("LossWeights", "corner_floor"),
    "slow_weight": ("LossWeights", "slow"),
    "slow_floor": ("LossWeights", "slow_floor"),
    "steps": ("Tuner", "steps"),
    "learning_rate": ("Tuner", "learning_rate"),
    "optimizer": ("Tuner", "optimizer"),
    "schedule": ("Tuner", "schedule"),
    "clip": ("Tuner", "clip"),
    "controller": ("Tuner", "controller"),
    "risk": ("Tuner", "risk"),
    "nominal_weight": ("Tuner", "nominal_weight"),
    "alpha_max": ("Tuner", "alpha_max"),
    "damping_min": ("Tuner", "damping_min"),
    "corner_damping_min": ("Tuner", "corner_damping_min"),
    "delay_factor": ("Tuner", "delay_factor"),
    "margin": ("Constraint55", "margin"),
    "sample_steps": ("HybridSearch", "sample_steps"),
    "starts": ("HybridSearch", "keep"),
    "popsize": ("HybridSearch", "popsize"),
    "sigma": ("HybridSearch", "sigma"),
    "seed": ("HybridSearch", "seed"),
}


def field_default(cls_name: str, field: str):
    """The default of ``studies.tuning.<cls_name>.<field>`` (a list where it is a tuple, as TOML has it)."""
    import dataclasses

    from ..studies import tuning as tu

    cls = getattr(tu, cls_name)
    if dataclasses.is_dataclass(cls):
        v = next(f.default for f in dataclasses.fields(cls) if f.name == field)
    else:
        v = cls._field_defaults[field]
    return list(v) if isinstance(v, tuple) else v


# The tune job's settings: the classes' defaults, and the job's own.
TUNING = {
    "method": "hybrid",
    **{key: field_default(*where) for key, where in FIELDS.items()},
    "dt": 5e-3,
    "horizon": None,
    "population": 31,
    "population_seed": 1,
    "switch_at": None,
    "peak_cap_factor": 0.0,
    "nominal_rms_cap_factor": 0.9,
    "check_n": 10000,
    "check_seed": 0,
    "check_peak_limit_deg": 20.0,
    # the report's worst-case search per gain set (studies.worst.combined_search), in simulations
    "worst_sims": 4096,
    "worst_batch": 64,
    "worst_starts": 16,
    # the robust loop: rounds of falsify (a combined search of falsify_sims), add the airframes
    # above the margin as adversarial members (hinged at the margin), adversarial_steps steps
    "adversarial_rounds": 8,
    "adversarial_members": 8,
    "adversarial_sample_steps": 0,
    "adversarial_steps": 60,
    "adversarial_margin": 0.75,
    "adversarial_buffer": 0.1,
    "adversarial_weight": 20.0,
    "falsify_sims": 4096,
}
PRESETS = {
    # The fleet: nominal airframe + 31 of the default population, tuned at 5 ms (the
    # population's sensor period), reported at the paper's 1 ms.
    "paper": {"scenario": {"dt": 1e-3}, "population": {}, "tuning": dict(TUNING)},
    # The nominal airframe alone, at 1 ms (the paper's single-airframe problem).
    "nominal": {
        "scenario": {"dt": 1e-3},
        "population": {},
        "tuning": dict(TUNING, population=0, dt=1e-3),
    },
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
        ("method", "method"),
    ):
        if getattr(args, flag) is not None:
            cfg["tuning"][name] = getattr(args, flag)
    check_keys(cfg, "scenario", SCENARIO_KEYS)
    check_keys(cfg, "tuning", TUNING)
    t = cfg["tuning"]
    for name, lo in (
        ("steps", 1),
        ("starts", 1),
        ("sample_steps", 0),
        ("popsize", 2),
        ("population", 0),
        ("population_seed", 0),
        ("seed", 0),
        ("check_n", 0),
        ("check_seed", 0),
        ("worst_sims", 0),
        ("worst_batch", 2),
        ("worst_starts", 1),
        ("adversarial_rounds", 0),
        ("adversarial_members", 1),
        ("adversarial_steps", 1),
        ("adversarial_sample_steps", 0),
        ("falsify_sims", 1),
    ):
        if not isinstance(t[name], int) or isinstance(t[name], bool) or t[name] < lo:
            raise ConfigError(f"tuning.{name}: must be an integer >= {lo}, got {t[name]!r}")
    for name in (
        "sigma",
        "learning_rate",
        "nominal_weight",
        "overshoot_weight",
        "peak_weight",
        "iae_weight",
        "effort_weight",
        "rate_weight",
        "damping_weight",
        "damping_floor",
        "corner_floor",
        "corner_damping_min",
        "slow_weight",
        "peak_cap_factor",
        "nominal_rms_cap_factor",
        "damping_min",
        "delay_factor",
        "check_peak_limit_deg",
        "clip",
        "adversarial_weight",
        "adversarial_buffer",
    ):
        v = t[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
            raise ConfigError(f"tuning.{name}: must be a finite number >= 0, got {v!r}")
    for name in ("alpha_max", "slow_floor"):
        if isinstance(t[name], bool) or not isinstance(t[name], (int, float)) or not t[name] < 0:
            raise ConfigError(f"tuning.{name}: must be a number < 0 [1/s], got {t[name]!r}")
    w = t["rms_weights"]
    if not (isinstance(w, list) and len(w) == 3 and all(isinstance(x, (int, float)) and x >= 0 for x in w)):
        raise ConfigError(f"tuning.rms_weights: must be 3 numbers >= 0 (roll, pitch, yaw), got {w!r}")
    for name in ("dt", "horizon"):
        v = t[name]
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ConfigError(f"tuning.{name}: must be a number > 0 [s], got {v!r}")
    v = t["switch_at"]
    if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0):
        raise ConfigError(f"tuning.switch_at: must be a number >= 0 [s], got {v!r}")
    if not 0 <= t["margin"] < 1:
        raise ConfigError(f"tuning.margin: allowed range [0, 1), got {t['margin']!r}")
    v = t["adversarial_margin"]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
        raise ConfigError(f"tuning.adversarial_margin: allowed range (0, 1] (closeness to failing), got {v!r}")
    if not t["adversarial_buffer"] < v:
        raise ConfigError(f"tuning.adversarial_buffer: must be below tuning.adversarial_margin = {v:g}, "
                          f"got {t['adversarial_buffer']!r}")  # fmt: skip
    for name in ("worst_sims", "falsify_sims"):
        if 0 < t[name] < t["worst_batch"]:
            raise ConfigError(
                f"tuning.{name}: 0 or at least tuning.worst_batch = {t['worst_batch']} simulations, got {t[name]}"
            )
    # Checked here, not when the Tuner is built: that comes after the reference runs compile.
    from ..studies.tuning import METHODS, OPTIMIZERS

    if t["optimizer"] not in OPTIMIZERS:
        raise ConfigError(f"tuning.optimizer: unknown {t['optimizer']!r}; choose one of {', '.join(OPTIMIZERS)}")
    if t["method"] not in METHODS:
        raise ConfigError(f"tuning.method: unknown {t['method']!r}; choose hybrid, adam, cma or random")
    if t["risk"] not in ("mean", "cvar"):
        raise ConfigError(f"tuning.risk: unknown {t['risk']!r}; choose mean or cvar")
    if not isinstance(cfg["population"], dict):
        raise ConfigError("[population]: expected a table of samplers")
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="tune.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arguments(ap, PRESETS, "runs/tune")
    ap.add_argument("--steps", type=int, help="optimizer steps")
    ap.add_argument("--lr", type=float, help="learning rate (on log-gains)")
    ap.add_argument("--starts", type=int, help="starting points optimized at once")
    ap.add_argument("--optimizer", help="optax optimizer name")
    ap.add_argument("--method", help="hybrid (default), adam, cma or random")
    ap.add_argument("--seed", type=int, help="seed of the random starts (default 0)")
    add_airframe_argument(ap)
    ap.add_argument(
        "--gains",
        help="gains.json flown today: the report's baseline, the targets' reference and the search's start "
        "(default: Table 1 and Table 3)",
    )
    ap.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.npz")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args)
    except ConfigError as e:
        print(f"tune.py: {e}", file=sys.stderr)
        return 2

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    from dsude_jax.cli.tune_job import airframe_from, run_tuning

    try:
        af = airframe_from(cfg, args.airframe)
        return run_tuning(cfg, args.out, af, gains_file=args.gains, resume=args.resume, progress=not args.no_progress)
    except dj.DSUDEInputError as e:
        print(f"tune.py: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
