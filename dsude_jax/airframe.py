"""Airframe files: a drone's nominal model, the uncertainty around it, its limits, sensors and manoeuvre.

A TOML file. One table is required, the controller's nominal model::

    [airframe]
    name = "my quad"              # optional
    J = [0.2, 0.17, 0.23]         # inertia (Jx, Jy, Jz) [kg m^2]
    Ta = 0.08                     # actuator time constant [s], one value or three
    td = 0.03                     # actuator dead time [s], on the dead-time grid (uncertainty.td.step)
    tau_d = [0.05, 0.02, 0.01]    # constant disturbance torque [N m]

Every other table is optional (``TABLES`` lists their keys, docs/airframes.md
explains each): ``[disturbance]`` a known sinusoidal torque and actuator bias,
``[limits]`` torque and slew limits, ``[sensors]`` noise levels and period,
``[reference]`` the manoeuvre (the paper's, steps, sinusoids or a CSV of angles)
and its timing, ``[uncertainty]`` the population of airframes around the
nominal one. A file holding ``[airframe]`` alone is a complete airframe.

Uncertainty is relative to the nominal unless the file says otherwise:
``{relative = [lo, hi]}`` multiplies the nominal value, ``{offset = [lo, hi]}``
adds to it, ``{absolute = [lo, hi]}`` is the range itself, ``false`` holds the
nominal value in every airframe. Torques have no natural relative scale (a
nominal of zero is common), so their default ranges are angular accelerations
times the airframe's J (``TORQUE_SCALE``): a heavier airframe meets larger
torques. The resolved ranges are the ``studies.uncertainty`` samplers, rounded
to 12 significant digits (0.6 x 50 ms is 30 ms, not 29.999999999999996 ms).

``load(path)`` reads and checks a file; ``paper()`` is the paper's airframe
(``PAPER``, the same as ``examples/airframes/paper.toml``); ``dumps`` writes
tables back as TOML (``tuning/identify.py``'s output).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import math
import os
import tomllib

import numpy as np

from .model.plant import Disturbance
from .model.references import DEG, PaperReference, Sinusoid, Step, Tabulated
from .sim.scenario import Scenario
from .studies import uncertainty as U
from .validation import DSUDEInputError

TORQUE_SCALE = U.TORQUE_SCALE  # the default torque ranges (rad/s^2 x J)

TABLES = {
    "airframe": {"name", "J", "Ta", "td", "tau_d"},
    "disturbance": {"amp", "freq", "phase", "d_a"},
    "limits": {"u_limit", "rate_limit"},
    "sensors": {"Theta_std_deg", "omega_std_deg_s", "period"},
    "reference": {
        "kind",
        "T",
        "rms_window",
        "peak_after",
        "switch_at",
        "value_deg",
        "t_step",
        "initial_deg",  # steps
        "amp_deg",
        "freq_hz",
        "phase_deg",
        "offset_deg",  # sinusoids
        "file",  # csv
    },
}
REFERENCE_KINDS = {
    "paper": set(),
    "steps": {"value_deg", "t_step", "initial_deg"},
    "sinusoids": {"amp_deg", "freq_hz", "phase_deg", "offset_deg"},
    "csv": {"file"},
}
# What each [uncertainty] key accepts, beside false (each sampler's ``FILE_KEYS``).
FORMS = {key: forms for cls in U.SAMPLERS.values() for key, (forms, _) in cls.FILE_KEYS.items()}
TABLES["uncertainty"] = set(FORMS)

PAPER = {
    "airframe": {"name": "paper", "J": [0.1025, 0.0859, 0.115], "Ta": 0.05, "td": 0.04, "tau_d": [0.05, 0.02, 0.01]},
    "sensors": {"Theta_std_deg": 0.1, "omega_std_deg_s": 0.5, "period": 0.005},
    "reference": {"kind": "paper", "T": 20.0, "rms_window": [14.0, 16.0], "peak_after": 5.0, "switch_at": 8.0},
    "uncertainty": {
        "J": {"relative": [0.8, 1.2]},
        "Ta": {"relative": [0.6, 1.4]},
        "td": {"offset": [-0.02, 0.02], "step": 0.005},
        "tau_d": {"absolute": [-0.1, 0.1]},
        "tau_d_amp": {"absolute": [0.0, 0.05]},
        "tau_d_freq": {"absolute": [0.1, 2.0]},
        "tau_band": {"absolute": [0.0, 0.03], "tc": 0.1},
        "d_a": {"absolute": [-0.02, 0.02]},
        "u_limit": {"absolute": [2.0, 4.0]},
        "rate_limit": {"absolute": [50.0, 200.0]},
        "initial": {"Theta_deg": 5.0, "omega_deg_s": 10.0},
    },
}


@dataclasses.dataclass(frozen=True)
class Airframe:
    """An airframe, read and checked.

    scenario: the nominal airframe, plant equal to the controller's nominal
    model, no random inputs, its manoeuvre and timing (dt is the Scenario's
    default; the jobs set theirs). population: the airframes around it.
    sensor_period: the sensors' sample period [s] (Monte Carlo runs redraw
    the noise at it). switch_at: the time after which the report's "peak
    after the switch" and the tuner's oscillation check look [s]. tables: the
    file's tables with every default filled in.
    """

    name: str
    source: str
    scenario: Scenario
    population: U.Population
    sensor_period: float
    switch_at: float
    tables: dict

    def is_paper(self) -> bool:
        """Whether this is the paper's airframe (nominal model, manoeuvre and population)."""
        p = paper()
        return self.scenario == p.scenario and self.population == p.population

    def describe(self) -> str:
        """One line: name, source and the nominal model."""
        sc = self.scenario
        return (
            f"airframe: {self.name} ({self.source}), J = {_fmt(sc.J)} kg m^2, Ta = {_fmt(sc.Ta)} s, "
            f"td = {_fmt(sc.td)} s, tau_d = {_fmt(sc.tau_d.const)} N m"
        )


