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

Then the robust loop (tuning.adversarial_rounds, 10 at most): a worst-case
search of the population's support (dsude_jax.studies.worst.combined_search)
on the gains; the airframes it finds above the loop's aim (closeness 0.65, a
13 deg peak against the 20 deg limit: the report's margin 0.75 less a buffer)
join the members, held to the aim by a hinge; more gradient steps; until
three searches in a row (each its own seed) find none.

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
codes: 0 done, 2 bad configuration or input, 130 interrupted. The job itself is
dsude_jax.tune.run (a library call, docs/tuning.md); this is its command line.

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

from .common import ConfigError, add_airframe_argument, add_config_arguments, merge_config, stop_on_sigint

# What the first Ctrl-C does in each stoppable phase (a phase's name starts with the key); in
# any other phase (the references, the checks) it aborts as usual.
STOPS = {
    "tuning": "tune.py: interrupted; finishing this step, then writing the best gains so far "
    "(resume with --resume; Ctrl-C again to abort)",
    "robust round": "tune.py: interrupted; the robust round in progress is dropped (--resume repeats it)",
}


def load_config(args):
    """The preset, --config and --set merged, then the flags, as a checked ``TuneConfig``."""
    from ..tune.config import PRESETS, TuneConfig
    from ..validation import DSUDEInputError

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
    try:
        return TuneConfig.from_dict(cfg)
    except DSUDEInputError as e:
        raise ConfigError(str(e)) from None


class Bars:
    """The job's progress (``dsude_jax.tune.Event``) as tqdm bars, one per phase; ``phase`` is
    the phase in progress, which the Ctrl-C handler reads."""

    def __init__(self, enabled: bool):
        self.enabled, self.phase, self.bar = enabled, "setup", None

    def __call__(self, e) -> None:
        if e.phase != self.phase:
            self.close()
            self.phase = e.phase
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=e.total, initial=e.done, desc=e.phase, unit=e.unit)
        else:
            self.bar.update(e.done - self.bar.n)
        if e.loss is not None:
            self.bar.set_postfix(loss=f"{e.loss:.4f}")
        if e.done >= e.total:
            self.close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def on_ctrl_c(self) -> str | None:
        """What the first Ctrl-C does in the phase in progress (``STOPS``); None: it aborts."""
        message = next((m for k, m in STOPS.items() if self.phase.startswith(k)), None)
        if message is not None:
            self.close()
        return message


def main(argv=None) -> int:
    from ..tune.config import PRESETS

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
    from ..tune import run

    bars = Bars(not args.no_progress)
    try:
        with stop_on_sigint(bars.on_ctrl_c) as stop:
            rep = run(cfg, args.airframe, gains=args.gains, out=args.out, resume=args.resume, progress=bars,
                      stop=lambda: bool(stop))  # fmt: skip
    except dj.DSUDEInputError as e:
        print(f"tune.py: {e}", file=sys.stderr)
        return 2
    finally:
        bars.close()
    print(rep.format())
    if rep.failures_found:
        print(
            f"tune.py: warning: the tuned gains FAIL where our own checks looked ({'; '.join(rep.failures_found)}); "
            f"report.txt says which airframes and where",
            file=sys.stderr,
        )
    print(
        f"wrote {args.out}/gains.json, report.txt, report.json, history.csv, checkpoint.npz, "
        + ", ".join(rep.written)
        + (", mc_check/ (results.npz: every airframe's parameters and metrics)" if rep.mc else "")
    )
    return 130 if rep.interrupted else 0


if __name__ == "__main__":
    raise SystemExit(main())
