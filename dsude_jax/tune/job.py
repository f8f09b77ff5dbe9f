"""The tune job (``run``): tune, then check the result the way an engineer would.

``run`` builds the members (the nominal airframe and K airframes of its population), sets the
reference gains (``baselines.reference_gains``), runs the configured method
(``tuning.make_method``), then the robust loop (``robust.robust_rounds``: falsify by search,
hold the airframes found to a margin, tune again), and then ``checks.engineer_report`` puts the
reference and the tuned gains side by side (``result.TuneResult``). With ``out`` it writes the
run folder as it goes (a checkpoint every 10 steps, the history, the robust loop's rounds) and at
the end (gains.json with its ``verified`` block, report.txt, report.json, the figures).
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable

import numpy as np

from ..model.controllers import CONTROLLERS
from ..phases import Phases
from ..studies import checkpoint
from ..validation import DSUDEInputError
from .baselines import reference_gains
from .checks import engineer_report
from .config import TuneConfig
from .plots import plots
from .problem import Progress, build_tuner, emit, resolve, starts_for
from .result import TuneResult
from .robust import loop_record, robust_rounds

CHECKPOINT_EVERY = 10  # steps


def run(
    config: TuneConfig | None = None,
    airframe=None,
    *,
    gains=None,
    out: str | None = None,
    resume: bool = False,
    progress: Progress | None = None,
    stop: Callable[[], bool] | None = None,
) -> TuneResult:
    """The tune job on ``airframe`` (an ``Airframe``, an airframe file's path, or None: the paper's)
    with ``config`` (default ``TuneConfig.preset("paper")``), set against ``gains`` (the gains flown
    today, or a gains.json path: the report's baseline and the search's start).

    ``out``: the run folder (None: nothing is written); ``resume`` continues from its checkpoint
    and robust.json. ``progress`` receives an ``Event`` per step, airframe batch or search batch.
    ``stop`` is polled between steps: once it returns True the job keeps what was done (the
    gains so far, checkpointed), skips the checks, and returns with ``interrupted`` set."""
    config = TuneConfig.preset("paper") if config is None else config
    config = TuneConfig.from_dict(config) if isinstance(config, dict) else config
    stop = stop or (lambda: False)
    if out is not None:
        _check_writable(out)
    elif resume:
        raise DSUDEInputError("resume: needs the run folder (out) to continue from")
    clock = Phases()
    with clock("setup: references, tuner"):
        jb, refs, tuner, method, state = _setup(config, airframe, gains)
        cfg, t = jb.cfg, jb.cfg.tuning
    files = _RunFolder(out)
    state, history = files.start(state, method, resume)
    t_start = time.perf_counter() - (float(history[-1]["time_s"]) if history else 0.0)
    with clock("tuning"):
        state = _tune_loop(method, state, t, history, t_start, files, progress, stop)
    interrupted = stop()
    files.checkpoint(state, history)
    wall = time.perf_counter() - t_start
    g_best, loss_best = method.best(state)
    rounds, added = [], []
    if not interrupted and t.robust:
        with clock("robust loop"):
            g_best, rounds, added, interrupted = robust_rounds(
                cfg, jb, refs, g_best, out=out, resume=resume, progress=progress, stop=stop
            )
    files.gains(g_best)
    named = {**refs.named, "tuned": g_best}
    rep = engineer_report(cfg, jb, named, refs, check=not interrupted, progress=progress,
                          mc_out=files.path("mc_check"), adversarial=added, robust=loop_record(t, rounds),
                          clock=clock)  # fmt: skip
    rep.interrupted = interrupted
    rep.verified = rep.verified_block()
    files.gains(g_best, verified=rep.verified)
    rep.tuning_line = _tuning_line(t, state.step, tuner.K, wall, loss_best)
    if out is not None:
        with clock("plots"):
            rep.written = plots(out, jb.sc, history, named, rep, t.controller)
    rep.profile = clock.rows
    files.report(rep)
    return rep


def _setup(config: TuneConfig, airframe, gains):
    """The job resolved, its reference gains, the Tuner, its method and the method's first state."""
    jb = resolve(config, airframe)
    t = jb.cfg.tuning
    refs = reference_gains(jb, gains)
    rms_reference = refs.nominal[refs.nominal_reference] if CONTROLLERS[t.controller].has_55 else None
    tuner, method = build_tuner(jb.cfg, jb.sc, jb.pop, refs.cap, rms_reference=rms_reference)
    return jb, refs, tuner, method, method.init(starts_for(jb.cfg, tuner, refs.starts))


def _tuning_line(t, steps: int, members: int, wall: float, loss: float) -> str:
    return (
        f"tuning: {t.method}, {steps} steps, {members} airframe{'s' if members > 1 else ''} "
        f"(nominal{f' + {members - 1} of the population' if members > 1 else ''}), {wall:.1f} s, "
        f"best loss {loss:.4f}"
    )


def _tune_loop(method, state, t, history: list, t_start: float, files, progress: Progress | None, stop):
    """Steps until ``t.steps`` or ``stop()``, with the history and a checkpoint every
    ``CHECKPOINT_EVERY`` steps; returns the state. ``stop`` is polled between steps, so the
    checkpoint and the history always describe the same finished step."""
    desc = f"tuning ({t.method})"
    emit(progress, desc, state.step, t.steps, "step")
    while state.step < t.steps and not stop():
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
        emit(progress, desc, state.step, t.steps, "step", loss=float(loss_best))
        if state.step % CHECKPOINT_EVERY == 0 or state.step == t.steps:
            files.checkpoint(state, history)
    return state


class _RunFolder:
    """What the job writes to its run folder (nothing where there is none)."""

    def __init__(self, out: str | None):
        self.out = out

    def path(self, name: str) -> str | None:
        return None if self.out is None else os.path.join(self.out, name)

    def start(self, state, method, resume: bool):
        """The search's state and history: from the checkpoint with ``resume``; a new run's robust
        loop starts from its own gains."""
        history = []
        if self.out is None:
            return state, history
        ckpt, hist = self.path("checkpoint.npz"), self.path("history.csv")
        if not resume and os.path.exists(self.path("robust.json")):
            os.remove(self.path("robust.json"))
        if resume:
            if not os.path.exists(ckpt):
                raise DSUDEInputError(f"--resume: no checkpoint at {ckpt}")
            state = checkpoint.load(ckpt, state, method)
            if os.path.exists(hist):
                with open(hist) as f:
                    history = [dict(r) for r in csv.DictReader(f)][: state.step]
        return state, history

    def checkpoint(self, state, history: list[dict]) -> None:
        if self.out is None:
            return
        checkpoint.save(self.path("checkpoint.npz"), state)
        if history:
            with open(self.path("history.csv"), "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(history[0]))
                w.writeheader()
                w.writerows(history)

    def gains(self, g, verified: dict | None = None) -> None:
        if self.out is not None:
            g.save(self.path("gains.json"), **({} if verified is None else dict(verified=verified)))

    def report(self, rep: TuneResult) -> None:
        if self.out is None:
            return
        with open(self.path("report.txt"), "w") as f:
            f.write(rep.format() + "\n")
        with open(self.path("report.json"), "w") as f:
            json.dump(rep.to_json(), f, indent=1)


def _check_writable(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as e:
        raise DSUDEInputError(f"--out {out}: cannot write there ({e.strerror or e})") from None
