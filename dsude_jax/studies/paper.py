"""Section 4 of the paper, checked: Table 2's sweep and the claims of the text as verdicts
computed from runs (docs/paper_claims.md). ``python -m dsude_jax.cli.paper`` prints and plots them."""

from __future__ import annotations

import numpy as np

from ..model.controllers import DSUDEGains
from ..model.references import PaperReference
from ..sim.rollout import evaluate, rms, simulate
from ..sim.scenario import paper_scenario, recommended_dt

TABLE2_TS = (0.001, 0.01, 0.03, 0.05)
TABLE2_PAPER = np.array(
    [[0.6434, 0.3604, 0.2545], [0.6543, 0.3729, 0.3923], [0.6571, 0.3934, 0.3953], [0.6629, 0.4131, 0.4219]]
)


def table2(sc=None):
    """14-16 s RMS [deg], shape (4, 3), for Table 2's Ts values; returns (rms, trajectory batch, dt)."""
    sc = sc or paper_scenario()
    ts = np.array(TABLE2_TS)[:, None]
    g = DSUDEGains.table1()._replace(Ts2=ts, Ts3=ts)
    dt = recommended_dt(sc, g)
    out = simulate(sc.replace(dt=dt), g)
    return np.degrees(np.asarray(out.metrics.rms)), out, dt


# What Table 2's figure depends on that the paper does not state: the RMS window [s] and the
# reference's time origin (here the yaw sinusoid's start, Fig. 3's 8 s) [s].
TABLE2_WINDOWS = ((14.0, 16.0), (12.0, 16.0), (13.0, 15.0), (15.0, 17.0))
TABLE2_SWITCHES = (7.5, 8.5)


def table2_sensitivity(sc=None, runs=None) -> list[dict]:
    """Table 2 against the paper's under other readings of its setup: per RMS window (from
    Table 2's own runs) and per yaw start time (runs of their own, 14-16 s), the 12 values'
    relative difference to the paper's: ``setting``, ``rel`` (4, 3) and ``mean_abs`` (the
    mean of |rel| per channel, (3,), and over all 12). ``runs``: ``table2(sc)``'s result, if
    already computed."""
    sc = sc or paper_scenario()
    _, out, dt = runs or table2(sc)
    rows = []

    def row(setting, values):
        rel = np.asarray(values) / TABLE2_PAPER - 1.0
        rows.append(dict(setting=setting, rel=rel, mean_abs=np.abs(rel).mean(0), mean_abs_all=np.abs(rel).mean()))

    for t0, t1 in TABLE2_WINDOWS:
        row(f"RMS over {t0:g}-{t1:g} s", np.degrees(np.asarray(rms(out, t0, t1))))
    ts = np.array(TABLE2_TS)[:, None]
    g = DSUDEGains.table1()._replace(Ts2=ts, Ts3=ts)
    for s in TABLE2_SWITCHES:
        ref = PaperReference(psi_switch=s)
        m = evaluate(sc.replace(dt=dt, reference=ref), g)
        row(f"yaw sinusoid from {s:g} s (14-16 s)", np.degrees(np.asarray(m.rms)))
    return rows


# Facts, not verdicts: what cannot be checked here, and why.
NOT_REPRODUCIBLE = [
    dict(
        claim="Figs. 6, 7: DSUDE vs CMUDE (similar errors with Table 1; CMUDE unstable with Table 3)",
        here="CMUDE's control law is not in the paper's text (docs/model.md section 3): not simulated or approximated",
    )
]

# Verdict rules (docs/paper_claims.md states them beside the table).
REL_TOL = 0.05  # a value "agrees" with the paper's within 5%
ENVELOPE_FLAT = 0.01  # |fitted envelope growth| below this [1/s]: a sustained oscillation
SETTLE_BAND = 1.0  # [deg] convergence: every channel's error within this band


def _trend(values, smaller_ts_larger: bool) -> int:
    """How many adjacent Ts pairs (Ts ascending) follow the claimed direction."""
    d = np.diff(np.asarray(values))
    return int(np.sum(d < 0) if smaller_ts_larger else np.sum(d > 0))


def _overshoot(e, t, t0: float, t1: float) -> float:
    """Largest |e| on [t0, t1) after e first changes sign there (a step's overshoot)."""
    sel = (t >= t0) & (t < t1)
    x = e[sel]
    k = int(np.argmax(np.sign(x) != np.sign(x[0])))
    return float(np.abs(x[k:]).max()) if k > 0 else 0.0


def envelope_growth(t, e, start: float = 2.0, window: float = 2.0) -> np.ndarray:
    """Fitted growth rate [1/s] of |e|'s envelope per channel: a least-squares line through
    log(max |e|) over consecutive ``window``-long pieces from ``start`` on. e: (n, 3)."""
    edges = np.arange(start, t[-1] - window / 2, window)
    peaks = np.array([np.abs(e[(t >= lo) & (t < lo + window)]).max(axis=0) for lo in edges])
    mid = edges + window / 2
    return np.polyfit(mid, np.log(peaks), 1)[0]


