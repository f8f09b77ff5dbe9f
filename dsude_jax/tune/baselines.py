"""The gain sets a tune job is set against (``reference_gains``): the paper's Table 1 and Table 3,
the gains flown today, and a stable design where those are not stable on the airframe."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..model.controllers import CONTROLLERS, DSUDEGains
from ..studies import tuning as tu
from .problem import Job, build_tuner, nominal_rows

STABLE_DESIGN_TRIES = 8  # slowed baselines whose nominal run reference_gains tries, least slowed first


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


def reference_gains(jb: Job, gains=None) -> Refs:
    """The gains a run is set against, and where its search starts.

    Rows: Table 1 and Table 3 (DSUDE-gain controllers; the controller's hand-placed gains
    otherwise) and, with ``gains`` (gains, or a gains.json path), "baseline": the gains flown
    today. The targets compare with the baseline; without them, on the paper's airframe, with Table 1 (fleet, overshoot)
    and Table 3 (nominal RMS) as the paper does, and elsewhere with Table 1. A baseline that
    does not pass the tuner's checks on this airframe (the linear ones, and a converged
    nominal run) is reported so, and the search starts from the least slowed version of it
    that passes them (``tuning.stable_designs``; its nominal run tried for the first
    ``STABLE_DESIGN_TRIES``), a row of its own."""
    cfg, sc, pop, af = jb.cfg, jb.sc, jb.pop, jb.airframe
    t = cfg.tuning
    controller = t.controller
    cls = CONTROLLERS[controller].gains_cls
    if cls is DSUDEGains:
        named = {"Table 1": DSUDEGains.table1(), "Table 3": DSUDEGains.table3()}
    else:
        named = {"hand-placed": cls.hand_placed()}
    if gains is not None:
        named["baseline"] = gains if isinstance(gains, cls) else cls.load(gains)
    flown = gains is not None
    baseline = "baseline" if flown else next(iter(named))
    paper_roles = cls is DSUDEGains and not flown and af.is_paper()
    nominal_reference = "Table 3" if paper_roles else baseline
    probe, _ = build_tuner(cfg, sc, pop, rms_reference=None)
    switch_at = float(t.switch_at)
    rows = nominal_rows(sc, named, controller, switch_at)
    notes, unchecked = [], () if af.is_paper() or cls is not DSUDEGains else ("Table 3",)
    failing = {name: _failed_checks(probe, g, rows[name]) for name, g in named.items()}
    for name, why in failing.items():
        if why:
            notes.append(f"{name} does not pass the tuner's checks on this airframe: {'; '.join(why)}")
    starts = [named[baseline]] + ([named["Table 3"]] if paper_roles else [])
    if failing[baseline] and not paper_roles and cls is DSUDEGains:
        label = f"slowed {baseline}" if len(baseline) < 9 else "design"
        found = _stable_design(probe, jb, named[baseline], failing[baseline], label)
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
            if not flown:
                baseline = nominal_reference = label
    cap = None
    if t.peak_cap_factor > 0:
        cap = tuple(float(x) * t.peak_cap_factor for x in rows[baseline]["peak_switch"])
    return Refs(named, baseline, nominal_reference, starts, notes, rows, unchecked, cap)


def _stable_design(probe: tu.Tuner, jb: Job, g, why: list, label: str):
    """The least slowing of ``g`` (``tuning.stable_designs``) that passes the tuner's checks, its
    nominal run tried for the first ``STABLE_DESIGN_TRIES``: (scale, gains, nominal row) or None."""
    t = jb.cfg.tuning
    tried = 0
    for scale, design in tu.stable_designs(probe, g):
        if scale == 1.0 and not any(w for w in why if "nominal run" not in w):
            continue  # the linear checks pass unslowed: its nominal run is what fails
        row = nominal_rows(jb.sc, {label: design}, t.controller, float(t.switch_at))[label]
        tried += 1
        if not _failed_checks(probe, design, row) or tried == STABLE_DESIGN_TRIES:
            return scale, design, row
    return None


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
