"""The tune.py job: tune, then check the result the way an engineer would, and write the run folder.

``job(cfg, airframe)`` resolves a configuration against an airframe file
(``dsude_jax.airframe``: the nominal model, the population around it, the
manoeuvre). ``run_tuning(cfg, out, ...)`` builds the members (the nominal
airframe and K airframes of its population), sets the reference gains
(``reference_gains``: the paper's Table 1 and Table 3, the gains the user flies
today (--gains) as the baseline the targets are measured against, and a stable
design where Table 1 is not stable on this airframe), runs the configured method
(``tuning.make_method``) with a progress bar, checkpoints and Ctrl-C, then the
robust loop (``robust_rounds``: falsify by search, hold the airframes found to a
margin, tune again), and then ``engineer_report`` puts the reference and the
tuned gains side by side:

- nominal run (the scenario, no random inputs): 14-16 s RMS, overshoot (the
  largest |error| after it first changes sign; whole run where it starts at
  zero) and the peak after the switch (``switch_at``, 8 s);
- the delay-aware linear loop at the nominal Ta, td: slowest mode (rightmost
  root), least damping ratio of the dominant modes (``stability.least_damping``);
- the delay margin: the largest td that is still stable, by the linear loop
  (``stability.delay_margin_linear``, 1 ms grid) and by simulation (the
  nominal run on a 5 ms td grid, ``stability.simulate_verdict`` converged);
- a Monte Carlo check on fresh airframes of the same population (a seed the
  tuning did not use), at the airframe's sensor period: failure rate with its
  Wilson interval, median and p95 RMS;
- the largest Lyapunov exponent of the loop along the nominal run (``trajectory_rows``):
  below zero, small perturbations of the manoeuvre decay;
- the worst airframe found in the population's support by the combined search
  (``studies.worst.combined_search``, ``worst_rows``): its peak, whether it fails,
  td, Ta, J; where the tuned gains' failures lie and what slowing would fly them
  (``slowing_evidence``);
- the targets (``targets``), each about failures naming its check, and the same
  as gains.json's ``verified`` block (``verified_block``).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from typing import NamedTuple

import numpy as np

from .. import airframe as airframes
from ..model.controllers import CONTROLLERS, DSUDEGains
from ..phases import Phases
from ..sim.metrics import OK
from ..sim.rollout import evaluate, simulate
from ..sim.scenario import Scenario, nice_dt
from ..studies import checkpoint
from ..studies import montecarlo as mc
from ..studies import stability as st
from ..studies import tuning as tu
from ..studies.uncertainty import Population, apply, population_from_config
from ..validation import DSUDEInputError
from . import common
from .common import AIRFRAME_KEYS, stop_on_sigint
from .tune import FIELDS

DELAY_GRID_STEP = 5e-3  # [s] simulated delay margin: the td grid (a multiple of every dt used here)
DELAY_GRID_MAX = 0.3  # [s]
STABLE_DESIGN_TRIES = 8  # slowed baselines whose nominal run reference_gains tries, least slowed first
MC_DT = 5e-3  # [s] the Monte Carlo check's dt (montecarlo.resolve_dt refines it where gains need)
FAILURES_KEPT = 10  # failing airframes a worst-case row keeps (the report.json's "failures")


class Job(NamedTuple):
    """A configuration resolved against its airframe: tuning.switch_at and tuning.horizon filled
    in from the manoeuvre, the report's nominal scenario, the population."""

    cfg: dict
    airframe: airframes.Airframe
    sc: Scenario
    pop: Population


def airframe_from(cfg: dict, path: str | None) -> airframes.Airframe:
    """The airframe file (the paper's without one), with the [scenario] keys J, Ta, td, tau_d over
    its nominal model (``common.airframe_from``)."""
    return common.airframe_from(cfg["scenario"], path)


def job(cfg: dict, airframe: airframes.Airframe | None = None) -> Job:
    """Resolve ``cfg`` against ``airframe`` (default: the paper's, with cfg's overrides)."""
    af = airframe or airframe_from(cfg, None)
    cfg = json.loads(json.dumps(cfg))
    t = cfg["tuning"]
    kw = {k: v for k, v in cfg["scenario"].items() if k not in AIRFRAME_KEYS}
    if "rms_window" in kw:
        kw["rms_window"] = tuple(kw["rms_window"])
    try:
        sc = af.scenario.replace(**kw)
    except TypeError as e:
        raise DSUDEInputError(f"[scenario]: {e}") from None
    if t.get("switch_at") is None:
        t["switch_at"] = af.switch_at
    if t.get("horizon") is None:  # the loss's window, and the oscillation check's after the switch
        t["horizon"] = float(sc.rms_window[1]) if t["switch_at"] < sc.rms_window[1] else float(sc.T)
    if not 0 <= t["switch_at"] < sc.T:
        raise DSUDEInputError(f"tuning.switch_at: allowed range [0, T = {sc.T:g}) s, got {t['switch_at']:g}")
    pop = population_from_config(cfg.get("population", {}), base=af.population)
    return Job(cfg, af, sc, pop)


def scenario_from(cfg: dict) -> Scenario:
    """The report's nominal scenario of a configuration on the paper's airframe."""
    return job(cfg).sc


def build_tuner(
    cfg: dict, sc: Scenario, pop: Population, cap=None, rms_reference="Table 3", extra=None, guard=None
) -> tuple[tu.Tuner, object]:
    """The Tuner and the method of a resolved configuration (``job``; shared by the job and
    benchmarks/tuners.py); ``extra``: more members (``tuning.tuning_members``); ``guard``: the
    robust loop's adversarial airframes (``tuning.Guard``).

    ``cap``: per-channel caps on the peak after the switch [deg] (peak_cap_factor). With
    nominal_rms_cap_factor > 0 (DSUDE gains), the nominal airframe's RMS is capped at that
    share of ``rms_reference``'s nominal RMS (its ``nominal_rows`` row, gains, or "Table 3";
    None or a failed run: no cap)."""
    t = cfg["tuning"]
    has_55 = CONTROLLERS[t["controller"]].has_55
    rms_cap = None
    if t["nominal_rms_cap_factor"] > 0 and has_55 and rms_reference is not None:
        ref = rms_reference
        if not isinstance(ref, dict):  # gains, or "Table 3": their nominal run
            g = DSUDEGains.table3() if isinstance(ref, str) else ref
            ref = nominal_rows(sc, {"reference": g}, t["controller"], float(t["switch_at"]))["reference"]
        if ref["ok"]:
            rms_cap = tuple(float(x) * t["nominal_rms_cap_factor"] for x in ref["rms"])
    # Nothing after the RMS window enters the loss but IAE, effort and rate: the tuning
    # runs stop there (``horizon``), a fifth of the paper scenario's 20 s saved per run.
    T = min(sc.T, float(t["horizon"])) if t.get("horizon") else sc.T
    sc_tune = sc.replace(dt=float(t["dt"]) if t.get("dt") else sc.dt, peak_after=float(t["switch_at"]), T=T)
    if t["population"]:
        sc_tune = tu.tuning_members(sc_tune, pop, int(t["population"]), seed=int(t["population_seed"]), extra=extra)
    by = lambda cls: {f: t[key] for key, (c, f) in FIELDS.items() if c == cls}  # noqa: E731
    w = tu.LossWeights(**dict(by("LossWeights"), channels=tuple(float(x) for x in t["rms_weights"])))
    w = w._replace(peak_cap=cap, nominal_rms_cap=rms_cap)
    tuner = tu.Tuner(
        sc_tune.replace(dt_check="off"),
        constraint=tu.Constraint55(**by("Constraint55")) if has_55 else None,
        weights=w,
        corner=corner_of(sc, pop, t) if t["population"] else None,
        guard=guard,
        **by("Tuner"),
    )
    method, kw = t["method"], by("HybridSearch")
    if method != "hybrid":  # CMA-ES and random search alone: no gradient phase
        kw = {k: v for k, v in kw.items() if k not in ("sample_steps", "keep")}
    return tuner, tu.make_method(method, tuner, **({} if method == "adam" else kw))