def claims() -> list[dict]:
    """Section 4's checkable claims, each measured on this simulator: what the paper says,
    what we get, and the verdict that follows from the numbers by the rules above
    ("agrees", "partly" or "differs"). ``NOT_REPRODUCIBLE`` lists what cannot be checked.
    docs/paper_claims.md explains each; tests/test_paper_claims.py compares its table."""
    sc = paper_scenario()
    rms, tr, _ = table2(sc)
    return _fig4(sc) + _table2(rms) + _fig5(tr) + _figs67(sc)


def _fig4(sc) -> list[dict]:
    """Fig. 4: DSUDE against RDSUDE over Ta."""
    g1 = DSUDEGains.table1()
    out = []
    tas = np.array([[0.02], [0.05], [0.1]])
    ds, rd = evaluate(sc.replace(Ta=tas), g1, "dsude"), evaluate(sc.replace(Ta=tas), g1, "rdsude")
    r_ds, r_rd = np.degrees(np.asarray(ds.rms)), np.degrees(np.asarray(rd.rms))
    tr = simulate(sc.replace(Ta=0.1), g1, "rdsude")
    growth = envelope_growth(np.asarray(tr.t), np.asarray(tr.error))
    g_max = float(growth.max())
    kind = "growing" if g_max > ENVELOPE_FLAT else ("sustained" if g_max >= -ENVELOPE_FLAT else "decaying")
    out.append(
        dict(
            claim="Fig. 4: RDSUDE cannot make the error converge at Ta = 0.1; DSUDE does",
            here=f"RMS 14-16 s pitch at Ta = 0.02 / 0.05 / 0.1: DSUDE {r_ds[:, 1].round(3)}, "
            f"RDSUDE {r_rd[:, 1].round(3)} deg; RDSUDE's oscillation at Ta = 0.1 is {kind} "
            f"(envelope growth 2-20 s, roll / pitch / yaw: {growth.round(3)} 1/s)",
            verdict="agrees" if r_rd[2, 1] > 10 * r_ds[2, 1] and r_rd[0, 1] < 1.1 * r_ds[0, 1] else "differs",
            oscillation=kind,
        )
    )

    return out


def _table2(rms) -> list[dict]:
    """Table 2: the trend with Ts and the values."""
    out = []
    pitch_yaw_fall = bool(np.all(np.diff(rms[:, 1]) > 0) and np.all(np.diff(rms[:, 2]) > 0))
    roll_fall = bool(np.all(np.diff(rms[:, 0]) > 0))
    out.append(
        dict(
            claim="Table 2: smaller Ts gives a lower 14-16 s RMS",
            here=f"pitch {rms[:, 1].round(4)}, yaw {rms[:, 2].round(4)} fall with Ts; roll {rms[:, 0].round(4)} "
            f"{'falls' if roll_fall else 'is flat / rises slightly'} (Ts = {TABLE2_TS})",
            verdict="agrees" if pitch_yaw_fall and roll_fall else ("partly" if pitch_yaw_fall else "differs"),
        )
    )
    rel = rms / TABLE2_PAPER - 1
    close = int(np.sum(np.abs(rel) <= REL_TOL))
    out.append(
        dict(
            claim="Table 2: the RMS values themselves",
            here=f"relative difference roll {rel[:, 0].min():+.1%}..{rel[:, 0].max():+.1%}, pitch "
            f"{rel[:, 1].min():+.1%}..{rel[:, 1].max():+.1%}, yaw {rel[:, 2].min():+.1%}..{rel[:, 2].max():+.1%}; "
            f"{close} of {rel.size} within {REL_TOL:.0%}",
            verdict="agrees" if close == rel.size else ("partly" if 2 * close >= rel.size else "differs"),
        )
    )
    return out