def _fmt(v) -> str:
    a = np.atleast_1d(np.asarray(v, np.float64))
    return f"{a[0]:g}" if np.all(a == a[0]) else "(" + ", ".join(f"{x:g}" for x in a) + ")"


def paper(overrides: dict | None = None, overrides_from: str = "overrides") -> Airframe:
    """The paper's airframe (Section 4 and the default Monte Carlo population)."""
    return from_tables(PAPER, "built-in paper airframe", overrides=overrides, overrides_from=overrides_from)


def load(path: str | os.PathLike, overrides: dict | None = None, overrides_from: str = "overrides") -> Airframe:
    """Read an airframe file; ``overrides`` (J, Ta, td, tau_d: a (3,) constant or a table of
    const, amp, freq, phase) replace its nominal model first, so that relative uncertainty
    follows them; their errors name ``overrides_from``. Errors name the file and the key."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            tables = tomllib.load(f)
    except OSError as e:
        raise DSUDEInputError(f"--airframe {path}: cannot read ({e.strerror or e})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise DSUDEInputError(f"--airframe {path}: not TOML ({e})") from None
    return from_tables(tables, path, os.path.dirname(os.path.abspath(path)), overrides, overrides_from)


# [scenario] keys of a job's configuration that change the airframe's nominal model (and the
# uncertainty relative to it); the others are simulation settings.
OVERRIDE_KEYS = ("J", "Ta", "td", "tau_d")


def from_config(scenario: dict, path: str | os.PathLike | None = None) -> Airframe:
    """The airframe file (the paper's without one) with a configuration's [scenario] keys J, Ta,
    td, tau_d over its nominal model."""
    over = {k: scenario[k] for k in OVERRIDE_KEYS if k in scenario}
    return load(path, over, "[scenario]") if path else paper(over, "[scenario]")


def from_tables(
    tables: dict,
    source: str,
    base_dir: str | None = None,
    overrides: dict | None = None,
    overrides_from: str = "overrides",
) -> Airframe:
    """An Airframe from parsed TOML tables (see the module docstring and ``load``)."""
    t = copy.deepcopy(tables)
    where = source
    _check_tables(t, where)
    for table, values in _overrides(overrides or {}, overrides_from).items():
        t.setdefault(table, {}).update(values)
    nominal = _nominal(t, where)
    ref, timing = _reference(t.get("reference", {}), where, base_dir)
    sensors = _sensors(t.get("sensors", {}), where)
    sc = Scenario(reference=ref, **nominal, **timing)
    pop, unc = _population(t.get("uncertainty", {}), nominal, sensors, where)
    pop.check(sc)
    filled = {
        "airframe": dict(t["airframe"]),
        "sensors": sensors,
        "reference": {**t.get("reference", {"kind": "paper"}), **{k: _plain(v) for k, v in timing.items()}},
        "uncertainty": unc,
    }
    for name in ("disturbance", "limits"):
        if name in t:
            filled[name] = t[name]
    switch_at = _number(where, "reference.switch_at", t.get("reference", {}).get("switch_at", 0.4 * sc.T), 0.0)
    if switch_at >= sc.T:
        raise DSUDEInputError(f"{where}: reference.switch_at: allowed range [0, T = {sc.T:g}), got {switch_at!r}")
    filled["reference"]["switch_at"] = switch_at
    name = str(t["airframe"].get("name", os.path.splitext(os.path.basename(where))[0]))
    return Airframe(name, source, sc, pop, sensors["period"], switch_at, filled)


# The override keys and, per key, (lowest value, inclusive, one number allowed).
_OVERRIDE_AXES = {"J": (0.0, False, False), "Ta": (0.0, False, True), "td": (0.0, True, True)}
_TAU_D_PARTS = {"const": (-math.inf, True, False), "amp": (0.0, True, True), "freq": (0.0, True, True)}


def _overrides(over: dict, where: str) -> dict:
    """J, Ta, td, tau_d checked (errors name ``where``) and sorted into the tables they change."""
    out: dict = {"airframe": {}}
    for k, v in over.items():
        v = list(v) if isinstance(v, tuple) else v
        if k in _OVERRIDE_AXES:
            low, inclusive, one_ok = _OVERRIDE_AXES[k]
            if k == "td":
                _number(where, k, v, low, inclusive)
            else:
                _axes(where, k, v, low, inclusive, one_ok=one_ok)
            out["airframe"][k] = v
        elif k == "tau_d":
            parts = v if isinstance(v, dict) else {"const": v}
            bad = set(parts) - {"const", "amp", "freq", "phase"}
            if bad:
                raise DSUDEInputError(f"{where}: tau_d: unknown part(s) {sorted(bad)}; allowed const, amp, freq, phase")
            for part, x in parts.items():
                x = list(x) if isinstance(x, tuple) else x
                low, inclusive, one_ok = _TAU_D_PARTS.get(part, (-math.inf, True, True))
                _axes(where, f"tau_d.{part}", x, low, inclusive, one_ok=one_ok)
                if part == "const":
                    out["airframe"]["tau_d"] = x
                else:
                    out.setdefault("disturbance", {})[part] = x
        else:
            raise DSUDEInputError(f"{where}: {k}: not a key of the nominal model (J, Ta, td, tau_d)")
    return out


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


# ---------------------------------------------------------------- reading the tables


def _check_tables(t: dict, where: str) -> None:
    for name, value in t.items():
        if name not in TABLES:
            raise DSUDEInputError(f"{where}: unknown table [{name}]; allowed {sorted(TABLES)}")
        if not isinstance(value, dict):
            raise DSUDEInputError(f"{where}: [{name}] must be a table")
        bad = set(value) - TABLES[name]
        if bad:
            raise DSUDEInputError(f"{where}: [{name}] unknown key(s) {sorted(bad)}; allowed {sorted(TABLES[name])}")
    if "airframe" not in t:
        raise DSUDEInputError(f"{where}: missing table [airframe] (J, Ta, td, tau_d: the nominal model)")
    missing = [k for k in ("J", "Ta", "td", "tau_d") if k not in t["airframe"]]
    if missing:
        raise DSUDEInputError(f"{where}: [airframe] missing key(s) {missing}; it needs J, Ta, td and tau_d")


def _number(where: str, key: str, v, low: float = -math.inf, low_inclusive: bool = True, inf_ok: bool = False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
        raise DSUDEInputError(f"{where}: {key}: expected a number, got {v!r}")
    v = float(v)
    ok = (v >= low if low_inclusive else v > low) and (math.isfinite(v) or (inf_ok and v == math.inf))
    if not ok:
        bound = f"{'>=' if low_inclusive else '>'} {low:g}" + (" (or inf)" if inf_ok else "")
        raise DSUDEInputError(f"{where}: {key}: must be a finite number {bound}, got {v!r}")
    return v


def _axes(where: str, key: str, v, low=-math.inf, low_inclusive=True, inf_ok=False, one_ok=True):
    """A per-axis value: one number (if one_ok) or three; returned as a float or a 3-tuple."""
    if isinstance(v, list):
        if len(v) != 3:
            raise DSUDEInputError(f"{where}: {key}: expected {'one number or ' if one_ok else ''}3 numbers, got {v!r}")
        return tuple(_number(where, key, x, low, low_inclusive, inf_ok) for x in v)
    if not one_ok:
        raise DSUDEInputError(f"{where}: {key}: expected 3 numbers (roll, pitch, yaw), got {v!r}")
    return _number(where, key, v, low, low_inclusive, inf_ok)


def _nominal(t: dict, where: str) -> dict:
    a, d, lim = t["airframe"], t.get("disturbance", {}), t.get("limits", {})
    nominal = dict(
        J=_axes(where, "airframe.J", a["J"], 0.0, False, one_ok=False),
        Ta=_axes(where, "airframe.Ta", a["Ta"], 0.0, False),
        td=_number(where, "airframe.td", a["td"], 0.0),
        tau_d=Disturbance(
            const=_axes(where, "airframe.tau_d", a["tau_d"], one_ok=False),
            amp=_axes(where, "disturbance.amp", d.get("amp", 0.0), 0.0),
            freq=_axes(where, "disturbance.freq", d.get("freq", 0.0), 0.0),
            phase=_axes(where, "disturbance.phase", d.get("phase", 0.0)),
        ),
        d_a=_axes(where, "disturbance.d_a", d.get("d_a", 0.0)),
        u_limit=_axes(where, "limits.u_limit", lim.get("u_limit", math.inf), 0.0, False, inf_ok=True),
        rate_limit=_axes(where, "limits.rate_limit", lim.get("rate_limit", math.inf), 0.0, False, inf_ok=True),
    )
    if np.any(np.asarray(nominal["tau_d"].amp) > 0) and not np.all(np.asarray(nominal["tau_d"].freq) > 0):
        raise DSUDEInputError(f"{where}: disturbance.freq: must be > 0 [Hz] on every axis with an amplitude")
    return nominal


def _sensors(s: dict, where: str) -> dict:
    out = dict(
        Theta_std_deg=_number(where, "sensors.Theta_std_deg", s.get("Theta_std_deg", 0.1), 0.0),
        omega_std_deg_s=_number(where, "sensors.omega_std_deg_s", s.get("omega_std_deg_s", 0.5), 0.0),
        period=_number(where, "sensors.period", s.get("period", 0.005), 0.0, False),
    )
    if out["period"] > 0.1:
        raise DSUDEInputError(f"{where}: sensors.period: allowed range (0, 0.1] s, got {out['period']!r}")
    return out


def _reference(r: dict, where: str, base_dir: str | None):
    """The reference and the timing fields of the Scenario (T, rms_window, peak_after)."""
    kind = r.get("kind", "paper")
    if kind not in REFERENCE_KINDS:
        raise DSUDEInputError(f"{where}: reference.kind: unknown {kind!r}; choose one of {sorted(REFERENCE_KINDS)}")
    others = set().union(*REFERENCE_KINDS.values()) - REFERENCE_KINDS[kind]
    stray = sorted(set(r) & others)
    if stray:
        raise DSUDEInputError(f"{where}: reference: key(s) {stray} do not belong to kind = {kind!r}")
    deg = lambda key, default: np.asarray(_axes(where, f"reference.{key}", r.get(key, default)), np.float64) * DEG  # noqa: E731
    T_default = 20.0
    if kind == "paper":
        ref = PaperReference()
    elif kind == "steps":
        if "value_deg" not in r or "t_step" not in r:
            raise DSUDEInputError(f"{where}: reference: kind = 'steps' needs value_deg and t_step")
        t_step = np.asarray(_axes(where, "reference.t_step", r["t_step"], 0.0), np.float64)
        ref = Step(value=_tuple(deg("value_deg", 0.0)), t_step=_tuple(t_step), initial=_tuple(deg("initial_deg", 0.0)))
    elif kind == "sinusoids":
        if "amp_deg" not in r or "freq_hz" not in r:
            raise DSUDEInputError(f"{where}: reference: kind = 'sinusoids' needs amp_deg and freq_hz")
        freq = np.asarray(_axes(where, "reference.freq_hz", r["freq_hz"], 0.0), np.float64)
        ref = Sinusoid(
            amp=_tuple(deg("amp_deg", 0.0)),
            freq=_tuple(freq),
            phase=_tuple(deg("phase_deg", 0.0)),
            offset=_tuple(deg("offset_deg", 0.0)),
        )
    else:
        if not isinstance(r.get("file"), str):
            raise DSUDEInputError(f"{where}: reference: kind = 'csv' needs file = \"PATH\" (t, phi_d, theta_d, psi_d)")
        ref = _csv_reference(os.path.join(base_dir or ".", r["file"]), where)
        T_default = ref.t_end
    T = _number(where, "reference.T", r.get("T", T_default), 0.0, False)
    window = r.get("rms_window", [0.7 * T, 0.8 * T])
    if not (isinstance(window, list) and len(window) == 2):
        raise DSUDEInputError(f"{where}: reference.rms_window: expected [t0, t1] [s], got {window!r}")
    window = tuple(_number(where, "reference.rms_window", x, 0.0) for x in window)
    if not window[0] < window[1] <= T:
        raise DSUDEInputError(f"{where}: reference.rms_window: need 0 <= t0 < t1 <= T = {T:g}, got {list(window)}")
    peak_after = _number(where, "reference.peak_after", r.get("peak_after", 0.25 * T), 0.0)
    if peak_after >= T:
        raise DSUDEInputError(f"{where}: reference.peak_after: allowed range [0, T = {T:g}), got {peak_after!r}")
    if kind == "csv" and ref.t_end < T - 1e-9:
        raise DSUDEInputError(f"{where}: reference.file covers 0..{ref.t_end:g} s; the manoeuvre needs T = {T:g} s")
    return ref, dict(T=T, rms_window=window, peak_after=peak_after)


def _tuple(a: np.ndarray):
    a = np.broadcast_to(a, (3,))
    return float(a[0]) if np.all(a == a[0]) else tuple(float(x) for x in a)


def _csv_reference(path: str, where: str) -> Tabulated:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise DSUDEInputError(f"{where}: reference.file {path}: cannot read ({e.strerror or e})") from None
    need = ["t", "phi_d", "theta_d", "psi_d"]
    header = [h.strip() for h in rows[0]] if rows else []
    missing = [c for c in need if c not in header]
    if missing:
        raise DSUDEInputError(
            f"{path}: missing column(s) {missing}; the header must name t, phi_d, theta_d, psi_d [s, rad]"
        )
    try:
        data = np.array([[float(row[header.index(c)]) for c in need] for row in rows[1:] if row], np.float64)
    except (ValueError, IndexError):
        raise DSUDEInputError(f"{path}: every row needs numbers in t, phi_d, theta_d, psi_d") from None
    if data.shape[0] < 4 or not np.all(np.isfinite(data)):
        raise DSUDEInputError(f"{path}: need at least 4 rows of finite numbers, got {data.shape[0]}")
    if not np.all(np.diff(data[:, 0]) > 0) or abs(data[0, 0]) > 1e-9:
        raise DSUDEInputError(f"{path}: column t must start at 0 and increase strictly")
    if np.abs(data[:, 1:]).max() > math.pi:
        raise DSUDEInputError(f"{path}: reference angles beyond pi rad; the columns are radians, not degrees")
    return Tabulated.from_samples(data[:, 0], data[:, 1:])


# ---------------------------------------------------------------- the population


def _r12(x):
    """Rounded to 12 significant digits (elementwise for tuples): 0.6 x 0.05 is 0.03."""
    if isinstance(x, tuple):
        return tuple(_r12(v) for v in x)
    return float(f"{x:.12g}")


def _scaled(J: tuple, a: float):
    return _r12(tuple(a * j for j in J))


def _range(where: str, key: str, spec: dict, form: str, per_axis: bool = True):
    v = spec[form]
    if not (isinstance(v, list) and len(v) == 2):
        raise DSUDEInputError(f"{where}: uncertainty.{key}.{form}: expected [low, high], got {v!r}")
    lo, hi = (_axes(where, f"uncertainty.{key}.{form}", x, one_ok=per_axis) if per_axis else
              _number(where, f"uncertainty.{key}.{form}", x) for x in v)  # fmt: skip
    if np.any(np.asarray(lo) > np.asarray(hi)):
        raise DSUDEInputError(f"{where}: uncertainty.{key}.{form}: need low <= high, got {v!r}")
    return lo, hi


def _times(a, b):
    """Elementwise product of per-axis values (float or 3-tuple), rounded."""
    if isinstance(a, tuple) or isinstance(b, tuple):
        aa, bb = np.broadcast_to(a, (3,)), np.broadcast_to(b, (3,))
        return _r12(tuple(float(x * y) for x, y in zip(aa, bb)))
    return _r12(a * b)


def _plus(a, b):
    if isinstance(a, tuple) or isinstance(b, tuple):
        aa, bb = np.broadcast_to(a, (3,)), np.broadcast_to(b, (3,))
        return _r12(tuple(float(x + y) for x, y in zip(aa, bb)))
    return _r12(a + b)


def _spec(u: dict, key: str, default, where: str):
    """The [uncertainty] entry of key (a dict of one form, or False), checked, default filled in."""
    v = u.get(key, default)
    if v is False or v is None:
        return False
    if v is True:
        v = default
    if not isinstance(v, dict):
        raise DSUDEInputError(
            f"{where}: uncertainty.{key}: expected a table ({', '.join(sorted(FORMS[key]))}) or false"
        )
    bad = set(v) - FORMS[key]
    if bad:
        raise DSUDEInputError(f"{where}: uncertainty.{key}: unknown {sorted(bad)}; allowed {sorted(FORMS[key])}")
    ranges = [f for f in ("relative", "absolute", "offset") if f in v]
    if len(ranges) > 1:
        raise DSUDEInputError(f"{where}: uncertainty.{key}: give one of {ranges}, not several")
    return v


def _pm(x: tuple) -> list:
    return [[-v for v in x], list(x)]


class _Uncertainty:
    """An airframe file's [uncertainty] as each sampler reads it (``uncertainty.Sampler.from_file``):
    the entries with their defaults (``Sampler.FILE_KEYS``) filled in, the nominal model, the
    sensors, and checked reads whose errors name the file and the key."""

    def __init__(self, u: dict, nom: dict, sensors: dict, where: str):
        self.nominal, self.sensors, self.where = nom, sensors, where
        self.has_sine = bool(np.any(np.asarray(nom["tau_d"].amp) > 0))
        self.specs = {
            key: _spec(u, key, default(self), where)
            for cls in U.SAMPLERS.values()
            for key, (_, default) in cls.FILE_KEYS.items()
        }

    def spec(self, key: str):
        return self.specs[key]

    def error(self, key: str, message: str) -> DSUDEInputError:
        return DSUDEInputError(f"{self.where}: uncertainty.{key}: {message}")

    def range(self, key: str, per_axis: bool = True, spec: dict | None = None):
        """(form, low, high) of an entry's range, in the one form it gives (relative, absolute, offset)."""
        spec = self.specs[key] if spec is None else spec
        form = next(f for f in ("relative", "absolute", "offset") if f in spec)
        return (form, *_range(self.where, key, spec, form, per_axis))

    def number(self, key: str, v, low: float = -math.inf, low_inclusive: bool = True) -> float:
        return _number(self.where, f"uncertainty.{key}", v, low, low_inclusive)

    def scaled(self, a: float):
        """``a`` [rad/s^2] times the nominal J per axis [N m]."""
        return _scaled(self.nominal["J"], a)

    def centred(self, cls, key: str, nominal):
        return _centred(cls, self.where, key, self.specs[key], nominal)

    def limits(self, cls, key: str):
        """TorqueLimit or RateLimit from a relative (to ``limits.<key>``) or absolute range; None: off."""
        if not self.specs[key]:
            return None
        form, lo, hi = self.range(key)
        if form == "relative":
            if not self.finite(self.nominal[key]):
                raise self.error(key, f"relative to limits.{key} = inf; give absolute")
            lo, hi = _times(self.nominal[key], lo), _times(self.nominal[key], hi)
        if np.any(np.asarray(lo) <= 0):
            raise self.error(key, f"limits must be > 0, got low {lo}")
        return cls(low=lo, high=hi)

    r12 = staticmethod(_r12)
    times = staticmethod(_times)
    pm = staticmethod(_pm)
    finite = staticmethod(lambda v: bool(np.all(np.isfinite(np.asarray(v)))))


def _population(u: dict, nom: dict, sensors: dict, where: str) -> tuple[U.Population, dict]:
    """The samplers of an [uncertainty] table (each ``SAMPLERS`` class reads its entries), in
    ``uncertainty.SAMPLERS`` order, and the table with its defaults filled in."""
    f = _Uncertainty(u, nom, sensors, where)
    comps = [c for cls in U.SAMPLERS.values() if (c := cls.from_file(f)) is not None]
    filled = {k: v for k, v in f.specs.items() if v is not False}
    filled.update({k: False for k, v in f.specs.items() if v is False})
    return U.Population(tuple(comps)), filled


def _centred(cls, where: str, key: str, s: dict, nominal):
    """ConstantTorque / ActuatorBias from an offset (about the nominal) or absolute range."""
    lo, hi = _range(where, key, s, "offset" if "offset" in s else "absolute")
    center, magnitude = _times(_plus(lo, hi), 0.5), _times(_plus(hi, _neg(lo)), 0.5)
    if "offset" in s:
        center = _plus(center, nominal)
    if _is_zero(center):
        center = 0.0
    return cls(magnitude=magnitude, center=center)


def _neg(v):
    return tuple(-x for x in v) if isinstance(v, tuple) else -v


def _is_zero(v) -> bool:
    return not np.any(np.asarray(v, np.float64))


# ---------------------------------------------------------------- writing


def dumps(tables: dict, comments: dict | None = None) -> str:
    """Tables of numbers, strings, booleans, lists and inline tables as TOML; ``comments`` maps
    a table name (or "table.key") to a comment line written above it."""
    comments = comments or {}
    out = []
    for name, body in tables.items():
        if name in comments:
            out += [f"# {line}" for line in comments[name].splitlines()]
        out.append(f"[{name}]")
        for k, v in body.items():
            c = comments.get(f"{name}.{k}")
            out.append(f"{k} = {_value(v)}" + (f"  # {c}" if c else ""))
        out.append("")
    return "\n".join(out)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return "inf" if v == math.inf else ("-inf" if v == -math.inf else repr(float(f"{v:.6g}")))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


__all__ = ["Airframe", "PAPER", "TABLES", "TORQUE_SCALE", "dumps", "from_tables", "load", "paper"]
