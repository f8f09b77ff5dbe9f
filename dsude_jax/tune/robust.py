"""The robust loop (systune's for real parameter uncertainty, on the nonlinear loop): rounds of
falsify by search, hold the airframes found to a margin, tune again (``robust_rounds``)."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from ..model.controllers import CONTROLLERS, DSUDEGains
from ..sim.scenario import Scenario
from ..studies import tuning as tu
from ..studies.uncertainty import apply
from .baselines import Refs
from .checks import worst_search
from .config import TuneConfig, Tuning
from .problem import Job, Progress, build_tuner, emit
from .result import _jsonable

# The guard's airframes a call: four rounds' worth at the default 8 a round. The first rounds
# hold few airframes, and a block with none of them is not run (``tuning.Guard.block``).
GUARD_BLOCK = 32


def _guard(scenario: Scenario, airframes: list[dict], capacity: int, t: Tuning) -> tu.Guard:
    """The adversarial airframes (``Found.worst``'s dicts) as the Tuner's ``Guard``: their params
    and noise keys in one batch at the search's ``scenario``, padded to ``capacity`` rows by
    inactive copies of the first (one program for every round), run ``GUARD_BLOCK`` a call."""
    rows = airframes + [airframes[0]] * (capacity - len(airframes))
    fields = {k: np.asarray([a["params"][k] for a in rows], np.float64) for k in rows[0]["params"]}
    noise = np.asarray([a["noise_key"] for a in rows], np.uint32)
    return tu.Guard(
        apply(scenario, fields, noise),
        limit=float(np.radians(t.check_peak_limit_deg)),
        margin=t.aim,
        weight=float(t.adversarial_weight),
        active=np.arange(capacity) < len(airframes),
        block=GUARD_BLOCK,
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
# Where none of those passes the linear checks (a loop whose slowest mode sits near alpha_max,
# which a slowing of 1.15x already pushes past it), small ones, in a batch of the same shape.
FINE_SLOWINGS = tuple((s, c) for s in (1.03, 1.06, 1.09) for c in (None, 0, 1, 2)) + (
    (1.015, None), (1.045, None), (1.075, None)
)  # fmt: skip


def _slowed(g, moves) -> list:
    """``g`` slowed by each (scale, channel or None: every channel) of ``moves``."""
    out = []
    for s, c in moves:
        scale = np.full(3, s) if c is None else 1.0 + (s - 1.0) * np.eye(3)[c]
        out.append(DSUDEGains(*(np.asarray(v, np.float64) for v in tu.slowed(g, scale))))
    return out


def _round_start(tuner: tu.Tuner, g, closeness: np.ndarray):
    """Where a robust round's steps start: ``g``, unless it is not admissible with the guard or
    a guard airframe fails with it or has its hinge at its cap (``closeness``: theirs at ``g``,
    1 at the failure limit), and then the admissible one of least loss of ``g`` and its slowed
    versions (``SLOWINGS``, or ``FINE_SLOWINGS`` where no slowing of those is admissible).
    Returns (gains, (scale, channel or None), g's own loss: inf where g is not admissible). A loop
    that a corner of the box drives past the limit, into a slew-limited oscillation or a spin, has
    no useful gradient there (its peak is chaotic in the gains; the capped hinge has none at
    all); slowing the loop down leaves such a basin, and the steps that follow take back what it
    costs. Where the gradient has something to say, a slowing would only trade one channel's
    accuracy for the hinge, and the steps alone do better."""
    gd = tuner.guard
    loss, _, _, ok = tuner.score(tuner.stack([g]), grad=True)  # the steps' program: nothing new to compile
    own = float(np.where(ok, loss, np.inf)[0])
    if not isinstance(g, DSUDEGains) or (np.isfinite(own) and closeness.max() < min(1.0, gd.margin + gd.cap)):
        return g, (1.0, None), own
    for slowings in (SLOWINGS, FINE_SLOWINGS):
        cands, moves = [g, *_slowed(g, slowings)], [(1.0, None), *slowings]
        loss, _, _, ok = tuner.score(tuner.stack(cands))
        loss = np.where(ok, loss, np.inf)
        if np.isfinite(loss[1:]).any():
            break
    i = int(np.argmin(loss)) if np.isfinite(loss).any() else 0
    return cands[i], moves[i], own


class _Loop:
    """The loop's state across rounds: the adversarial set, the rounds' rows, the gains, and the
    Tuner and method of the rounds' steps (built at the first round that adds airframes: one
    program for every round after it)."""

    def __init__(self, cfg: TuneConfig, jb: Job, refs: Refs, g):
        self.cfg, self.jb, self.refs, self.g = cfg, jb, refs, g
        self.added, self.rounds, self.tuner, self.method = [], [], None, None

    def load(self, path: str) -> None:
        with open(path) as f:
            saved = json.load(f)
        self.added, self.rounds = saved["added"], saved["rounds"]
        self.g = type(self.g)(**{k: np.asarray(v, np.float64) for k, v in saved["gains"].items()})

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            gains = {k: [float(x) for x in v] for k, v in self.g.per_channel()._asdict().items()}
            json.dump(_jsonable(dict(added=self.added, rounds=self.rounds, gains=gains)), f)

    def hold(self, scenario: Scenario) -> None:
        """Hold the adversarial set (``_guard``) in the rounds' Tuner, building it the first time."""
        t = self.cfg.tuning
        guard = _guard(scenario, self.added, t.adversarial_rounds * t.adversarial_members, t)
        if self.tuner is not None:  # the same programs, the next set of airframes
            self.tuner.hold(guard)
            return
        sample, steps = t.adversarial_sample_steps, t.adversarial_steps
        # each round: CMA-ES (global: it leaves a basin the gradient cannot) from its best start,
        # then gradient steps from CMA-ES's best point
        adv = (
            dict(method="hybrid", steps=sample + steps, sample_steps=sample, starts=1)
            if sample
            else dict(method="adam", steps=steps)
        )
        has_55 = CONTROLLERS[t.controller].has_55
        rms_reference = self.refs.nominal[self.refs.nominal_reference] if has_55 else None
        jb = self.jb
        self.tuner, self.method = build_tuner(
            self.cfg.replace(**adv), jb.sc, jb.pop, self.refs.cap, rms_reference, guard=guard
        )

    def tune(self, r: int, over: list, progress: Progress | None, stop) -> dict | None:
        """A round's steps on the members and the held set, from ``_round_start``; the round's row
        (None: ``stop`` ended it)."""
        t, tuner, method = self.cfg.tuning, self.tuner, self.method
        n = t.adversarial_sample_steps + t.adversarial_steps
        before = tuner.guard_closeness(tuner.stack([self.g]))[0, : len(self.added)]
        start, move, loss_before = _round_start(tuner, self.g, before)
        state = method.init([start])
        while state.step < n and not stop():
            state, _ = method.step(state)
            emit(progress, f"robust round {r}: tune", state.step, n, "step", loss=float(method.best(state)[1]))
        if stop():
            return None
        g_new, loss_after = method.best(state)
        if np.isfinite(loss_after):
            self.g = g_new
        after = tuner.guard_closeness(tuner.stack([self.g]))[0, : len(self.added)]
        finite = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731
        return dict(
            added=[_brief(a) for a in over],
            guarded=len(self.added),
            members=tuner.K,
            start=dict(scale=move[0], channel=move[1]),
            loss_before=finite(loss_before),
            loss_after=finite(loss_after),
            closeness_before=float(before.max()),
            closeness_after=float(after.max()),
        )


def loop_record(t: Tuning, rounds: list) -> dict | None:
    """The report's record of the loop (None where it did not run): its rounds and settings."""
    if not rounds:
        return None
    margin = float(t.adversarial_margin)
    return dict(rounds=rounds, margin=margin, aim=t.aim, cap=t.adversarial_rounds, clean_searches=t.clean_searches)


def robust_rounds(
    cfg: TuneConfig, jb: Job, refs: Refs, g, *, out: str | None = None, resume: bool = False,
    progress: Progress | None = None, stop=lambda: False,
):  # fmt: skip
    """The robust loop after the tuning: up to ``adversarial_rounds`` rounds of

    1. falsify: the combined search (``falsify_sims`` simulations, seed check_seed + round, the
       rounds counted from 1: never the report's) on the gains so far; when no airframe scores
       above the aim (``Tuning.aim``: ``adversarial_margin`` less ``adversarial_buffer``) in
       ``clean_searches`` rounds in a row (the later ones search the same gains with the next
       seeds) the loop has converged and ends;
    2. the ``adversarial_members`` highest-scoring distinct airframes above the aim join the
       adversarial set (all rounds' together), held to it by a hinge (``tuning.Guard``);
    3. from the gains (or, where the gradient has nothing to say, a slowed version: ``_round_start``),
       ``adversarial_sample_steps`` CMA-ES steps, then ``adversarial_steps`` gradient steps, on
       the members and that set.

    Each finished round is written to ``out``/robust.json (the set, the rounds, the gains: plain
    JSON), which ``resume`` continues from; ``stop`` (polled between steps) drops the round in
    progress. Returns (gains, rounds, the adversarial set, whether ``stop`` ended it)."""
    t = cfg.tuning
    loop = _Loop(cfg, jb, refs, g)
    path = None if out is None else os.path.join(out, "robust.json")
    if resume and path and os.path.exists(path):
        loop.load(path)
    rounds = loop.rounds
    while len(rounds) < t.adversarial_rounds and not (rounds and rounds[-1]["converged"]) and not stop():
        r, t0 = len(rounds) + 1, time.perf_counter()
        sims = t.falsify_sims
        p, found = worst_search(
            cfg, jb, loop.g, t.controller, t.check_seed + r, sims, "tuned",
            progress=lambda f, r=r, n=sims: emit(progress, f"robust round {r}: falsify", f.simulations, n, "sim"),
            should_stop=stop,
        )  # fmt: skip
        if stop():
            break
        worst = found.worst(t.adversarial_members)
        over = [a for a in worst if a["score"] > t.aim]
        # clean rounds in a row, this one included (an older robust.json has no counts; its clean row ended the loop)
        clean = 1 + (rounds[-1].get("clean", 0) if rounds else 0) if not over else 0
        row = dict(
            round=r, search=found.summary(), worst=_brief(worst[0]), clean=clean,
            converged=clean >= t.clean_searches, added=[],
        )  # fmt: skip
        if over:
            loop.added += over
            loop.hold(p.scenario)
            tuned = loop.tune(r, over, progress, stop)
            if tuned is None:
                loop.added = loop.added[: len(loop.added) - len(over)]
                break
            row.update(tuned)
        row["seconds"] = round(time.perf_counter() - t0, 1)
        rounds.append(row)
        if path:
            loop.save(path)
    return loop.g, rounds, loop.added, bool(stop())
