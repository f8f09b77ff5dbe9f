"""The tune job's problem: a configuration resolved against its airframe (``resolve``), the
Tuner and search it builds (``build_tuner``), and the scenario its checks run at
(``mc_scenario``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .. import airframe as airframes
from ..model.controllers import CONTROLLERS, DSUDEGains
from ..sim.metrics import OK
from ..sim.rollout import evaluate
from ..sim.scenario import Scenario, nice_dt
from ..studies import tuning as tu
from ..studies.uncertainty import Population, population_from_config
from ..validation import DSUDEInputError
from .config import TuneConfig

MC_DT = 5e-3  # [s] the Monte Carlo check's dt (montecarlo.resolve_dt refines it where gains need)


class Event(NamedTuple):
    """A long phase's progress, as ``run``'s ``progress`` callback receives it."""

    phase: str  # "tuning (hybrid)", "robust round 2: falsify", "Monte Carlo check", ...
    done: int
    total: int
    unit: str  # "step", "sim", "airframe"
    loss: float | None = None  # the best loss so far, where the phase is a search for gains


Progress = Callable[[Event], None]


def emit(progress: Progress | None, *args, **kw) -> None:
    if progress is not None:
        progress(Event(*args, **kw))


class Job(NamedTuple):
    """A configuration resolved against its airframe: tuning.switch_at and tuning.horizon filled
    in from the manoeuvre, the report's nominal scenario, the population."""

    cfg: TuneConfig
    airframe: airframes.Airframe
    sc: Scenario
    pop: Population


def resolve(cfg: TuneConfig, airframe=None) -> Job:
    """Resolve ``cfg`` against ``airframe``: an ``Airframe``, an airframe file's path, or None for
    the paper's; for a path or None, [scenario]'s J, Ta, td, tau_d go over its nominal model."""
    if isinstance(cfg, dict):
        cfg = TuneConfig.from_dict(cfg)
    if airframe is None or not isinstance(airframe, airframes.Airframe):
        af = airframes.from_config(cfg.scenario, airframe)
    else:
        af = airframe
        over = [k for k in airframes.OVERRIDE_KEYS if k in cfg.scenario]
        if over:
            raise DSUDEInputError(
                f"[scenario]: {', '.join(over)} change an airframe's nominal model; with an Airframe object set "
                "them on it (or pass its file's path)"
            )
    t = cfg.tuning
    kw = {k: v for k, v in cfg.scenario.items() if k not in airframes.OVERRIDE_KEYS}
    if "rms_window" in kw:
        kw["rms_window"] = tuple(kw["rms_window"])
    try:
        sc = af.scenario.replace(**kw)
    except TypeError as e:
        raise DSUDEInputError(f"[scenario]: {e}") from None
    switch_at = af.switch_at if t.switch_at is None else t.switch_at
    horizon = t.horizon  # the loss's window, and the oscillation check's after the switch
    if horizon is None:
        horizon = float(sc.rms_window[1]) if switch_at < sc.rms_window[1] else float(sc.T)
    if not 0 <= switch_at < sc.T:
        raise DSUDEInputError(f"tuning.switch_at: allowed range [0, T = {sc.T:g}) s, got {switch_at:g}")
    cfg = dataclasses.replace(cfg, tuning=dataclasses.replace(t, switch_at=switch_at, horizon=horizon))
    pop = population_from_config(cfg.population, base=af.population)
    return Job(cfg, af, sc, pop)


def nominal_rows(sc: Scenario, named: dict, controller: str, switch_at: float) -> dict:
    """Per gain set: nominal RMS, overshoot, peak after the switch [deg], status."""
    out = {}
    for name, g in named.items():
        m = evaluate(sc.replace(dt_check="off", peak_after=switch_at), g, controller)
        out[name] = dict(
            rms=np.degrees(np.asarray(m.rms)).tolist(),
            overshoot=np.degrees(np.asarray(m.overshoot)).tolist(),
            peak_switch=np.degrees(np.asarray(m.peak)).tolist(),
            ok=bool(int(m.status) == OK),
        )
    return out


