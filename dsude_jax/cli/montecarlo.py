"""montecarlo.py: how do given gains hold up across a population of uncertain airframes?

Draws N airframes (inertia, actuator lag and dead time, constant, sinusoidal and
band-limited disturbance torques, actuator bias, sensor noise, initial state,
torque and slew limits: dsude_jax.studies.uncertainty, documented defaults) and runs
every configuration on the same samples, in chunks sharded over all devices.
The controller keeps the nominal model and sees noisy measurements.

The airframe (--airframe FILE, default the paper's: examples/airframes/, docs/airframes.md)
gives the nominal model the controller knows, the population around it (its
[uncertainty]; [population] below changes samplers over it), the manoeuvre, and
the sensor period at which the noise is redrawn.

Examples:
  montecarlo.py --preset paper                          # Table 1, Table 3, RDSUDE; 10,000 runs
  montecarlo.py --airframe examples/airframes/heavy_slow.toml --gains runs/heavy/gains.json
  montecarlo.py --n 100000 --configs table1 --out runs/mc100k
  montecarlo.py --gains runs/tune/gains.json            # adds the tuned gains as "tuned"
  montecarlo.py --set population.SensorNoise=false --set run.peak_limit_deg=5
  montecarlo.py --out runs/mc --resume                  # continue an interrupted run

Configurations (--configs, comma separated): table1, table3 (DSUDE with the
paper's gains), rdsude (RDSUDE, Table 1), bsude (back-stepping UDE, Table 1),
pid (cascaded PID, PIDGains.default()), tuned (DSUDE with --gains), or
CONTROLLER:GAINS with GAINS one of table1, table3, tuned. Each runs at the
scenario's dt, or finer where its gains need it (recommended_dt).

Outputs in --out: results.npz (sampled parameters and metrics per run),
summary.json (per config: failure rate with a Wilson 95% interval, mean, std,
p50/p95/p99 of RMS, peaks, effort; worst cases with their parameters; failure
rate and median RMS binned per parameter), summary.txt, cdf.png,
failure_vs_param.png, worst_cases.png; chunks/ and manifest.json for --resume.
Ctrl-C finishes the chunk in progress and writes everything so far (exit 130);
--resume continues. Exit codes: 0 done, 2 bad configuration, 130 interrupted.

Config file (TOML), every key optional:
  [scenario]    Ta, td, J, tau_d (the airframe's nominal model, its relative ranges follow),
                dt, T, integrator, rms_window, peak_after, noise_period (default sensors.period)
  [population]  one table per sampler to change its settings, or NAME = false to drop it:
                Inertia, ActuatorLag, DeadTime, ConstantTorque, SinusoidalTorque,
                BandLimitedTorque, ActuatorBias, SensorNoise, InitialState, TorqueLimit, RateLimit
  [run]         n, seed, chunk, configs (list), peak_limit_deg (default 20: a run whose
                |error| after peak_after exceeds it counts as a failure; 0 = only divergence),
                step_check (default 0: after the run, re-run that many samples at dt and
                dt / 2 and report the difference, an estimate of the step-size error, in
                summary.json / summary.txt; worth doing when TorqueLimit / RateLimit bind)
"""

from __future__ import annotations

import argparse
import os
import sys

from .common import ConfigError, add_airframe_argument, add_config_arguments, check_keys, merge_config, stop_on_sigint

PRESETS = {
    "paper": {
        # Sensor noise redrawn every sensor period of the airframe (sensors.period; the paper's
        # file: 5 ms, a 200 Hz attitude estimate) whatever dt a config runs at.
        "scenario": {},
        "population": {},
        "run": {
            "n": 10000,
            "seed": 0,
            "chunk": 4096,
            "configs": ["table1", "table3", "rdsude"],
            # A run whose error still exceeds 20 deg after peak_after is a failure, bounded or not.
            "peak_limit_deg": 20.0,
            "step_check": 0,
        },
    }
}
SCENARIO_KEYS = {"Ta", "td", "dt", "T", "J", "tau_d", "integrator", "rms_window", "peak_after", "noise_period"}
GAIN_SETS = ("table1", "table3", "tuned")


