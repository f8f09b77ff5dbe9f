"""What the tune job found (``TuneResult``): the report's rows, the targets and what backs them,
as report.txt (``TuneResult.format``), report.json (``TuneResult.to_json``) and gains.json's
``verified`` block (``TuneResult.verified_block``)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .. import phases
from ..studies.worst import FAILED_SCORE

MC_TARGET = "0 failures in the Monte Carlo check"
SEARCH_TARGET = "no failure found by the worst-case search"
ADVERSARIAL_TARGET = "no failure on the robust loop's adversarial airframes"
FAILURE_TARGETS = (MC_TARGET, SEARCH_TARGET, ADVERSARIAL_TARGET)  # a failure found: the job warns


class Target(NamedTuple):
    """A target for the tuned gains: its name, whether it is met, and the numbers behind it."""

    name: str
    met: bool
    numbers: str


@dataclasses.dataclass
class TuneResult:
    """The tune job's result. Rows are per gain set (the references and "tuned"), as plain data:
    ``nominal`` (RMS, overshoot, peak after the switch [deg]), ``linear`` (slowest mode, least
    damping, linear delay margin), ``delay`` (simulated delay margin), ``lyapunov``, ``mc``
    (the Monte Carlo check), ``worst`` (the worst-case search's airframe, replayable); then the
    robust loop's rounds, the targets and the ``verified`` block gains.json carries."""

    airframe: str  # the airframe's description
    scenario: str
    notes: list  # what was not stable here and where the search started
    rms_window: list  # [s]
    switch_at: float  # [s]
    td: float  # the nominal dead time [s]
    J_nominal: list
    peak_after: float  # [s]
    check_seed: int
    peak_limit_deg: float  # a run whose peak exceeds it fails
    margin: float  # the closeness the worst airframe found is held to
    delay_factor: float  # the delay margin's target: this many nominal td
    damping_min: float
    baseline: str  # the row the fleet median and overshoot targets compare with
    nominal_reference: str  # the row the nominal RMS target compares with
    nominal: dict = dataclasses.field(default_factory=dict)
    linear: dict = dataclasses.field(default_factory=dict)
    delay: dict = dataclasses.field(default_factory=dict)
    lyapunov: dict = dataclasses.field(default_factory=dict)
    mc: dict | None = None
    mc_note: str | None = None  # why there is no Monte Carlo check
    worst: dict | None = None
    slowing: dict | None = None  # what slowing the tuned gains' failures would take (``checks.slowing_evidence``)
    adversarial_check: dict | None = None  # the robust loop's airframes again, with the tuned gains
    targets: list = dataclasses.field(default_factory=list)  # of Target
    robust: dict | None = None  # the robust loop's rounds
    verified: dict | None = None
    tuning_line: str = ""
    profile: list = dataclasses.field(default_factory=list)  # time by phase (``phases.Phases.rows``)
    # not in report.json
    gains: object = None  # the tuned gains
    interrupted: bool = False  # ``run``'s stop ended the job early: no checks after it
    written: list = dataclasses.field(default_factory=list)  # the figures written to the run folder

    @property
    def failures_found(self) -> list[str]:
        """The targets about failures that our own checks broke."""
        return [t.name for t in self.targets if not t.met and t.name in FAILURE_TARGETS]

    def to_json(self) -> dict:
        """report.json: the fields above the line, those not computed left out (plain data)."""
        skip = {"gains", "interrupted", "written"}
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}
        return _jsonable({k: v for k, v in out.items() if v is not None and (k != "targets" or v)})

    def check_targets(self, tuned: str = "tuned") -> list[Target]:
        """The targets for the tuned gains, each a ``Target``, against the report's
        references: ``self.baseline`` (fleet median RMS, overshoot) and ``self.nominal_reference``
        (nominal RMS); on the paper's airframe Table 1 and Table 3. A target about failures names
        the check that backs it (airframes, search, budget, seed)."""
        n, lin, dm, m = self.nominal, self.linear, self.delay, self.mc or {}
        b, nr, x = self.baseline, self.nominal_reference, tuned
        f = lambda a: "/".join(f"{v:.3g}" for v in a)  # noqa: E731
        rows = []
        if m:
            r = m[x]
            rows.append(
                (
                    MC_TARGET,
                    r["failures"] == 0,
                    f"{r['failures']} of {r['n']} fresh airframes (seed "
                    f"{self.check_seed}; Wilson 95% upper bound {100 * r['wilson95'][1]:.2f}%)",
                )
            )
            if r["rms_p50"] and b in m and m[b]["rms_p50"]:
                ok = all(a <= 0.5 * c for a, c in zip(r["rms_p50"], m[b]["rms_p50"]))
                rows.append((f"median RMS <= half of {b}'s", ok, f"{f(r['rms_p50'])} vs {f(m[b]['rms_p50'])}"))
        if x in (self.worst or {}):
            w = self.worst[x]
            peak = "diverged" if w["diverged"] else f"worst peak {max(w['peak_deg']):.2f} deg"
            found = f"{len(w['failures'])} failing airframes kept, " if w["failed"] else ""
            rows.append((SEARCH_TARGET, not w["failed"], f"{search_line(w, self.check_seed)}: {found}{peak}"))
            rows.append(self._margin_target(w))
        a = self.adversarial_check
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
            td, k, zmin = self.td, self.delay_factor, self.damping_min
            d = min(lin[x]["delay_margin_linear"], dm[x]["delay_margin_sim"])
            nums = f"{d * 1e3:.0f} ms vs {k * td * 1e3:.0f} ms"
            rows.append((f"delay margin >= {k:g} x td", d >= k * td - 1e-9, nums))
            rows.append((f"least damping ratio >= {zmin:g}", lin[x]["zeta"] >= zmin, f"{lin[x]['zeta']:.3f}"))
        return [Target(*r) for r in rows]

    def _margin_target(self, w: dict) -> tuple:
        """The target "worst airframe found within the margin": the report's search (``w``, its row)
        and the robust loop's confirming searches of the same gains (``confirming``), none past it."""
        mg, more = self.margin, confirming(self.robust, self.check_seed)
        sims = w["simulations"]["forward"] + w["simulations"]["gradient"] + sum(n for _, _, n in more)
        also = (
            "; the robust loop's confirming searches of these gains, seed "
            + ", ".join(f"{s}: {c:.3f}" for s, c, _ in more)
            + f"; {1 + len(more)} searches, {sims} simulations"
            if more
            else ""
        )
        return (
            f"worst airframe found within the margin (closeness <= {mg:g}, peak <= {mg * self.peak_limit_deg:g} deg)",
            max([w["score"], *(c for _, c, _ in more)]) <= mg,
            ("diverged" if w["diverged"] else f"closeness {w['score']:.3f} (seed {self.check_seed})") + also,
        )

    def verified_block(self, tuned: str = "tuned") -> dict:
        """What gains.json says the tuned gains were checked against: the Monte Carlo check (failures,
        Wilson 95 %), the worst airframe the search found (replayable: params and noise key) and its
        budget, the robust loop's adversarial airframes, and whether no failure was found."""
        out = dict(failures_found=any(not ok for name, ok, _ in self.targets if name in FAILURE_TARGETS))
        m = (self.mc or {}).get(tuned)
        if m:
            out["monte_carlo"] = dict(
                airframes=m["n"],
                failures=m["failures"],
                wilson95=m["wilson95"],
                seed=self.check_seed,
                dt=m["dt"],
                peak_limit_deg=self.peak_limit_deg,
            )
        w = (self.worst or {}).get(tuned)
        if w:
            out["worst_case"] = dict(
                search=search_line(w, self.check_seed),
                simulations=w["simulations"],
                stages=w["stages"],
                seed=self.check_seed,
                dt=w["dt"],
                failing_simulations=w["failing"],
                worst=dict(params=w["params"], noise_key=w["noise_key"], peak_deg=w["peak_deg"], failed=w["failed"]),
            )
        if self.adversarial_check:
            out["adversarial"] = self.adversarial_check
        out["targets"] = [dict(target=name, met=ok, numbers=nums) for name, ok, nums in self.targets]
        return out

    def format(self) -> str:
        """report.txt: the tables, the robust loop's rounds, the worst airframes and the targets."""
        w = max(10, *(len(k) for k in self.nominal))
        lines = [self.airframe, self.scenario]
        lines += [f"note: {x}" for x in self.notes]
        lines += self._nominal_lines(w)
        if self.mc:
            lines += self._mc_lines(w)
        elif self.mc_note:
            lines += ["", self.mc_note]
        if self.robust:
            lines += _robust_lines(self.robust, self.peak_limit_deg)
        if self.worst:
            lines += self._worst_lines(w)
        if self.targets:
            lines += ["", "targets for the tuned gains"]
            lines += [f"  [{'met' if ok else 'NOT MET'}] {name}: {nums}" for name, ok, nums in self.targets]
        lines += ["", self.tuning_line]
        if self.profile:
            lines.append(phases.line(self.profile))
        return "\n".join(lines)

    def _nominal_lines(self, w: int) -> list[str]:
        """The nominal runs' table and the linear loop's (slowest mode, damping, delay margins)."""
        lines = ["", "nominal run (no random inputs); angles in degrees"]
        window = "RMS {:g}-{:g} s (r, p, y)".format(*self.rms_window)
        lam = self.lyapunov or {}
        lines.append(
            f"{'gains':>{w}s} | {window:>23s} | {'overshoot (r, p, y)':>23s} | "
            f"{'peak after ' + format(self.switch_at, 'g') + ' s':>23s} | sim"
            + (" | exponent along the run [1/s]" if lam else "")
        )
        for k, r in self.nominal.items():
            ex = "" if not lam else " | " + ("failed" if lam.get(k) is None else f"{lam[k]:.3f}")
            lines.append(
                f"{k:>{w}s} | {_f3(r['rms'])} | {_f3(r['overshoot'])} | {_f3(r['peak_switch'])} | "
                f"{'ok' if r['ok'] else 'FAILED':>3s}{ex}"
            )
        if not self.linear:
            return lines
        lines += ["", f"delay-aware linear loop at td = {self.td * 1e3:g} ms, and delay margins"]
        lines.append(
            f"{'gains':>{w}s} | {'slowest mode [1/s]':>18s} | {'least zeta':>10s} | "
            f"{'margin linear':>13s} | {'margin sim':>10s}"
        )
        for k in self.nominal:
            r, d = self.linear[k], self.delay[k]
            lines.append(
                f"{k:>{w}s} | {r['slowest']:18.3f} | {r['zeta']:10.3f} | "
                f"{r['delay_margin_linear'] * 1e3:10.0f} ms | {d['delay_margin_sim'] * 1e3:7.0f} ms"
            )
        return lines

    def _mc_lines(self, w: int) -> list[str]:
        """The Monte Carlo check's table; a reference row that stopped early says of how many."""
        N = max(r["n"] for r in self.mc.values())
        short = min(r["n"] for r in self.mc.values())
        head = f"Monte Carlo check: {N} fresh airframes of the population (seed {self.check_seed})"
        if short < N:
            head += f"; a reference that fails one of the first {short} stops there"
        lines = ["", head]
        lines.append(
            f"{'gains':>{w}s} | {'dt':>6s} | {'failures [Wilson 95%]':>24s} | "
            f"{'median RMS (r, p, y)':>23s} | {'p95 RMS (r, p, y)':>23s}"
        )
        for k in (k for k in self.nominal if k in self.mc):
            r = self.mc[k]
            of = "" if r["n"] == N else f" of {r['n']}"
            fr = f"{r['failures']}{of} ({100 * r['failures'] / r['n']:.2f}% [{100 * r['wilson95'][0]:.2f}, "
            fr += f"{100 * r['wilson95'][1]:.2f}])"
            p50 = _f3(r["rms_p50"]) if r["rms_p50"] else "-"
            p95 = _f3(r["rms_p95"]) if r["rms_p95"] else "-"
            lines.append(f"{k:>{w}s} | {r['dt'] * 1e3:4.1f}ms | {fr:>24s} | {p50:>23s} | {p95:>23s}")
        return lines

    def _worst_lines(self, w: int) -> list[str]:
        """The report's worst-case table, and where the tuned gains' failures lie."""
        names = [k for k in self.nominal if k in self.worst]
        J0 = np.asarray(self.J_nominal)
        lines = [
            "",
            "worst airframe found (combined search in the population's support: corner screen, focused corners, "
            f"CMA-ES, gradient; seed {self.check_seed}; the tuned gains get the whole budget, the others stop at their "
            "first failure); angles in degrees",
        ]
        lines.append(
            f"{'gains':>{w}s} | {'peak after ' + format(self.peak_after, 'g') + ' s (r, p, y)':>23s} | "
            f"{'':6s} | {'td':>5s} | {'Ta':>5s} | {'J / nominal (r, p, y)':>21s} | simulations"
        )
        for k in names:
            r = self.worst[k]
            p = r["params"]
            peak = "diverged" if r["diverged"] else _f3(r["peak_deg"])
            td = f"{p['td'][0] * 1e3:3.0f}ms" if "td" in p else "-"
            Ta = f"{p['Ta'][0] * 1e3:3.0f}ms" if "Ta" in p else "-"
            J = " ".join(f"{v:6.3f}" for v in np.asarray(p["J"]) / J0) if "J" in p else "-"
            sims = r["simulations"]["forward"] + r["simulations"]["gradient"]
            lines.append(
                f"{k:>{w}s} | {peak:>23s} | {'FAILS' if r['failed'] else 'passes':6s} | {td:>5s} | {Ta:>5s} | "
                f"{J:>21s} | {sims}"
            )
        tuned = self.worst.get("tuned")
        if tuned and tuned["failed"]:
            lines += self._failure_lines(tuned)
        return lines

    def _failure_lines(self, tuned: dict) -> list[str]:
        """Where the tuned gains fail (the search's main effects), and what slowing would take."""
        lines = [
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
        if self.robust and not self.robust["rounds"][-1]["converged"]:
            last = self.robust["rounds"][-1]
            n = self.robust.get("clean_searches", 1)
            why = (
                f"before {n} searches in a row found nothing above its aim"
                if not last["added"]
                else "with airframes above its aim"
            )
            lines.append(f"  the robust loop ended at its cap of {self.robust['cap']} rounds {why}")
        ev = self.slowing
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


def _f3(a) -> str:
    return " ".join(f"{v:7.4f}" for v in a)


def search_line(w: dict, seed: int) -> str:
    """The worst-case search as the report names it: method, simulations by stage, seed."""
    sims = w["simulations"]["forward"] + w["simulations"]["gradient"]
    stages = " + ".join(f"{s['simulations']} {s['stage']}" for s in w["stages"])
    return f"combined search, {sims} simulations ({stages}), seed {seed}"


def confirming(robust: dict | None, check_seed: int) -> list[tuple[int, float, int]]:
    """The robust loop's last rounds that added no airframe: searches of the gains that came out
    of it, as (seed, closeness of the worst found, simulations); empty without the loop."""
    out = []
    for r in reversed((robust or {}).get("rounds", [])):
        if r["added"]:
            break
        sims = r["search"]["simulations"]
        out.append((check_seed + r["round"], r["worst"]["score"], sims["forward"] + sims["gradient"]))
    return out[::-1]


def _robust_lines(robust: dict, limit_deg: float) -> list[str]:
    """The robust loop's rounds as the report lists them."""
    a = robust["aim"]
    lines = [
        "",
        f"robust loop (each round: a combined search; the airframes above closeness {a:g}, a {a * limit_deg:g} deg "
        f"peak ({robust['margin'] - a:g} inside the report's margin), join the members, held to it by a hinge; "
        f"tuning steps; until {robust.get('clean_searches', 1)} searches in a row find none; "
        f"cap {robust['cap']} rounds)",
    ]
    for r in robust["rounds"]:
        w = r["worst"]
        peak = "diverged" if any(x is None for x in w["peak_deg"]) else f"{max(w['peak_deg']):.1f} deg"
        sims = r["search"]["simulations"]
        n = sims["forward"] + sims["gradient"]
        # a resumed robust.json may carry rows without timings
        took = f" ({r['seconds']:.0f} s)" if "seconds" in r else ""
        head = f"  round {r['round']}{took}: search ({n} simulations) worst {peak}"
        if not r["added"]:
            then = "done" if r["converged"] else "searched again with the next seed"
            lines.append(f"{head}, closeness {w['score']:.3f}: within the aim, {then}")
            continue
        c = lambda x: "diverged" if x >= FAILED_SCORE else f"{x:.3f}"  # noqa: E731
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


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if k != "roots"}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x
