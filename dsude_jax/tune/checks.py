"""The tune job's checks of gain sets: the nominal run's exponent, the linear loop, the delay
margins, the Monte Carlo check, the worst-case search, the robust loop's airframes again, and
what slowing the failures found would take (``engineer_report``: all of them as the report's rows)."""

from __future__ import annotations

import os

import jax
import numpy as np

from ..model.controllers import CONTROLLERS, DSUDEGains
from ..phases import Phases
from ..sim.metrics import OK
from ..sim.rollout import evaluate
from ..sim.scenario import Scenario
from ..studies import montecarlo as mc
from ..studies import stability as st
from ..studies import tuning as tu
from ..studies import worst as W
from ..studies.uncertainty import apply
from .baselines import Refs
from .config import TuneConfig
from .problem import Job, Progress, build_tuner, emit, mc_scenario, nominal_rows
from .result import TuneResult

DELAY_GRID_STEP = 5e-3  # [s] simulated delay margin: the td grid (a multiple of every dt used here)
DELAY_GRID_MAX = 0.3  # [s]
FAILURES_KEPT = 10  # failing airframes a worst-case row keeps (the report.json's "failures")
SETTLE_N = 1000  # airframes a reference gain set's Monte Carlo check runs before a failure settles it


def _check_chunk() -> int:
    """The Monte Carlo check's chunk. On a CPU, ``SETTLE_N`` for both stages: one batch shape, so a
    gain set at the dt of one the first stage checked (the tuned gains, at Table 1's) runs the
    program compiled there; a CPU device runs its part of a chunk in pieces of ``Options.cpu_chunk``
    samples one after another, so the chunk's size costs nothing there. An accelerator runs a
    chunk's samples at once, and a larger chunk takes it about as long."""
    return SETTLE_N if jax.default_backend() == "cpu" else 4096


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


def mc_check(
    cfg: TuneConfig,
    jb: Job,
    named: dict,
    controller: str,
    progress: Progress | None = None,
    out: str | None = None,
    tuned: str = "tuned",
) -> dict:
    """The Monte Carlo check: ``check_n`` fresh airframes of the job's population (seed
    ``check_seed``), the noise redrawn at the airframe's sensor period, each gain set at the dt
    it needs (``montecarlo.resolve_dt``); per gain set failures, Wilson 95%, median/p95 RMS.

    The gain sets beside ``tuned`` (the references) are checked sequentially: first on airframes
    0..``SETTLE_N`` - 1, and one that fails any of them stops there (its Wilson interval then
    excludes 0: "it fails" is settled, and its failure rate is known to a few per cent); the
    others go on to all ``check_n`` with the tuned gains, which always get them all. With ``out``
    the runs go to ``out`` (those on all airframes) and ``out``/references (the first stage)."""
    t = cfg.tuning
    n = int(t.check_n)
    if out is not None and os.path.exists(os.path.join(out, "manifest.json")):
        import shutil

        shutil.rmtree(out)  # a new check for new gains (montecarlo.py --resume continues runs, not this)
    refs = {k: g for k, g in named.items() if k != tuned} if n > SETTLE_N else {}
    rows = {}
    if refs:
        sub = None if out is None else os.path.join(out, "references")
        rows = _mc_rows(cfg, jb, refs, controller, SETTLE_N, progress, sub, "Monte Carlo check: references")
    rest = {k: g for k, g in named.items() if not (k in rows and rows[k]["failures"] > 0)}
    rows.update(_mc_rows(cfg, jb, rest, controller, n, progress, out, "Monte Carlo check"))
    return {k: rows[k] for k in named}


def _mc_rows(cfg: TuneConfig, jb: Job, named: dict, controller: str, n: int, progress, out, phase: str) -> dict:
    """``named`` on airframes 0..n-1 of the check (``mc_check``): their rows."""
    t = cfg.tuning
    sc, pop = mc_scenario(jb), jb.pop
    configs = [mc.Config(name.replace(" ", "_").lower(), g, controller) for name, g in named.items()]
    res = mc.run(
        sc, configs, pop, n, seed=int(t.check_seed), chunk=_check_chunk(), out=out,
        progress=lambda d, _: emit(progress, phase, d, n, "airframe"),
    )  # fmt: skip
    summary = mc.summarize(res, peak_limit_deg=float(t.check_peak_limit_deg))
    rows = {}
    for name, c in zip(named, configs):
        s = summary["configs"][c.name]
        r = s["metrics"]["rms_deg"]
        rows[name] = dict(
            n=s["n"],
            failures=s["failures"],
            wilson95=s["wilson95"],
            rms_p50=r["p50"] if r else None,
            rms_p95=r["p95"] if r else None,
            dt=float(mc.resolve_dt(sc, c, pop)),
        )
    return rows