def load_config(args) -> dict:
    # population.Inertia.spread=0.3 sets one setting of a sampler (merge_config's table keys).
    cfg = merge_config(PRESETS[args.preset], args.config, args.set, "run.n=1000")
    for flag in ("n", "seed", "chunk", "step_check"):
        if getattr(args, flag) is not None:
            cfg["run"][flag] = getattr(args, flag)
    if args.configs:
        cfg["run"]["configs"] = [c.strip() for c in args.configs.split(",") if c.strip()]
    if (
        args.gains
        and "tuned" not in cfg["run"]["configs"]
        and not any(c.endswith(":tuned") for c in cfg["run"]["configs"])
    ):
        cfg["run"]["configs"].append("tuned")
    check_keys(cfg, "scenario", SCENARIO_KEYS)
    check_keys(cfg, "run", PRESETS["paper"]["run"])
    r = cfg["run"]
    for name, lo in (("n", 1), ("chunk", 1), ("seed", 0), ("step_check", 0)):
        if not isinstance(r[name], int) or isinstance(r[name], bool) or r[name] < lo:
            raise ConfigError(f"run.{name}: must be an integer >= {lo}, got {r[name]!r}")
    lim = r["peak_limit_deg"]
    if lim is not None and (isinstance(lim, bool) or not isinstance(lim, (int, float)) or lim < 0):
        raise ConfigError(f"run.peak_limit_deg: must be a number >= 0 (0: only divergence counts), got {lim!r}")
    r["peak_limit_deg"] = float(lim) if lim else None
    if not isinstance(r["configs"], list) or not r["configs"]:
        raise ConfigError(f"run.configs: a non-empty list of configurations, got {r['configs']!r}")
    return cfg


def make_configs(names: list[str], gains_file: str | None):
    """Config names -> montecarlo.Config list (see the module docstring)."""
    import dsude_jax as dj
    from dsude_jax.model.controllers import CONTROLLERS, PIDGains
    from dsude_jax.studies.montecarlo import Config

    named = {"rdsude": ("rdsude", "table1"), "bsude": ("bsude", "table1"), "pid": ("pid", "default")}
    out = []
    for name in names:
        controller, gset = name.split(":", 1) if ":" in name else named.get(name, ("dsude", name))
        family = "default" if controller == "pid" else GAIN_SETS
        if controller not in CONTROLLERS or gset not in family:
            raise ConfigError(
                f"run.configs: unknown {name!r}; use table1, table3, rdsude, bsude, pid, tuned or "
                f"CONTROLLER:GAINS with CONTROLLER in {sorted(CONTROLLERS)} and GAINS in {list(GAIN_SETS)} "
                "(pid: default)"
            )
        if gset == "default":
            out.append(Config(name.replace(":", "-"), PIDGains.default(), controller))
            continue
        if gset == "tuned":
            if not gains_file:
                raise ConfigError(f"run.configs: {name!r} needs --gains FILE (a gains.json from tune.py)")
            try:
                gains = dj.DSUDEGains.load(gains_file)
            except (OSError, ValueError) as e:
                raise ConfigError(f"--gains: {e}") from None
        else:
            gains = getattr(dj.DSUDEGains, gset)()
        out.append(Config(name.replace(":", "-"), gains, controller))
    return out


def scenario_from(cfg: dict, af=None):
    """The airframe's scenario (the paper's without one; [scenario]'s J, Ta, td, tau_d over its
    nominal model), the noise redrawn every sensor period, the other [scenario] keys over it."""
    from .common import AIRFRAME_KEYS, airframe_from

    af = af or airframe_from(cfg["scenario"], None)
    s = {k: v for k, v in cfg["scenario"].items() if k not in AIRFRAME_KEYS}
    if "rms_window" in s:
        s["rms_window"] = tuple(s["rms_window"])
    s.setdefault("noise_period", af.sensor_period)
    return af.scenario.replace(**s)