def corner_of(sc: Scenario, pop: Population, t: dict) -> tuple[float, float, float]:
    """The worst corner of the population for the linear checks: the largest plant Ta and td
    its samplers draw (``ActuatorLag.high``, ``DeadTime.high``; td at least delay_factor x the
    nominal td) and the lightest airframe (``Inertia``: J_nom / J = 1 / (1 - spread))."""
    kinds = {type(c).__name__: c for c in pop.components}
    Ta = kinds["ActuatorLag"].max_Ta if "ActuatorLag" in kinds else float(np.max(sc.Ta))
    td = max(pop.max_td, t["delay_factor"] * float(np.max(np.asarray(sc.td))))
    r = 1.0 / (1.0 - kinds["Inertia"].spread) if "Inertia" in kinds else 1.0
    return float(Ta), float(td), float(r)


def starts_for(cfg: dict, tuner: tu.Tuner, base: list) -> list:
    """The reference starts (``reference_gains``), then seeded perturbations of the first (in z)."""
    t = cfg["tuning"]
    cls = tuner.constraint.gains_cls
    rng = np.random.default_rng(t["seed"])
    starts = list(base)
    z0 = tuner.constraint.params(base[0])
    while len(starts) < t["starts"]:
        z = cls(*(v + 0.2 * rng.standard_normal(np.shape(v)) * np.isfinite(v) for v in z0))
        starts.append(cls(*(np.asarray(v) for v in tuner.constraint.gains(z))))
    return starts[: t["starts"]]


# ---------------------------------------------------------------- the engineer's report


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


def trajectory_rows(sc: Scenario, named: dict, controller: str) -> dict:
    """Per gain set: the largest Lyapunov exponent of the loop along the nominal run [1/s]
    (``stability.trajectory_exponent``; None where the run failed): all gain sets in one batch."""
    cls = type(next(iter(named.values())))
    if not all(type(g) is cls for g in named.values()):
        return {}
    per = lambda v: np.broadcast_to(np.asarray(v, np.float64), (3,))  # noqa: E731
    batch = cls(*(np.stack([per(v) for v in f]) for f in zip(*named.values())))
    lam, status = st.trajectory_exponent(sc.replace(dt_check="off"), batch, controller)
    return {k: (float(x) if s_ == OK else None) for k, x, s_ in zip(named, np.atleast_1d(lam), np.atleast_1d(status))}


def linear_rows(sc: Scenario, named: dict, controller: str = "dsude") -> dict:
    """Per gain set, of the loop about hover (``stability.hover_loop``: the scenario's plant,
    the controller's nominal model): slowest mode, least damping of the dominant modes,
    linear delay margin."""
    out = {}
    for name, g in named.items():
        A0, A1, td = st.hover_loop(sc, g, controller)
        roots = st.loop_roots(A0, A1, td)
        out[name] = dict(
            slowest=float(roots.real.max()),
            zeta=float(st.least_damping(roots).min()),
            delay_margin_linear=float(st.delay_margin_linear(A0, A1).min()),
            roots=roots,
        )
    return out


def simulated_delay_margin(sc: Scenario, named: dict, controller: str) -> dict:
    """Per gain set: the largest td on a 5 ms grid with every grid td up to it converged in the
    nominal run (``stability.simulate_verdict``), and the verdicts along the grid."""
    tds = np.round(np.arange(DELAY_GRID_STEP, DELAY_GRID_MAX + 1e-9, DELAY_GRID_STEP), 9)
    out = {}
    for name, g in named.items():
        s = sc.replace(td=tds[:, None], dt_check="off")
        verdict, _ = st.simulate_verdict(s, g, controller)
        bad = np.flatnonzero(verdict != OK)
        margin = float(tds[bad[0] - 1]) if bad.size and bad[0] > 0 else (0.0 if bad.size else float(tds[-1]))
        out[name] = dict(delay_margin_sim=margin, td=tds.tolist(), verdict=verdict.tolist())
    return out


def mc_check(cfg: dict, jb: Job, named: dict, controller: str, progress: bool, out: str | None = None) -> dict:
    """The Monte Carlo check: ``check_n`` fresh airframes of the job's population (seed
    ``check_seed``), the noise redrawn at the airframe's sensor period, each gain set at the dt
    it needs (``montecarlo.resolve_dt``); per gain set failures, Wilson 95%, median/p95 RMS."""
    t = cfg["tuning"]
    sc, pop = mc_scenario(jb), jb.pop
    configs = [mc.Config(name.replace(" ", "_").lower(), g, controller) for name, g in named.items()]
    n = int(t["check_n"])
    from tqdm import tqdm

    bar = tqdm(total=n, disable=not progress, desc="Monte Carlo check", unit="airframe")
    if out is not None and os.path.exists(os.path.join(out, "manifest.json")):
        import shutil

        shutil.rmtree(out)  # a new check for new gains (montecarlo.py --resume continues runs, not this)
    res = mc.run(
        sc, configs, pop, n, seed=int(t["check_seed"]), chunk=4096, out=out, progress=lambda d, _: bar.update(d - bar.n)
    )
    bar.close()
    summary = mc.summarize(res, peak_limit_deg=float(t["check_peak_limit_deg"]))
    out = {}
    for (name, _), c in zip(named.items(), configs):
        s = summary["configs"][c.name]
        r = s["metrics"]["rms_deg"]
        out[name] = dict(
            n=s["n"],
            failures=s["failures"],
            wilson95=s["wilson95"],
            rms_p50=r["p50"] if r else None,
            rms_p95=r["p95"] if r else None,
            dt=float(mc.resolve_dt(sc, c, pop)),
        )
    return out


def worst_search(cfg: dict, jb: Job, g, controller: str, seed: int, sims: int, name: str, **kw):
    """The combined worst-case search (``studies.worst.combined_search``) for gains ``g`` on the
    job's population, at the Monte Carlo check's scenario and failure limit: (problem, found)."""
    from ..studies import worst as W

    t = cfg["tuning"]
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t["check_peak_limit_deg"]), name)
    f = W.combined_search(p, sims=sims, seed=seed, batch=int(t["worst_batch"]), starts=int(t["worst_starts"]), **kw)
    return p, f


def worst_rows(cfg: dict, jb: Job, named: dict, controller: str, progress: bool, tuned: str = "tuned") -> dict:
    """Per gain set, the worst airframe the combined search finds in the population's support
    (``worst_sims`` simulations, seed ``check_seed``: the Monte Carlo check's draws for its
    noise keys, a seed the robust loop did not search with): its parameters, peak [deg], whether
    it fails, the simulations by stage, the failing airframes found. The tuned gains get the
    whole budget; a reference gain set's search ends at its first failure (its verdict).
    Simulations, not seconds: the same report on every machine."""
    from tqdm import tqdm

    t = cfg["tuning"]
    sims = int(t["worst_sims"])
    bar = tqdm(total=sims * len(named), disable=not progress, desc="worst-case search", unit="sim")
    out, base = {}, 0
    for name, g in named.items():

        def on(f, base=base):
            bar.update(base + f.simulations - bar.n)

        p, f = worst_search(
            cfg, jb, g, controller, int(t["check_seed"]), sims, name, progress=on, stop_at_failure=name != tuned
        )
        base += sims
        out[name] = _search_row(p, f)
    bar.update(bar.total - bar.n)
    bar.close()
    return out