def _fig5(tr) -> list[dict]:
    """Fig. 5: overshoot, oscillation and convergence against Ts, from Table 2's runs."""
    out = []
    t = np.asarray(tr.t[0])
    e = np.degrees(np.asarray(tr.error))
    # The reference's true jumps: the roll and yaw steps at t = 0 (the state starts at zero,
    # the reference at 10 deg); at 8 s only the yaw reference's slope jumps.
    step_roll = [_overshoot(e[i, :, 0], t, 0.0, 8.0) for i in range(len(TABLE2_TS))]
    step_yaw = [_overshoot(e[i, :, 2], t, 0.0, 8.0) for i in range(len(TABLE2_TS))]
    jump = (t > 8.0) & (t < 9.5)
    slope = np.abs(e[:, jump, 2]).max(axis=1)
    trends = [_trend(v, True) for v in (step_roll, step_yaw, slope)]
    n_pairs = len(TABLE2_TS) - 1
    out.append(
        dict(
            claim="Fig. 5: a smaller Ts gives a larger overshoot where the reference changes discontinuously",
            here=f"for Ts = {TABLE2_TS}: overshoot after the t = 0 steps roll {np.round(step_roll, 2)}, yaw "
            f"{np.round(step_yaw, 2)} deg (larger for smaller Ts in {trends[0]} and {trends[1]} of {n_pairs} "
            f"adjacent pairs); peak abs yaw error after the 8 s slope change (8-9.5 s) {slope.round(3)} deg "
            f"({trends[2]} of {n_pairs})",
            verdict="agrees" if min(trends) == n_pairs else ("differs" if max(trends) == 0 else "partly"),
        )
    )
    early = (t > 0.5) & (t < 5.0)
    osc = np.abs(e[:, early, :]).max(axis=(1, 2))
    before = t < 8.0
    worst = np.abs(e[:, before, :]).max(axis=-1)  # (Ts, time)
    settle = [float(t[before][np.nonzero(w > SETTLE_BAND)[0][-1] + 1]) for w in worst]
    trends = [_trend(v, False) for v in (osc, settle)]
    out.append(
        dict(
            claim="Fig. 5: a larger Ts gives a more severe oscillation of the error and a slower convergence",
            here=f"for Ts = {TABLE2_TS}: peak abs error 0.5-5 s {osc.round(3)} deg (the t = 0 steps' overshoot of "
            f"4; larger for larger Ts in {trends[0]} of {n_pairs} pairs); time after which every channel stays "
            f"within {SETTLE_BAND:g} deg until 8 s {np.round(settle, 3)} s ({trends[1]} of {n_pairs})",
            verdict="agrees" if min(trends) == n_pairs else ("differs" if max(trends) == 0 else "partly"),
        )
    )

    return out


def _figs67(sc) -> list[dict]:
    """Figs. 6 and 7: Table 1 against Table 3 (accuracy, transient, UDE errors)."""
    g1, g3 = DSUDEGains.table1(), DSUDEGains.table3()
    out = []
    sc3 = sc.replace(dt=recommended_dt(sc, g3))
    m1, m3 = evaluate(sc, g1), evaluate(sc3, g3)
    r1, r3 = np.degrees(np.asarray(m1.rms)), np.degrees(np.asarray(m3.rms))
    out.append(
        dict(
            claim="Fig. 6: the smaller parameters of Table 3 (Tf1 < Tf2) stay stable and track more accurately",
            here=f"RMS Table 1 {r1.round(4)}, Table 3 {r3.round(4)} deg; Table 3 needs dt = {sc3.dt:g} s",
            verdict="agrees" if int(m3.status) == 0 and np.all(r3 < r1) else "differs",
        )
    )
    zc, ude = [], []
    for g, s_ in ((g1, sc), (g3, sc3)):
        x = simulate(s_, g)
        tt, ee = np.asarray(x.t), np.asarray(x.error)
        sel = (tt > 0.3) & (tt < 5.0)
        zc.append([int((np.diff(np.sign(ee[sel, c])) != 0).sum()) for c in range(3)])
        w = (tt >= sc.rms_window[0]) & (tt < sc.rms_window[1])
        ude.append([float(np.sqrt(np.mean((np.asarray(f) - np.asarray(fh))[w, 1] ** 2))) for f, fh in
                    ((x.f1, x.f1_hat), (x.f2, x.f2_hat), (x.fa, x.fa_hat))])  # fmt: skip
    out.append(
        dict(
            claim="Fig. 6: with the smaller parameters the transient oscillation can be significant",
            here=f"zero crossings of the error in 0.3-5 s (roll, pitch, yaw): Table 1 {zc[0]}, Table 3 {zc[1]}",
            verdict="agrees" if sum(zc[1]) > sum(zc[0]) else "differs",
        )
    )
    smaller = int(np.sum(np.array(ude[1]) < np.array(ude[0])))
    out.append(
        dict(
            claim="Fig. 7 (DSUDE's curves): the UDE estimation errors, pitch channel, agree with the above: "
            "smaller with Table 3's parameters than with Table 1's",
            here=f"RMS 14-16 s of f1 - f1_hat, f2 - f2_hat, fa - fa_hat: Table 1 {np.round(ude[0], 4)}, "
            f"Table 3 {np.round(ude[1], 4)} (rad/s, rad/s^2, rad/s^2); smaller with Table 3 in {smaller} of 3 loops",
            verdict="agrees" if smaller == 3 else ("differs" if smaller == 0 else "partly"),
        )
    )
    return out


def claims_table(rows: list[dict]) -> str:
    """The claims as docs/paper_claims.md's markdown table (``--claims``)."""
    lines = ["| # | The paper says | Here | Verdict |", "|---|---|---|---|"]
    for i, c in enumerate(rows, 1):
        lines.append(f"| {i} | {c['claim']} | {c['here']} | {c['verdict']} |")
    return "\n".join(lines)