def resolve(cfg: dict, airframe_path: str | None):
    """(airframe, scenario, population) of a configuration: the file's (the paper's without one),
    [scenario] over it (``scenario_from``), [population] over the file's uncertainty."""
    from dsude_jax.studies.uncertainty import population_from_config

    from .common import airframe_from

    af = airframe_from(cfg["scenario"], airframe_path)
    try:
        sc = scenario_from(cfg, af)
    except TypeError as e:
        raise ConfigError(f"[scenario]: {e}") from None
    return af, sc, population_from_config(cfg["population"], base=af.population)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="montecarlo.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arguments(ap, PRESETS, "runs/montecarlo")
    add_airframe_argument(ap)
    ap.add_argument("--n", type=int, help="number of sampled airframes")
    ap.add_argument("--seed", type=int, help="seed of the population (default 0)")
    ap.add_argument("--chunk", type=int, help="samples per chunk (memory; default 4096)")
    ap.add_argument("--configs", help="comma-separated configurations (default table1,table3,rdsude)")
    ap.add_argument("--gains", help="gains.json (from tune.py) to assess as 'tuned'")
    ap.add_argument(
        "--step-check",
        type=int,
        metavar="K",
        help="after the run, re-run K samples at dt and dt / 2 and report the difference (step-size error)",
    )
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument(
        "--distributed",
        action="store_true",
        help="one process per host: jax.distributed.initialize() (Slurm, Open MPI and TPU detected; else give "
        "--coordinator, --num-processes, --process-id) and shard over every host's devices; only process 0 writes",
    )
    ap.add_argument("--coordinator", help="with --distributed: host:port of process 0")
    ap.add_argument("--num-processes", type=int, help="with --distributed: number of processes")
    ap.add_argument("--process-id", type=int, help="with --distributed: this process's id")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args)
    except ConfigError as e:
        print(f"montecarlo.py: {e}", file=sys.stderr)
        return 2

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    if args.distributed:
        import jax

        dj.init_distributed(args.coordinator, args.num_processes, args.process_id)
        args.no_progress = args.no_progress or jax.process_index() != 0

    try:
        configs = make_configs(cfg["run"]["configs"], args.gains)
        af, sc, pop = resolve(cfg, args.airframe)
        return run_job(sc, configs, pop, cfg, args.out, args.resume, not args.no_progress, af)
    except ConfigError as e:
        print(f"montecarlo.py: {e}", file=sys.stderr)
        return 2
    except dj.DSUDEInputError as e:
        print(f"montecarlo.py: {e}", file=sys.stderr)
        return 2


def _report(sc, configs, pop, r: dict, results: dict, wall: float, out: str, af) -> dict:
    """The run's summary (statistics, the population, the step check and the accuracy note),
    written to out as summary.json, summary.txt and the plots, and printed."""
    from dsude_jax import montecarlo as mc
    from dsude_jax.cli import montecarlo_report as report

    summary = mc.summarize(results, peak_limit_deg=r["peak_limit_deg"])
    summary["population"] = pop.describe()
    if af is not None:
        summary["airframe"] = af.describe()
    summary["rms_window"], summary["peak_after"] = list(sc.rms_window), sc.peak_after
    summary["dt"] = {c.name: mc.resolve_dt(sc, c, pop) for c in configs}
    summary["wall_s_this_process"] = round(wall, 2)
    table = report.format_table(summary)
    if af is not None:
        table = af.describe() + "\n" + table
    if r["step_check"] and summary["complete"]:
        summary["step_check"] = mc.step_check(sc, configs, pop, r["step_check"], seed=r["seed"])
        table += "\n" + report.format_step_check(summary["step_check"])
    note = mc.accuracy_note(pop, r["step_check"])
    if note:
        summary["notes"] = [note]
        table += "\n" + note
    report.write_summary(summary, out)
    with open(os.path.join(out, "summary.txt"), "w") as f:
        f.write(table + "\n")
    print(table)
    files = report.plots(results, summary, out)
    print(f"wrote {out}/results.npz, summary.json, summary.txt, " + ", ".join(os.path.basename(p) for p in files))
    return summary


def run_job(sc, configs, pop, cfg: dict, out: str, resume: bool, progress: bool, af=None) -> int:
    import time

    import numpy as np
    from tqdm import tqdm

    from dsude_jax import montecarlo as mc

    r = cfg["run"]
    os.makedirs(out, exist_ok=True)
    bar = tqdm(total=r["n"], disable=not progress, desc="monte carlo", unit="run", smoothing=0.1)
    fails = {c.name: 0 for c in configs}

    def on_progress(done, res):
        for name in fails:
            if f"{name}/status" in res:
                fails[name] += int(np.sum(res[f"{name}/status"] != 0))
        bar.n = done
        bar.set_postfix(failed=" ".join(f"{k}:{v}" for k, v in fails.items()), refresh=False)
        bar.refresh()

    message = (
        "montecarlo.py: interrupted; finishing this chunk, then writing what is done "
        "(continue with --resume; Ctrl-C again to abort)"
    )
    t0 = time.perf_counter()
    try:
        with stop_on_sigint(message) as stop:
            results = mc.run(
                sc,
                configs,
                pop,
                r["n"],
                seed=r["seed"],
                out=out,
                chunk=r["chunk"],
                resume=resume,
                progress=on_progress,
                should_stop=lambda: bool(stop),
            )
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    import jax

    if jax.process_index() != 0:  # process 0 summarizes and writes; the others only computed
        return 0 if results and bool(results["complete"]) else 130
    if not results:
        print("montecarlo.py: interrupted before the first chunk finished; nothing to summarize", file=sys.stderr)
        return 130
    summary = _report(sc, configs, pop, r, results, wall, out, af)
    return 0 if summary["complete"] else 130


if __name__ == "__main__":
    raise SystemExit(main())