def build_tuner(
    cfg: TuneConfig, sc: Scenario, pop: Population, cap=None, rms_reference="Table 3", extra=None, guard=None
) -> tuple[tu.Tuner, object]:
    """The Tuner and the method of a resolved configuration (``resolve``; shared by the job and
    benchmarks/tuners.py); ``extra``: more members (``tuning.tuning_members``); ``guard``: the
    robust loop's adversarial airframes (``tuning.Guard``).

    ``cap``: per-channel caps on the peak after the switch [deg] (peak_cap_factor). With
    nominal_rms_cap_factor > 0 (DSUDE gains), the nominal airframe's RMS is capped at that
    share of ``rms_reference``'s nominal RMS (its ``nominal_rows`` row, gains, or "Table 3";
    None or a failed run: no cap)."""
    t = cfg.tuning
    has_55 = CONTROLLERS[t.controller].has_55
    rms_cap = None
    if t.nominal_rms_cap_factor > 0 and has_55 and rms_reference is not None:
        ref = rms_reference
        if not isinstance(ref, dict):  # gains, or "Table 3": their nominal run
            g = DSUDEGains.table3() if isinstance(ref, str) else ref
            ref = nominal_rows(sc, {"reference": g}, t.controller, float(t.switch_at))["reference"]
        if ref["ok"]:
            rms_cap = tuple(float(x) * t.nominal_rms_cap_factor for x in ref["rms"])
    # Nothing after the RMS window enters the loss but IAE, effort and rate: the tuning
    # runs stop there (``horizon``), a fifth of the paper scenario's 20 s saved per run.
    T = min(sc.T, float(t.horizon)) if t.horizon else sc.T
    sc_tune = sc.replace(dt=float(t.dt) if t.dt else sc.dt, peak_after=float(t.switch_at), T=T)
    if t.population:
        sc_tune = tu.tuning_members(sc_tune, pop, int(t.population), seed=int(t.population_seed), extra=extra)
    by = t.by_class
    w = tu.LossWeights(**dict(by("LossWeights"), channels=tuple(float(x) for x in t.rms_weights)))
    w = w._replace(peak_cap=cap, nominal_rms_cap=rms_cap)
    tuner = tu.Tuner(
        sc_tune.replace(dt_check="off"),
        constraint=tu.Constraint55(**by("Constraint55")) if has_55 else None,
        weights=w,
        corner=corner_of(sc, pop, t) if t.population else None,
        guard=guard,
        **by("Tuner"),
    )
    method, kw = t.method, by("HybridSearch")
    if method != "hybrid":  # CMA-ES and random search alone: no gradient phase
        kw = {k: v for k, v in kw.items() if k not in ("sample_steps", "keep")}
    return tuner, tu.make_method(method, tuner, **({} if method == "adam" else kw))


def corner_of(sc: Scenario, pop: Population, t) -> tuple[float, float, float]:
    """The worst corner of the population for the linear checks (``Population.corner``: each
    sampler's part): the largest plant Ta and td its samplers draw (td at least delay_factor x
    the nominal td) and the lightest airframe (J_nom / J); the nominal model where no sampler
    draws them."""
    c = pop.corner()
    Ta = c.get("Ta", float(np.max(sc.Ta)))
    td = max(c.get("td", 0.0), t.delay_factor * float(np.max(np.asarray(sc.td))))
    return float(Ta), float(td), float(c.get("J_ratio", 1.0))


def starts_for(cfg: TuneConfig, tuner: tu.Tuner, base: list) -> list:
    """The reference starts (``reference_gains``), then seeded perturbations of the first (in z)."""
    t = cfg.tuning
    cls = tuner.constraint.gains_cls
    rng = np.random.default_rng(t.seed)
    starts = list(base)
    z0 = tuner.constraint.params(base[0])
    while len(starts) < t.starts:
        z = cls(*(v + 0.2 * rng.standard_normal(np.shape(v)) * np.isfinite(v) for v in z0))
        starts.append(cls(*(np.asarray(v) for v in tuner.constraint.gains(z))))
    return starts[: t.starts]


def mc_scenario(jb: Job) -> Scenario:
    """The Monte Carlo check's nominal scenario: the report's, at ``MC_DT`` or the largest nice dt
    below it that divides the airframe's sensor period and puts every dead time (the nominal one
    and the population's grid) on its grid, the noise redrawn every sensor period."""
    period = jb.airframe.sensor_period
    grid = [period, *np.atleast_1d(np.asarray(jb.sc.td, float))]
    grid += jb.pop.time_grids()
    dt = nice_dt(min(MC_DT, period), grid)
    if dt is None:
        raise DSUDEInputError(
            f"sensors.period = {period:g} s: no dt of at least 1 us divides it and the dead-time grid"
        )
    return jb.sc.replace(dt=dt, noise_period=period)