def _search_row(p, f) -> dict:
    """What the report keeps of a search: the worst airframe (replayable: its params and noise
    key), the failures found (up to ``FAILURES_KEPT``) and where in the box they lie, the
    simulations by stage."""
    from ..studies import worst as W

    w, s = f.worst(1)[0], f.summary()
    failing = [a for a in f.worst(FAILURES_KEPT) if a["failed"]]
    return dict(
        peak_deg=w["peak_deg"],
        score=w["score"],
        failed=w["failed"],
        diverged=w["diverged"],
        params=w["params"],
        noise_key=w["noise_key"],
        simulations=s["simulations"],
        stages=s.get("stages", []),
        failing=s["failing_simulations"],
        failures=failing,
        where=W.where_failures(p.support, f.effects, failing),
        dt=float(p.scenario.dt),
    )


def mc_scenario(jb: Job) -> Scenario:
    """The Monte Carlo check's nominal scenario: the report's, at ``MC_DT`` or the largest nice dt
    below it that divides the airframe's sensor period and puts every dead time (the nominal one
    and the population's grid) on its grid, the noise redrawn every sensor period."""
    period = jb.airframe.sensor_period
    grid = [period, *np.atleast_1d(np.asarray(jb.sc.td, float))]
    grid += [c.step for c in jb.pop.components if getattr(c, "step", None) is not None]
    dt = nice_dt(min(MC_DT, period), grid)
    if dt is None:
        raise DSUDEInputError(
            f"sensors.period = {period:g} s: no dt of at least 1 us divides it and the dead-time grid"
        )
    return jb.sc.replace(dt=dt, noise_period=period)


MC_TARGET = "0 failures in the Monte Carlo check"
SEARCH_TARGET = "no failure found by the worst-case search"
ADVERSARIAL_TARGET = "no failure on the robust loop's adversarial airframes"
FAILURE_TARGETS = (MC_TARGET, SEARCH_TARGET, ADVERSARIAL_TARGET)  # a failure found: the job warns


def search_line(w: dict, seed: int) -> str:
    """The worst-case search as the report names it: method, simulations by stage, seed."""
    sims = w["simulations"]["forward"] + w["simulations"]["gradient"]
    stages = " + ".join(f"{s['simulations']} {s['stage']}" for s in w["stages"])
    return f"combined search, {sims} simulations ({stages}), seed {seed}"


def targets(rep: dict, tuned: str = "tuned") -> list[tuple[str, bool, str]]:
    """The targets for the tuned gains, each (name, met, numbers), against the report's
    references: ``rep["baseline"]`` (fleet median RMS, overshoot) and ``rep["nominal_reference"]``
    (nominal RMS); on the paper's airframe Table 1 and Table 3. A target about failures names
    the check that backs it (airframes, search, budget, seed)."""
    n, lin, dm, m = rep["nominal"], rep["linear"], rep["delay"], rep.get("mc") or {}
    b, nr, x = rep["baseline"], rep["nominal_reference"], tuned
    f = lambda a: "/".join(f"{v:.3g}" for v in a)  # noqa: E731
    rows = []
    if m:
        r = m[x]
        rows.append(
            (
                MC_TARGET,
                r["failures"] == 0,
                f"{r['failures']} of {r['n']} fresh airframes (seed "
                f"{rep['check_seed']}; Wilson 95% upper bound {100 * r['wilson95'][1]:.2f}%)",
            )
        )
        if r["rms_p50"] and b in m and m[b]["rms_p50"]:
            ok = all(a <= 0.5 * c for a, c in zip(r["rms_p50"], m[b]["rms_p50"]))
            rows.append((f"median RMS <= half of {b}'s", ok, f"{f(r['rms_p50'])} vs {f(m[b]['rms_p50'])}"))
    if x in rep.get("worst", {}):
        w = rep["worst"][x]
        peak = "diverged" if w["diverged"] else f"worst peak {max(w['peak_deg']):.2f} deg"
        found = f"{len(w['failures'])} failing airframes kept, " if w["failed"] else ""
        rows.append((SEARCH_TARGET, not w["failed"], f"{search_line(w, rep['check_seed'])}: {found}{peak}"))
        mg = rep["margin"]
        rows.append(
            (
                f"worst airframe found within the margin (closeness <= {mg:g}, peak <= "
                f"{mg * rep['peak_limit_deg']:g} deg)",
                w["score"] <= mg,
                "diverged" if w["diverged"] else f"closeness {w['score']:.3f}",
            )
        )
    a = rep.get("adversarial_check")
    if a:
        rows.append(
            (
                ADVERSARIAL_TARGET,
                a["failing"] == 0,
                f"{a['failing']} of {a['n']} fail; worst peak "
                + ("diverged" if a["worst_peak_deg"] is None else f"{a['worst_peak_deg']:.2f} deg"),
            )
        )
    ok = all(a < c for a, c in zip(n[x]["rms"], n[nr]["rms"]))
    rows.append((f"nominal RMS below {nr}'s", ok, f"{f(n[x]['rms'])} vs {f(n[nr]['rms'])}"))
    ok = all(a <= c for a, c in zip(n[x]["overshoot"], n[b]["overshoot"]))
    rows.append((f"overshoot <= {b}'s", ok, f"{f(n[x]['overshoot'])} vs {f(n[b]['overshoot'])}"))
    if x in lin:
        td, k, zmin = rep["td"], rep["delay_factor"], rep["damping_min"]
        d = min(lin[x]["delay_margin_linear"], dm[x]["delay_margin_sim"])
        rows.append((f"delay margin >= {k:g} x td", d >= k * td - 1e-9, f"{d * 1e3:.0f} ms vs {k * td * 1e3:.0f} ms"))
        rows.append((f"least damping ratio >= {zmin:g}", lin[x]["zeta"] >= zmin, f"{lin[x]['zeta']:.3f}"))
    return rows


def verified_block(rep: dict, tuned: str = "tuned") -> dict:
    """What gains.json says the tuned gains were checked against: the Monte Carlo check (failures,
    Wilson 95 %), the worst airframe the search found (replayable: params and noise key) and its
    budget, the robust loop's adversarial airframes, and whether no failure was found."""
    out = dict(failures_found=any(not ok for name, ok, _ in rep["targets"] if name in FAILURE_TARGETS))
    m = (rep.get("mc") or {}).get(tuned)
    if m:
        out["monte_carlo"] = dict(
            airframes=m["n"],
            failures=m["failures"],
            wilson95=m["wilson95"],
            seed=rep["check_seed"],
            dt=m["dt"],
            peak_limit_deg=rep["peak_limit_deg"],
        )
    w = rep.get("worst", {}).get(tuned)
    if w:
        out["worst_case"] = dict(
            search=search_line(w, rep["check_seed"]),
            simulations=w["simulations"],
            stages=w["stages"],
            seed=rep["check_seed"],
            dt=w["dt"],
            failing_simulations=w["failing"],
            worst=dict(params=w["params"], noise_key=w["noise_key"], peak_deg=w["peak_deg"], failed=w["failed"]),
        )
    if rep.get("adversarial_check"):
        out["adversarial"] = rep["adversarial_check"]
    out["targets"] = [dict(target=name, met=ok, numbers=nums) for name, ok, nums in rep["targets"]]
    return out