def worst_search(cfg: TuneConfig, jb: Job, g, controller: str, seed: int, sims: int, name: str, **kw):
    """The combined worst-case search (``studies.worst.combined_search``) for gains ``g`` on the
    job's population, at the Monte Carlo check's scenario and failure limit: (problem, found)."""
    t = cfg.tuning
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t.check_peak_limit_deg), name)
    f = W.combined_search(p, sims=sims, seed=seed, batch=int(t.worst_batch), starts=int(t.worst_starts), **kw)
    return p, f


def worst_rows(
    cfg: TuneConfig, jb: Job, named: dict, controller: str, progress: Progress | None = None, tuned: str = "tuned"
) -> dict:
    """Per gain set, the worst airframe the combined search finds in the population's support
    (``worst_sims`` simulations, seed ``check_seed``: the Monte Carlo check's draws for its
    noise keys, a seed the robust loop did not search with): its parameters, peak [deg], whether
    it fails, the simulations by stage, the failing airframes found. The tuned gains get the
    whole budget; a reference gain set's search ends at its first failure (its verdict).
    Simulations, not seconds: the same report on every machine."""
    t = cfg.tuning
    sims = int(t.worst_sims)
    total = sims * len(named)
    out, base = {}, 0
    for name, g in named.items():

        def on(f, base=base):
            emit(progress, "worst-case search", base + f.simulations, total, "sim")

        p, f = worst_search(
            cfg, jb, g, controller, int(t.check_seed), sims, name, progress=on, stop_at_failure=name != tuned
        )
        base += sims
        out[name] = _search_row(p, f)
    emit(progress, "worst-case search", total, total, "sim")
    return out


def _search_row(p, f) -> dict:
    """What the report keeps of a search: the worst airframe (replayable: its params and noise
    key), the failures found (up to ``FAILURES_KEPT``) and where in the box they lie, the
    simulations by stage."""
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


def adversarial_check(cfg: TuneConfig, jb: Job, g, controller: str, airframes: list[dict]) -> dict:
    """The robust loop's adversarial airframes simulated again with gains ``g``, from their params
    and noise keys (``worst.Problem.replay``): how many fail, the worst peak [deg] (None: one diverged)."""
    t = cfg.tuning
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t.check_peak_limit_deg), "tuned")
    peak, status = p.replay(airframes)
    bad = (status != OK) | (peak.max(axis=1) > float(t.check_peak_limit_deg))
    worst = None if np.any(status != OK) else float(peak.max())
    return dict(n=len(airframes), failing=int(bad.sum()), worst_peak_deg=worst)


def slowing_evidence(cfg: TuneConfig, jb: Job, g, controller: str, failures: list[dict]) -> dict | None:
    """What the failures found for gains ``g`` would take: the least slowing of ``g``
    (``tuning.slowed`` on every channel, over ``tuning.DESIGN_SCALES``) whose runs on every one of
    ``failures`` (``Found.worst``'s dicts) stay within the failure limit, its worst peak [deg],
    and which of the tuner's linear checks (``Tuner.linear_checks``) it breaks; None for gains
    without (55) or where no slowing up to 8x passes them. Slowed gains that pass the failures
    and every check are gains the robust loop did not reach; a check they break is what stands
    between this population and a slower loop that flies it."""
    if not failures or not isinstance(g, DSUDEGains):
        return None
    t = cfg.tuning
    p = W.Problem(mc_scenario(jb), g, jb.pop, controller, "peak", float(t.check_peak_limit_deg), "tuned")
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
    ok = np.flatnonzero(peak <= float(t.check_peak_limit_deg))
    if ok.size == 0:
        return None
    i = int(ok[0])
    probe, _ = build_tuner(cfg, jb.sc, jb.pop, rms_reference=None)
    g1 = tu.slowed(g, scales[i])
    checks = probe.linear_checks(DSUDEGains(*(np.asarray(v)[None] for v in g1)))
    return dict(scale=float(scales[i]), n=n, worst_peak_deg=float(peak[i]),
                breaks=[name for name, passed in checks.items() if not passed[0]])  # fmt: skip