def format_report(rep: dict) -> str:
    f3 = lambda a: " ".join(f"{v:7.4f}" for v in a)  # noqa: E731
    names = list(rep["nominal"])
    w = max(10, *(len(k) for k in names))
    lines = [rep["airframe"], rep["scenario"]]
    lines += [f"note: {x}" for x in rep.get("notes", [])]
    lines += ["", "nominal run (no random inputs); angles in degrees"]
    window = "RMS {:g}-{:g} s (r, p, y)".format(*rep["rms_window"])
    lam = rep.get("lyapunov") or {}
    lines.append(
        f"{'gains':>{w}s} | {window:>23s} | {'overshoot (r, p, y)':>23s} | "
        f"{'peak after ' + format(rep['switch_at'], 'g') + ' s':>23s} | sim"
        + (" | exponent along the run [1/s]" if lam else "")
    )
    for k in names:
        r = rep["nominal"][k]
        ex = "" if not lam else " | " + ("failed" if lam.get(k) is None else f"{lam[k]:.3f}")
        lines.append(
            f"{k:>{w}s} | {f3(r['rms'])} | {f3(r['overshoot'])} | {f3(r['peak_switch'])} | "
            f"{'ok' if r['ok'] else 'FAILED':>3s}{ex}"
        )
    if rep["linear"]:
        lines += ["", f"delay-aware linear loop at td = {rep['td'] * 1e3:g} ms, and delay margins"]
        lines.append(
            f"{'gains':>{w}s} | {'slowest mode [1/s]':>18s} | {'least zeta':>10s} | "
            f"{'margin linear':>13s} | {'margin sim':>10s}"
        )
        for k in names:
            r, d = rep["linear"][k], rep["delay"][k]
            lines.append(
                f"{k:>{w}s} | {r['slowest']:18.3f} | {r['zeta']:10.3f} | "
                f"{r['delay_margin_linear'] * 1e3:10.0f} ms | {d['delay_margin_sim'] * 1e3:7.0f} ms"
            )
    if rep.get("mc"):
        m0 = next(iter(rep["mc"].values()))
        lines += ["", f"Monte Carlo check: {m0['n']} fresh airframes of the population (seed {rep['check_seed']})"]
        lines.append(
            f"{'gains':>{w}s} | {'dt':>6s} | {'failures [Wilson 95%]':>24s} | "
            f"{'median RMS (r, p, y)':>23s} | {'p95 RMS (r, p, y)':>23s}"
        )
        for k in (k for k in names if k in rep["mc"]):
            r = rep["mc"][k]
            fr = f"{r['failures']} ({100 * r['failures'] / r['n']:.2f}% [{100 * r['wilson95'][0]:.2f}, "
            fr += f"{100 * r['wilson95'][1]:.2f}])"
            p50 = f3(r["rms_p50"]) if r["rms_p50"] else "-"
            p95 = f3(r["rms_p95"]) if r["rms_p95"] else "-"
            lines.append(f"{k:>{w}s} | {r['dt'] * 1e3:4.1f}ms | {fr:>24s} | {p50:>23s} | {p95:>23s}")
    elif rep.get("mc_note"):
        lines += ["", rep["mc_note"]]
    if rep.get("robust"):
        lines += _robust_lines(rep["robust"], rep["peak_limit_deg"])
    if rep.get("worst"):
        lines += _worst_lines(rep, w, f3)
    if "targets" in rep:
        lines += ["", "targets for the tuned gains"]
        lines += [f"  [{'met' if ok else 'NOT MET'}] {name}: {nums}" for name, ok, nums in rep["targets"]]
    lines += ["", rep["tuning_line"]]
    return "\n".join(lines)


def adversarial_check(cfg: dict, jb: Job, g, controller: str, airframes: list[dict]) -> dict:
    """The robust loop's adversarial airframes simulated again with gains ``g``, from their params
    and noise keys (``worst.Problem.replay``): how many fail, the worst peak [deg] (None: one diverged)."""
    from ..studies import worst as W

    t = cfg["tuning"]
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t["check_peak_limit_deg"]), "tuned")
    peak, status = p.replay(airframes)
    bad = (status != OK) | (peak.max(axis=1) > float(t["check_peak_limit_deg"]))
    worst = None if np.any(status != OK) else float(peak.max())
    return dict(n=len(airframes), failing=int(bad.sum()), worst_peak_deg=worst)


def _worst_lines(rep: dict, w: int, f3) -> list[str]:
    """The report's worst-case table, and where the tuned gains' failures lie."""
    names = [k for k in rep["nominal"] if k in rep["worst"]]
    J0 = np.asarray(rep["J_nominal"])
    lines = [
        "",
        f"worst airframe found (combined search in the population's support: corner screen, focused corners, CMA-ES, "
        f"gradient; seed {rep['check_seed']}; the tuned gains get the whole budget, the others stop at their "
        "first failure); angles in degrees",
    ]
    lines.append(
        f"{'gains':>{w}s} | {'peak after ' + format(rep['peak_after'], 'g') + ' s (r, p, y)':>23s} | "
        f"{'':6s} | {'td':>5s} | {'Ta':>5s} | {'J / nominal (r, p, y)':>21s} | simulations"
    )
    for k in names:
        r = rep["worst"][k]
        p = r["params"]
        peak = "diverged" if r["diverged"] else f3(r["peak_deg"])
        td = f"{p['td'][0] * 1e3:3.0f}ms" if "td" in p else "-"
        Ta = f"{p['Ta'][0] * 1e3:3.0f}ms" if "Ta" in p else "-"
        J = " ".join(f"{v:6.3f}" for v in np.asarray(p["J"]) / J0) if "J" in p else "-"
        sims = r["simulations"]["forward"] + r["simulations"]["gradient"]
        lines.append(
            f"{k:>{w}s} | {peak:>23s} | {'FAILS' if r['failed'] else 'passes':6s} | {td:>5s} | {Ta:>5s} | "
            f"{J:>21s} | {sims}"
        )
    tuned = rep["worst"].get("tuned")
    if tuned and tuned["failed"]:
        lines += [
            "",
            f"where the tuned gains fail: {tuned['failing']} failing simulations in the search; "
            f"{len(tuned['failures'])} distinct airframes kept in report.json (worst.tuned.failures)",
        ]
        for c in tuned["where"]:
            axis = "" if c["axis"] is None else f"[{'rpy'[c['axis']]}]"
            lines.append(
                f"  {c['field']}{axis} at its {c['worse']} end: the failures span "
                f"{c['range'][0]:.4g}..{c['range'][1]:.4g} of the population's "
                f"{c['box'][0]:.4g}..{c['box'][1]:.4g} (main effect {c['z']:+.1f} standard errors)"
            )
        if rep.get("robust") and not rep["robust"]["rounds"][-1]["converged"]:
            lines.append(
                f"  the robust loop ended at its cap of {rep['robust']['cap']} rounds with airframes above its aim"
            )
        ev = rep.get("slowing")
        if ev is None:
            lines.append(
                "  no slowing of the tuned gains up to 8x flies them: this part of the population defeats the "
                "gains the loop tried; narrow the population there or change the hardware"
            )
        else:
            slowed = (
                f"  slowed {ev['scale']:.2f}x (gains / {ev['scale']:.2f}, time constants x {ev['scale']:.2f}), the "
                f"tuned gains fly the {ev['n']} airframes kept (worst peak {ev['worst_peak_deg']:.1f} deg)"
            )
            if ev["breaks"]:
                lines.append(
                    f"{slowed} but break the tuner's checks ({'; '.join(ev['breaks'])}): this part of the "
                    "population asks for a slower loop than the checks allow; narrow the population there, "
                    "relax the check or change the hardware"
                )
            else:
                lines.append(
                    f"{slowed} and pass the tuner's linear checks: more robust rounds (tuning.adversarial_rounds) "
                    "may find gains that fly them"
                )
    return lines


def _robust_lines(robust: dict, limit_deg: float) -> list[str]:
    """The robust loop's rounds as the report lists them."""
    from ..studies.worst import FAILED_SCORE as FAILED

    a = robust["aim"]
    lines = [
        "",
        f"robust loop (each round: a combined search; the airframes above closeness {a:g}, a {a * limit_deg:g} deg "
        f"peak ({robust['margin'] - a:g} inside the report's margin), join the members, held to it by a hinge; "
        f"tuning steps; until a search finds none; cap {robust['cap']} rounds)",
    ]
    for r in robust["rounds"]:
        w = r["worst"]
        peak = "diverged" if any(x is None for x in w["peak_deg"]) else f"{max(w['peak_deg']):.1f} deg"
        sims = r["search"]["simulations"]
        n = sims["forward"] + sims["gradient"]
        # a resumed robust.json may carry rows without timings
        took = f" ({r['seconds']:.0f} s)" if "seconds" in r else ""
        head = f"  round {r['round']}{took}: search ({n} simulations) worst {peak}"
        if r["converged"]:
            lines.append(f"{head}, closeness {w['score']:.3f}: within the aim, done")
            continue
        c = lambda x: "diverged" if x >= FAILED else f"{x:.3f}"  # noqa: E731
        loss = lambda x: "inadmissible" if x is None else f"{x:.4f}"  # noqa: E731
        move = r["start"]
        start = (
            ""
            if move["scale"] == 1.0
            else f", steps from the gains slowed {move['scale']:g}x"
            + ("" if move["channel"] is None else f" on {('roll', 'pitch', 'yaw')[move['channel']]}")
        )
        lines.append(
            f"{head}: +{len(r['added'])} airframes ({r['guarded']} held){start}; closeness on them "
            f"{c(r['closeness_before'])} -> {c(r['closeness_after'])}, loss {loss(r['loss_before'])} -> "
            f"{loss(r['loss_after'])}"
        )
    if not robust["rounds"][-1]["converged"]:
        lines.append(
            f"  stopped at the cap of {robust['cap']} rounds; the worst-case search below checks the "
            "gains that came out"
        )
    return lines


def slowing_evidence(cfg: dict, jb: Job, g, controller: str, failures: list[dict]) -> dict | None:
    """What the failures found for gains ``g`` would take: the least slowing of ``g``
    (``tuning.slowed`` on every channel, over ``tuning.DESIGN_SCALES``) whose runs on every one of
    ``failures`` (``Found.worst``'s dicts) stay within the failure limit, its worst peak [deg],
    and which of the tuner's linear checks (``Tuner.linear_checks``) it breaks; None for gains
    without (55) or where no slowing up to 8x passes them. Slowed gains that pass the failures
    and every check are gains the robust loop did not reach; a check they break is what stands
    between this population and a slower loop that flies it."""
    from ..studies import worst as W

    if not failures or not isinstance(g, DSUDEGains):
        return None
    t = cfg["tuning"]
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t["check_peak_limit_deg"]), "tuned")
    scales = np.asarray(tu.DESIGN_SCALES)
    n, S = len(failures), len(scales)
    fields = {
        k: np.tile(np.asarray([a["params"][k] for a in failures], np.float64), (S, 1)) for k in failures[0]["params"]
    }
    noise = np.tile(np.asarray([a["noise_key"] for a in failures], np.uint32), (S, 1))
    gs = tu.slowed(g, np.repeat(scales, n)[:, None])
    m = evaluate(apply(p.scenario, fields, noise), gs, controller)
    peak = np.where(np.asarray(m.status)[:, None] == OK, np.degrees(np.asarray(m.peak)), np.inf).max(axis=1)
    peak = peak.reshape(S, n).max(axis=1)
    ok = np.flatnonzero(peak <= float(t["check_peak_limit_deg"]))
    if ok.size == 0:
        return None
    i = int(ok[0])
    probe, _ = build_tuner(cfg, jb.sc, jb.pop, rms_reference=None)
    g1 = tu.slowed(g, scales[i])
    checks = probe.linear_checks(DSUDEGains(*(np.asarray(v)[None] for v in g1)))
    return dict(scale=float(scales[i]), n=n, worst_peak_deg=float(peak[i]),
                breaks=[name for name, passed in checks.items() if not passed[0]])  # fmt: skip


def engineer_report(
    cfg: dict,
    jb: Job,
    named: dict,
    refs: Refs,
    progress: bool,
    check: bool,
    mc_out: str | None = None,
    adversarial: list | None = None,
    clock: Phases | None = None,
) -> dict:
    """The report of gain sets ``named`` (the references and the tuned ones) on the job's airframe;
    ``adversarial``: the robust loop's airframes, simulated again with the tuned gains; ``clock``
    times its phases."""
    clock = clock or Phases()
    t = cfg["tuning"]
    controller = t["controller"]
    switch_at = float(t["switch_at"])
    sc = jb.sc
    rep = dict(
        airframe=jb.airframe.describe(),
        scenario=f"dt = {sc.dt:g} s, T = {sc.T:g} s, population: {len(jb.pop.components)} samplers "
        f"({', '.join(type(c).__name__ for c in jb.pop.components)})",
        notes=list(refs.notes),
        rms_window=list(sc.rms_window),
        switch_at=switch_at,
        td=float(np.max(np.asarray(sc.td))),
        J_nominal=[float(x) for x in np.broadcast_to(np.asarray(sc.J, np.float64), (3,))],
        peak_after=float(sc.peak_after),
        check_seed=int(t["check_seed"]),
        peak_limit_deg=float(t["check_peak_limit_deg"]),
        margin=float(t["adversarial_margin"]),
        delay_factor=float(t["delay_factor"]),
        damping_min=float(t["damping_min"]),
        baseline=refs.baseline,
        nominal_reference=refs.nominal_reference,
    )
    with clock("report: nominal runs, linear loop, delay margins, exponent"):
        todo = {k: g for k, g in named.items() if k not in refs.nominal}
        rep["nominal"] = {**refs.nominal, **nominal_rows(sc, todo, controller, switch_at)}
        rep["nominal"] = {k: rep["nominal"][k] for k in named}
        linearized = CONTROLLERS[controller].has_rates and all(isinstance(g, DSUDEGains) for g in named.values())
        rep["linear"] = linear_rows(sc, named, controller) if linearized else {}
        rep["delay"] = simulated_delay_margin(sc, named, controller)
        rep["lyapunov"] = trajectory_rows(sc, named, controller)
    checked = {k: g for k, g in named.items() if k not in refs.unchecked}
    if check and int(t["check_n"]) > 0:
        with clock("Monte Carlo check"):
            rep["mc"] = mc_check(cfg, jb, checked, controller, progress, out=mc_out)
    elif int(t["check_n"]) > 0:
        rep["mc_note"] = "Monte Carlo check: skipped (interrupted; rerun with --resume)"
    if check and int(t["worst_sims"]) > 0:
        with clock("worst-case search"):
            rep["worst"] = worst_rows(cfg, jb, checked, controller, progress)
    w = rep.get("worst", {}).get("tuned")
    with clock("report: slowing, adversarial airframes"):
        if w and w["failed"]:
            rep["slowing"] = slowing_evidence(cfg, jb, named["tuned"], controller, w["failures"])
        if check and adversarial and "tuned" in named:
            rep["adversarial_check"] = adversarial_check(cfg, jb, named["tuned"], controller, adversarial)
    if "tuned" in named:
        rep["targets"] = targets(rep)
    return rep