def engineer_report(
    cfg: TuneConfig,
    jb: Job,
    named: dict,
    refs: Refs,
    *,
    check: bool = True,
    progress: Progress | None = None,
    mc_out: str | None = None,
    adversarial: list | None = None,
    robust: dict | None = None,
    clock: Phases | None = None,
) -> TuneResult:
    """The report of gain sets ``named`` (the references and the tuned ones) on the job's airframe;
    ``check``: run the Monte Carlo check and the worst-case search; ``adversarial``: the robust
    loop's airframes, simulated again with the tuned gains; ``robust``: the loop's record
    (``robust.loop_record``), whose confirming searches the margin target counts; ``clock`` times
    its phases."""
    clock = clock or Phases()
    t = cfg.tuning
    controller, switch_at, sc = t.controller, float(t.switch_at), jb.sc
    rep = _header(cfg, jb, refs, named.get("tuned"))
    rep.robust = robust
    with clock("report: nominal runs, linear loop, delay margins, exponent"):
        todo = {k: g for k, g in named.items() if k not in refs.nominal}
        rows = {**refs.nominal, **nominal_rows(sc, todo, controller, switch_at)}
        rep.nominal = {k: rows[k] for k in named}
        linearized = CONTROLLERS[controller].has_rates and all(isinstance(g, DSUDEGains) for g in named.values())
        rep.linear = linear_rows(sc, named, controller) if linearized else {}
        rep.delay = simulated_delay_margin(sc, named, controller)
        rep.lyapunov = trajectory_rows(sc, named, controller)
    checked = {k: g for k, g in named.items() if k not in refs.unchecked}
    if check and t.check_n > 0:
        with clock("Monte Carlo check"):
            rep.mc = mc_check(cfg, jb, checked, controller, progress, out=mc_out)
    elif t.check_n > 0:
        rep.mc_note = "Monte Carlo check: skipped (interrupted; rerun with --resume)"
    if check and t.worst_sims > 0:
        with clock("worst-case search"):
            rep.worst = worst_rows(cfg, jb, checked, controller, progress)
    w = (rep.worst or {}).get("tuned")
    with clock("report: slowing, adversarial airframes"):
        if w and w["failed"]:
            rep.slowing = slowing_evidence(cfg, jb, named["tuned"], controller, w["failures"])
        if check and adversarial and "tuned" in named:
            rep.adversarial_check = adversarial_check(cfg, jb, named["tuned"], controller, adversarial)
    if "tuned" in named:
        rep.targets = rep.check_targets()
    return rep


def _header(cfg: TuneConfig, jb: Job, refs: Refs, tuned) -> TuneResult:
    """A report with what it is about filled in (the airframe, the scenario, the targets' settings)."""
    t, sc = cfg.tuning, jb.sc
    return TuneResult(
        airframe=jb.airframe.describe(),
        scenario=f"dt = {sc.dt:g} s, T = {sc.T:g} s, population: {len(jb.pop.components)} samplers "
        f"({', '.join(type(c).__name__ for c in jb.pop.components)})",
        notes=list(refs.notes),
        rms_window=list(sc.rms_window),
        switch_at=float(t.switch_at),
        td=float(np.max(np.asarray(sc.td))),
        J_nominal=[float(x) for x in np.broadcast_to(np.asarray(sc.J, np.float64), (3,))],
        peak_after=float(sc.peak_after),
        check_seed=int(t.check_seed),
        peak_limit_deg=float(t.check_peak_limit_deg),
        margin=float(t.adversarial_margin),
        delay_factor=float(t.delay_factor),
        damping_min=float(t.damping_min),
        baseline=refs.baseline,
        nominal_reference=refs.nominal_reference,
        gains=tuned,
    )