class Refs(NamedTuple):
    """The gain sets a tuning run is set against (``reference_gains``)."""

    named: dict  # the report's rows beside the tuned gains, in order
    baseline: str  # what the fleet median RMS and the overshoot targets compare with
    nominal_reference: str  # what the nominal RMS target (and the tuner's RMS cap) compares with
    starts: list  # the search's starting gains, best first
    notes: list  # lines for the report: what was not stable here and what the search starts from
    nominal: dict  # the rows' nominal runs (``nominal_rows``), computed once
    unchecked: tuple  # rows left out of the Monte Carlo check
    cap: tuple | None  # caps on the peak after the switch [deg] (peak_cap_factor)


def reference_gains(jb: Job, gains_file: str | None) -> Refs:
    """The gains a run is set against, and where its search starts.

    Rows: Table 1 and Table 3 (DSUDE-gain controllers; the controller's hand-placed gains
    otherwise) and, with --gains, "baseline": the gains flown today. The targets compare with
    the baseline; without --gains, on the paper's airframe, with Table 1 (fleet, overshoot)
    and Table 3 (nominal RMS) as the paper does, and elsewhere with Table 1. A baseline that
    does not pass the tuner's checks on this airframe (the linear ones, and a converged
    nominal run) is reported so, and the search starts from the least slowed version of it
    that passes them (``tuning.stable_designs``; its nominal run tried for the first
    ``STABLE_DESIGN_TRIES``), a row of its own."""
    cfg, sc, pop, af = jb.cfg, jb.sc, jb.pop, jb.airframe
    t = cfg["tuning"]
    controller = t["controller"]
    cls = CONTROLLERS[controller].gains_cls
    if cls is DSUDEGains:
        named = {"Table 1": DSUDEGains.table1(), "Table 3": DSUDEGains.table3()}
    else:
        named = {"hand-placed": cls.hand_placed()}
    if gains_file:
        named["baseline"] = cls.load(gains_file)
    baseline = "baseline" if gains_file else next(iter(named))
    paper_roles = cls is DSUDEGains and not gains_file and af.is_paper()
    nominal_reference = "Table 3" if paper_roles else baseline
    probe, _ = build_tuner(cfg, sc, pop, rms_reference=None)
    switch_at = float(t["switch_at"])
    rows = nominal_rows(sc, named, controller, switch_at)
    notes, unchecked = [], () if af.is_paper() or cls is not DSUDEGains else ("Table 3",)
    failing = {name: _failed_checks(probe, g, rows[name]) for name, g in named.items()}
    for name, why in failing.items():
        if why:
            notes.append(f"{name} does not pass the tuner's checks on this airframe: {'; '.join(why)}")
    starts = [named[baseline]] + ([named["Table 3"]] if paper_roles else [])
    if failing[baseline] and not paper_roles and cls is DSUDEGains:
        label = f"slowed {baseline}" if len(baseline) < 9 else "design"
        found, tried = None, 0
        for scale, design in tu.stable_designs(probe, named[baseline]):
            if scale == 1.0 and not any(w for w in failing[baseline] if "nominal run" not in w):
                continue  # the linear checks pass unslowed: its nominal run is what fails
            row = nominal_rows(sc, {label: design}, controller, switch_at)[label]
            tried += 1
            if not _failed_checks(probe, design, row) or tried == STABLE_DESIGN_TRIES:
                found = scale, design, row
                break
        if found is None:
            notes.append(
                f"no slowing of {baseline} up to {tu.DESIGN_SCALES[-1]:g}x passes them: the search starts from "
                f"{baseline} and may find nothing admissible"
            )
        else:
            scale, design, rows[label] = found
            named[label] = design
            why = _failed_checks(probe, design, rows[label])
            notes.append(
                f"the search starts from {label!r}: {baseline} on a {scale:.2f}x slower time scale (gains / "
                f"{scale:.2f}, time constants x {scale:.2f}), the least slowing that passes "
                + (f"the linear checks; its nominal run does not ({'; '.join(why)})" if why else "the checks")
            )
            starts = [design]
            if not gains_file:
                baseline = nominal_reference = label
    cap = None
    if t["peak_cap_factor"] > 0:
        cap = tuple(float(x) * t["peak_cap_factor"] for x in rows[baseline]["peak_switch"])
    return Refs(named, baseline, nominal_reference, starts, notes, rows, unchecked, cap)


def _failed_checks(tuner: tu.Tuner, g, row: dict) -> list[str]:
    """What of the tuner's admissibility a gain set fails on the job's airframe: its linear
    checks, and the nominal run (OK, and within the oscillation bound after the switch)."""
    why = []
    if isinstance(g, DSUDEGains):
        g1 = type(g)(*(np.asarray(v)[None] for v in g.per_channel()))
        why = [name for name, ok in tuner.linear_checks(g1).items() if not ok[0]]
    if not row["ok"]:
        why.append("the nominal run fails")
    elif tuner.oscillation_tol is not None and max(row["peak_switch"]) > np.degrees(tuner.oscillation_tol):
        why.append(
            f"the nominal run's peak after the switch ({max(row['peak_switch']):.2f} deg) exceeds "
            f"{np.degrees(tuner.oscillation_tol):g} deg"
        )
    return why


# ---------------------------------------------------------------- the job


def aim(t: dict) -> float:
    """The closeness the robust loop works to: the report's margin less a buffer, so that a search
    of other seeds than the loop's (the report's) still finds every airframe inside the margin."""
    return float(t["adversarial_margin"]) - float(t["adversarial_buffer"])


def _guard(scenario: Scenario, airframes: list[dict], capacity: int, t: dict) -> tu.Guard:
    """The adversarial airframes (``Found.worst``'s dicts) as the Tuner's ``Guard``: their params
    and noise keys in one batch at the search's ``scenario``, padded to ``capacity`` rows by
    inactive copies of the first (one program for every round)."""
    rows = airframes + [airframes[0]] * (capacity - len(airframes))
    fields = {k: np.asarray([a["params"][k] for a in rows], np.float64) for k in rows[0]["params"]}
    noise = np.asarray([a["noise_key"] for a in rows], np.uint32)
    return tu.Guard(
        apply(scenario, fields, noise),
        limit=float(np.radians(t["check_peak_limit_deg"])),
        margin=aim(t),
        weight=float(t["adversarial_weight"]),
        active=np.arange(capacity) < len(airframes),
    )


def _brief(a: dict) -> dict:
    """An airframe record's line in the report: peaks, score, td, Ta, J."""
    p = a["params"]
    return dict(
        peak_deg=a["peak_deg"],
        score=a["score"],
        failed=a["failed"],
        td=p["td"][0] if "td" in p else None,
        Ta=p["Ta"][0] if "Ta" in p else None,
        J=p.get("J"),
    )


# The robust round's first move: the gains on a slower time scale (``tuning.slowed``), on every
# channel or on one; with the gains themselves, 16 candidates (the shape of a CMA-ES batch).
SLOWINGS = tuple((s, c) for s in (1.25, 1.5, 2.0) for c in (None, 0, 1, 2)) + ((1.15, None), (3.0, None), (4.0, None))


def _round_start(tuner: tu.Tuner, g, closeness: np.ndarray):
    """Where a robust round's steps start: ``g``, unless it is not admissible with the guard or
    a guard airframe's hinge is at its cap (``closeness``: theirs at ``g``), and then the
    admissible one of least loss of ``g`` and its slowed versions (``SLOWINGS``). Returns
    (gains, (scale, channel or None), g's own loss: inf where g is not admissible). A loop that a
    corner of the box drives into a slew-limited oscillation or a spin has no useful gradient
    there (the capped hinge has none); slowing the loop down leaves such a basin, and the steps
    that follow take back what it costs. Where the gradient has something to say, a slowing
    would only trade one channel's accuracy for the hinge, and the steps alone do better."""
    gd = tuner.guard
    loss, _, _, ok = tuner.score(tuner.stack([g]), grad=True)  # the steps' program: nothing new to compile
    own = float(np.where(ok, loss, np.inf)[0])
    if not isinstance(g, DSUDEGains) or (np.isfinite(own) and closeness.max() < gd.margin + gd.cap):
        return g, (1.0, None), own
    cands, moves = [g], [(1.0, None)]
    for s, c in SLOWINGS:
        scale = np.full(3, s) if c is None else 1.0 + (s - 1.0) * np.eye(3)[c]
        cands.append(DSUDEGains(*(np.asarray(v, np.float64) for v in tu.slowed(g, scale))))
        moves.append((s, c))
    loss, _, _, ok = tuner.score(tuner.stack(cands))
    loss = np.where(ok, loss, np.inf)
    i = int(np.argmin(loss)) if np.isfinite(loss).any() else 0
    return cands[i], moves[i], own


def robust_rounds(cfg: dict, jb: Job, refs: Refs, g, progress: bool, out: str, resume: bool):
    """The robust loop after the tuning (systune's for real parameter uncertainty, on the nonlinear
    loop): up to ``adversarial_rounds`` rounds of

    1. falsify: the combined search (``falsify_sims`` simulations, seed check_seed + round, the
       rounds counted from 1: never the report's) on the gains so far; if no airframe scores
       above the aim (``aim``: ``adversarial_margin`` less ``adversarial_buffer``) the loop has
       converged and ends;
    2. the ``adversarial_members`` highest-scoring distinct airframes above the aim join the
       adversarial set (all rounds' together), held to it by a hinge (``tuning.Guard``);
    3. from the gains (or, where the gradient has nothing to say, a slowed version: ``_round_start``),
       ``adversarial_sample_steps`` CMA-ES steps, then ``adversarial_steps`` gradient steps, on
       the members and that set.

    Each finished round is written to ``out``/robust.json (the set, the rounds, the gains: plain
    JSON), which ``resume`` continues from; Ctrl-C drops the round in progress. Returns (gains,
    rounds, the adversarial set, whether Ctrl-C stopped it)."""
    from tqdm import tqdm

    t = cfg["tuning"]
    R, M = int(t["adversarial_rounds"]), int(t["adversarial_members"])
    margin, controller = aim(t), t["controller"]
    has_55 = CONTROLLERS[controller].has_55
    rms_reference = refs.nominal[refs.nominal_reference] if has_55 else None
    sample, steps = int(t["adversarial_sample_steps"]), int(t["adversarial_steps"])
    # each round: CMA-ES (global: it leaves a basin the gradient cannot) from its best start, then
    # gradient steps from CMA-ES's best point
    adv = (
        dict(method="hybrid", steps=sample + steps, sample_steps=sample, starts=1)
        if sample
        else dict(method="adam", steps=steps)
    )
    cfg_adv = {**cfg, "tuning": {**t, **adv}}
    path = os.path.join(out, "robust.json")
    added, rounds, tuner, method = [], [], None, None
    if resume and os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        added, rounds = saved["added"], saved["rounds"]
        g = type(g)(**{k: np.asarray(v, np.float64) for k, v in saved["gains"].items()})
    with stop_on_sigint("tune.py: interrupted; the robust round in progress is dropped (--resume repeats it)") as stop:
        while len(rounds) < R and not (rounds and rounds[-1]["converged"]) and not stop:
            r, t0 = len(rounds) + 1, time.perf_counter()
            sims = int(t["falsify_sims"])
            bar = tqdm(total=sims, disable=not progress, desc=f"robust round {r}: falsify", unit="sim")
            p, found = worst_search(
                cfg,
                jb,
                g,
                controller,
                int(t["check_seed"]) + r,
                sims,
                "tuned",
                progress=lambda f, bar=bar: bar.update(f.simulations - bar.n),
                should_stop=lambda: bool(stop),
            )
            bar.close()
            if stop:
                break
            worst = found.worst(M)
            over = [a for a in worst if a["score"] > margin]
            row = dict(round=r, search=found.summary(), worst=_brief(worst[0]), converged=not over, added=[])
            if over:
                added += over
                guard = _guard(p.scenario, added, R * M, t)
                if tuner is None:
                    tuner, method = build_tuner(cfg_adv, jb.sc, jb.pop, refs.cap, rms_reference, guard=guard)
                else:  # the same programs, the next set of airframes
                    tuner.hold(guard)
                before = tuner.guard_closeness(tuner.stack([g]))[0, : len(added)]
                start, move, loss_before = _round_start(tuner, g, before)
                state = method.init([start])
                bar = tqdm(total=sample + steps, disable=not progress, desc=f"robust round {r}: tune", unit="step")
                while state.step < sample + steps and not stop:
                    state, _ = method.step(state)
                    bar.set_postfix(loss=f"{method.best(state)[1]:.4f}")
                    bar.update(1)
                bar.close()
                if stop:
                    added = added[: len(added) - len(over)]
                    break
                g_new, loss_after = method.best(state)
                if np.isfinite(loss_after):
                    g = g_new
                after = tuner.guard_closeness(tuner.stack([g]))[0, : len(added)]
                row.update(
                    added=[_brief(a) for a in over],
                    guarded=len(added),
                    members=tuner.K,
                    start=dict(scale=move[0], channel=move[1]),
                    loss_before=float(loss_before) if np.isfinite(loss_before) else None,
                    loss_after=float(loss_after) if np.isfinite(loss_after) else None,
                    closeness_before=float(before.max()),
                    closeness_after=float(after.max()),
                )
            row["seconds"] = round(time.perf_counter() - t0, 1)
            rounds.append(row)
            with open(path, "w") as f:
                gains = {k: [float(x) for x in v] for k, v in g.per_channel()._asdict().items()}
                json.dump(_jsonable(dict(added=added, rounds=rounds, gains=gains)), f)
    return g, rounds, added, bool(stop)


def _check_writable(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as e:
        raise DSUDEInputError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def _tune_loop(method, state, t: dict, history: list, t_start: float, ckpt: str, hist_path: str, progress: bool):
    """Steps until t["steps"] or Ctrl-C, with a progress bar, the history and a checkpoint every
    10 steps; returns the state and the stop flag."""
    from tqdm import tqdm

    bar = tqdm(total=t["steps"], initial=state.step, disable=not progress, desc=f"tuning ({t['method']})", unit="step")
    # The first Ctrl-C only asks the loop to stop after the step in progress, so the
    # checkpoint and history always describe the same step; a second one aborts.
    message = (
        "tune.py: interrupted; finishing this step, then writing the best gains so far "
        "(resume with --resume; Ctrl-C again to abort)"
    )
    try:
        with stop_on_sigint(message) as stop:
            while state.step < t["steps"] and not stop:
                state, info = method.step(state)
                _, loss_best = method.best(state)
                history.append(
                    dict(
                        step=state.step,
                        time_s=round(time.perf_counter() - t_start, 3),
                        best_loss=loss_best,
                        accepted=int(np.sum(info["accepted"])),
                        candidates=len(info["loss"]),
                    )
                )
                bar.set_postfix(loss=f"{loss_best:.4f}")
                bar.update(1)
                if state.step % 10 == 0 or state.step == t["steps"]:
                    checkpoint.save(ckpt, state)
                    _write_history(hist_path, history)
    finally:
        bar.close()
    return state, stop


def run_tuning(
    cfg: dict,
    out: str,
    airframe: airframes.Airframe | None = None,
    gains_file: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> int:
    """The tune.py job on ``airframe`` (default: the paper's): returns the exit code (0 done,
    130 interrupted)."""
    clock = Phases()
    with clock("setup: references, tuner"):
        jb = job(cfg, airframe)
        cfg, sc = jb.cfg, jb.sc
        t = cfg["tuning"]
        _check_writable(out)
        refs = reference_gains(jb, gains_file)
        has_55 = CONTROLLERS[t["controller"]].has_55
        rms_reference = refs.nominal[refs.nominal_reference] if has_55 else None
        tuner, method = build_tuner(cfg, sc, jb.pop, refs.cap, rms_reference=rms_reference)
        starts = starts_for(cfg, tuner, refs.starts)
        state = method.init(starts)
    ckpt, hist_path = os.path.join(out, "checkpoint.npz"), os.path.join(out, "history.csv")
    history = []
    if not resume and os.path.exists(os.path.join(out, "robust.json")):
        os.remove(os.path.join(out, "robust.json"))  # a new run's robust loop starts from its own gains
    if resume:
        if not os.path.exists(ckpt):
            raise DSUDEInputError(f"--resume: no checkpoint at {ckpt}")
        state = checkpoint.load(ckpt, state, method)
        if os.path.exists(hist_path):
            with open(hist_path) as f:
                history = [dict(r) for r in csv.DictReader(f)][: state.step]
    t_start = time.perf_counter() - (float(history[-1]["time_s"]) if history else 0.0)
    with clock("tuning"):
        state, stop = _tune_loop(method, state, t, history, t_start, ckpt, hist_path, progress)
    interrupted = bool(stop)
    checkpoint.save(ckpt, state)
    _write_history(hist_path, history)
    wall = time.perf_counter() - t_start
    g_best, loss_best = method.best(state)
    rounds, added = [], []
    robust = int(t["adversarial_rounds"]) > 0 and bool(t["population"]) and int(t["falsify_sims"]) > 0
    if not interrupted and robust:
        with clock("robust loop"):
            g_best, rounds, added, interrupted = robust_rounds(cfg, jb, refs, g_best, progress, out, resume)
    gains_path = os.path.join(out, "gains.json")
    g_best.save(gains_path)
    named = {**refs.named, "tuned": g_best}
    rep = engineer_report(
        cfg, jb, named, refs, progress, check=not interrupted, mc_out=os.path.join(out, "mc_check"),
        adversarial=added, clock=clock,
    )  # fmt: skip
    if rounds:
        rep["robust"] = dict(rounds=rounds, margin=float(t["adversarial_margin"]), aim=aim(t),
                             cap=int(t["adversarial_rounds"]))  # fmt: skip
    if "targets" in rep:
        rep["verified"] = verified_block(rep)
        g_best.save(gains_path, verified=rep["verified"])
    members = tuner.K
    rep["tuning_line"] = (
        f"tuning: {t['method']}, {state.step} steps, {members} airframe{'s' if members > 1 else ''} "
        f"(nominal{f' + {members - 1} of the population' if members > 1 else ''}), {wall:.1f} s, "
        f"best loss {loss_best:.4f}"
    )
    with clock("plots"):
        written = _plots(out, sc, history, named, rep, t["controller"])
    rep["profile"] = clock.rows
    text = format_report(rep) + "\n" + clock.line()
    with open(os.path.join(out, "report.txt"), "w") as f:
        f.write(text + "\n")
    with open(os.path.join(out, "report.json"), "w") as f:
        json.dump(_jsonable(rep), f, indent=1)
    print(text)
    failing = [name for name, ok, _ in rep.get("targets", []) if not ok and name in FAILURE_TARGETS]
    if failing:
        print(
            f"tune.py: warning: the tuned gains FAIL where our own checks looked ({'; '.join(failing)}); "
            f"report.txt says which airframes and where",
            file=sys.stderr,
        )
    print(
        f"wrote {out}/gains.json, report.txt, report.json, history.csv, checkpoint.npz, "
        + ", ".join(written)
        + (", mc_check/ (results.npz: every airframe's parameters and metrics)" if "mc" in rep else "")
    )
    return 130 if interrupted else 0


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if k != "roots"}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def _write_history(path: str, history: list[dict]) -> None:
    if not history:
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)


def _plots(out: str, sc: Scenario, history: list[dict], named: dict, rep: dict, controller: str) -> list[str]:
    """loss.png, response.png (nominal errors and commands), margins.png (the linear loop's
    rightmost root against td with the simulated verdicts, and the dominant roots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if history:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.semilogy([int(r["step"]) for r in history], [float(r["best_loss"]) for r in history])
        ax.set_xlabel("step")
        ax.set_ylabel("best loss")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "loss.png"), dpi=100)
        plt.close(fig)
        written.append("loss.png")
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for name, g in named.items():
        tr = simulate(sc.replace(dt_check="off"), g, controller)
        err, u = np.degrees(np.asarray(tr.error)), np.asarray(tr.u_a)
        for c in range(3):
            axes[c, 0].plot(np.asarray(tr.t), err[:, c], lw=0.8, label=name)
            axes[c, 1].plot(np.asarray(tr.t), u[:, c], lw=0.8, label=name)
    for c in range(3):  # a spike (Table 3's yaw command at the switch: ~1.6 kN m) would flatten the rest
        lines = np.concatenate([ln.get_ydata() for ln in axes[c, 1].get_lines()])
        lo, hi = np.percentile(lines, [0.5, 99.5])
        axes[c, 1].set_ylim(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))
    for c, ch in enumerate(("roll", "pitch", "yaw")):
        axes[c, 0].set_ylabel(f"{ch} error [deg]")
        axes[c, 1].set_ylabel(f"{ch} command [N m]")
        for ax in axes[c]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("nominal run: tracking error and command (command axes clipped to 99% of the samples)", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "response.png"), dpi=100)
    plt.close(fig)
    written.append("response.png")
    if rep["linear"]:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
        tds = np.arange(0.005, 0.2001, 0.005)
        for name, g in named.items():
            A0, A1, _ = st.hover_loop(sc, g, controller)
            alpha = [float(st.rightmost_root(A0, A1, float(td)).max()) for td in tds]
            (line,) = a1.plot(tds * 1e3, alpha, label=name)
            d = rep["delay"][name]
            sim_bad = [td for td, v in zip(d["td"], d["verdict"]) if v != OK and td <= 0.2]
            a1.plot(np.array(sim_bad) * 1e3, np.zeros(len(sim_bad)), "x", color=line.get_color(), ms=4)
            r = rep["linear"][name]["roots"].ravel()
            r = r[(np.abs(r) <= st.OMEGA_DOMINANT) & (r.imag >= 0)]
            a2.plot(r.real, r.imag, "o", color=line.get_color(), ms=4, label=name)
        a1.axhline(0, color="k", lw=0.6)
        a1.axvline(rep["td"] * 1e3, color="k", ls=":", lw=0.8)
        a1.axvline(1.5 * rep["td"] * 1e3, color="k", ls="--", lw=0.8)
        a1.set_xlabel("td [ms] (dotted: nominal, dashed: 1.5x)")
        a1.set_ylabel("rightmost root [1/s]  (x: simulation not converged)")
        a1.set_ylim(-3, 5)
        a1.grid(alpha=0.3)
        a1.legend()
        w = np.linspace(0, st.OMEGA_DOMINANT, 50)
        a2.plot(-0.3 / np.sqrt(1 - 0.09) * w, w, "k--", lw=0.8, label="zeta = 0.3")
        a2.set_xlabel("Re s [1/s]")
        a2.set_ylabel("Im s [rad/s]")
        a2.set_title(f"dominant roots (|s| <= {st.OMEGA_DOMINANT:g}) at the nominal td", fontsize=9)
        a2.grid(alpha=0.3)
        a2.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "margins.png"), dpi=100)
        plt.close(fig)
        written.append("margins.png")
    return written
