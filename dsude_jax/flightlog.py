"""Flight logs for identification: a CSV with a header row, a PX4 ULog or an ArduPilot DataFlash log.

CSV columns (a header row; any order; other columns are ignored)::

    t                      time [s], strictly increasing
    phi, theta, psi        Euler angles (Z-Y-X, eq. (1)) [rad]
    p, q, r                body rates [rad/s]                    optional
    u_phi, u_theta, u_psi  commanded torques [N m]
    phi_d, theta_d, psi_d  the reference the loop flew [rad]     optional

A ULog (``.ulg``, PX4; read with ``pyulog``) gives the angles from ``vehicle_attitude``
(quaternion), the rates from ``vehicle_angular_velocity`` or, where an older PX4 has
none, from ``vehicle_attitude``'s ``rollspeed``, ``pitchspeed``, ``yawspeed`` or the gyro
in ``sensor_combined``, and the commands from ``vehicle_torque_setpoint`` or
``actuator_controls_0``, each on its ``timestamp_sample`` where the topic has one. A
DataFlash log (``.bin``, ArduPilot; read with ``pymavlink``) gives the angles from ATT
(Roll, Pitch, Yaw [deg]), the rates and commands from RATE (R, P, Y [deg/s]; ROut,
POut, YOut). Those commands are normalised (-1..1), not N m: ``FlightLog.normalised``
is True and the identification fits a torque scale per axis in place of J (see
``studies.identify``). Both are cut to their longest airborne part: the land detector
or ArduPilot's flight events where the log has them, else the thrust above
``THRUST_AIRBORNE``.

``read(path)`` checks what the identification relies on and raises
``DSUDEInputError`` with one line naming the file and the problem: a missing
column or topic, a non-finite value, time not increasing, a vehicle that never
flew, commands that never move, a log too short to fit, or torques that look like
mN m (or kN m) rather than N m. A log that drops out (a gap of more than
``DROPOUT_PERIODS`` of a signal's periods and ``DROPOUT_MIN``) is cut to its longest
part without one, or refused with the times it drops out where no part is long
enough; ``FlightLog.notes`` says what was cut, and where the rates came from.
"""

from __future__ import annotations

import csv
import math
import os
from typing import NamedTuple

import numpy as np

from .model.plant import THETA_LIMIT
from .validation import DSUDEInputError

ANGLES = ("phi", "theta", "psi")
RATES = ("p", "q", "r")
COMMANDS = ("u_phi", "u_theta", "u_psi")
REFERENCE = ("phi_d", "theta_d", "psi_d")
MIN_DURATION = 2.0  # [s] the shortest log worth a fit: a few actuator and dead-time lengths
MIN_SAMPLES = 50
# Torque commands of a small to large multirotor lie within about 1e-3 .. 20 N m. A log whose
# largest |u| is below TORQUE_LOW looks like a different unit (kN m) and one above TORQUE_HIGH
# like mN m or N mm: the factor 1000 the identification would otherwise put into J.
TORQUE_LOW = 1e-4  # [N m]
TORQUE_HIGH = 50.0  # [N m]
# Normalised thrust (0..1) above which a multirotor is taken as airborne where the log has no
# land detector or flight events: above the idle spin of armed motors (ArduPilot's MOT_SPIN_ARM
# 0.1, MOT_SPIN_MIN 0.15 by default), below the hover thrust of any airframe that flies.
THRUST_AIRBORNE = 0.2
# A gap in a signal of more than DROPOUT_PERIODS of its median period and more than DROPOUT_MIN
# is a dropout: the logger lost data there (a busy SD card), and a fit across it would invent it.
DROPOUT_PERIODS = 5.0
DROPOUT_MIN = 0.05  # [s]


class FlightLog(NamedTuple):
    """One logged flight, each signal on its own time base (ULog topics have their own rates)."""

    source: str
    t: np.ndarray  # (n,) [s] attitude times
    Theta: np.ndarray  # (n, 3) [rad]
    t_omega: np.ndarray | None  # (m,) [s]
    omega: np.ndarray | None  # (m, 3) [rad/s]
    t_u: np.ndarray  # (k,) [s] command times
    u: np.ndarray  # (k, 3) [N m], or normalised (-1..1) where ``normalised``
    Theta_d: np.ndarray | None  # (n, 3) [rad] on ``t``
    normalised: bool
    notes: tuple = ()  # what the reader chose or cut (the rates' source, dropouts), in words

    @property
    def span(self) -> tuple[float, float]:
        """The interval every logged signal covers."""
        ts = [self.t, self.t_u] + ([self.t_omega] if self.t_omega is not None else [])
        return max(float(x[0]) for x in ts), min(float(x[-1]) for x in ts)

    def window(self, t0: float | None, t1: float | None) -> FlightLog:
        """The log cut to [t0, t1] (each signal on its own time base)."""
        a, b = self.span
        a, b = a if t0 is None else max(a, t0), b if t1 is None else min(b, t1)

        def cut(t, *xs):
            i = (t >= a) & (t <= b)
            return (t[i],) + tuple(None if x is None else x[i] for x in xs)

        t, Th, Thd = cut(self.t, self.Theta, self.Theta_d)
        tw, w = (None, None) if self.t_omega is None else cut(self.t_omega, self.omega)
        tu, u = cut(self.t_u, self.u)
        log = self._replace(t=t, Theta=Th, Theta_d=Thd, t_omega=tw, omega=w, t_u=tu, u=u)
        check(log)
        return log


def read(path: str | os.PathLike, topic: str | None = None, t0: float | None = None, t1: float | None = None):
    """A CSV, a ULog (``.ulg``) or a DataFlash log (``.bin``), cut to [t0, t1] and to its
    longest part without a dropout; ``topic`` picks the ULog command topic."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DSUDEInputError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    if topic is not None and ext != ".ulg":
        raise DSUDEInputError(f"--topic {topic}: picks a ULog (.ulg) topic; {path} is not a ULog")
    log = {".ulg": lambda: read_ulog(path, topic), ".bin": lambda: read_dataflash(path)}.get(
        ext, lambda: read_csv(path)
    )()
    check(log)
    if t0 is not None or t1 is not None:
        log = log.window(t0, t1)
    return without_dropouts(log)


def dropouts(log: FlightLog) -> list[tuple[float, float, str]]:
    """The log's dropouts within its span, in time order, overlapping gaps of its signals as one:
    (last sample before, first after [s], the signals that drop out)."""
    a, b = log.span
    gaps = []
    for name, t in (("attitude", log.t), ("rates", log.t_omega), ("commands", log.t_u)):
        if t is None:
            continue
        d = np.diff(t)
        for i in np.flatnonzero(d > max(DROPOUT_PERIODS * float(np.median(d)), DROPOUT_MIN)):
            if t[i + 1] > a and t[i] < b:
                gaps.append((float(t[i]), float(t[i + 1]), name))
    merged = []
    for g0, g1, name in sorted(gaps):
        if merged and g0 <= merged[-1][1]:
            m0, m1, names = merged[-1]
            merged[-1] = (m0, max(m1, g1), names if name in names.split(", ") else f"{names}, {name}")
        else:
            merged.append((g0, g1, name))
    return merged


def without_dropouts(log: FlightLog) -> FlightLog:
    """The log's longest part between dropouts (``dropouts``), with a note that says so; the
    log unchanged where it has none; refused where no part is long enough to fit."""
    gaps = dropouts(log)
    if not gaps:
        return log
    a, b = log.span
    parts, start = [], a
    for g0, g1, _ in gaps:
        if g0 > start:
            parts.append((start, g0))
        start = max(start, g1)
    parts.append((start, b))
    best = max(parts, key=lambda p: p[1] - p[0])
    where = ", ".join(f"{g0:.2f}-{g1:.2f} s ({n})" for g0, g1, n in gaps[:4])
    where += f" and {len(gaps) - 4} more" if len(gaps) > 4 else ""
    if best[1] - best[0] < MIN_DURATION:
        raise DSUDEInputError(
            f"{log.source}: the log drops out {len(gaps)} time(s), at {where}; its longest part without a "
            f"dropout is {best[1] - best[0]:.3g} s, and a fit needs at least {MIN_DURATION:g} s"
        )
    note = f"the log drops out at {where}: fitted {best[0]:.2f}-{best[1]:.2f} s, its longest part without a dropout"
    return log.window(*best)._replace(notes=log.notes + (note,))


def read_csv(path: str) -> FlightLog:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise DSUDEInputError(f"{path}: cannot read as a CSV file ({e})") from None
    if not rows:
        raise DSUDEInputError(f"{path}: empty file")
    head = [h.strip() for h in rows[0]]
    need = ("t",) + ANGLES + COMMANDS
    missing = [c for c in need if c not in head]
    if missing:
        raise DSUDEInputError(
            f"{path}: missing column(s) {', '.join(missing)}; a log needs t, phi, theta, psi, u_phi, u_theta, u_psi "
            "(optional p, q, r and phi_d, theta_d, psi_d)"
        )
    body = rows[1:]
    col = {h: i for i, h in enumerate(head)}

    def column(name):
        out = np.empty(len(body))
        for j, r in enumerate(body):
            try:
                out[j] = float(r[col[name]])
            except (ValueError, IndexError):
                raise DSUDEInputError(f"{path}: row {j + 2}, column {name}: not a number") from None
        if not np.all(np.isfinite(out)):
            j = int(np.argmax(~np.isfinite(out)))
            raise DSUDEInputError(f"{path}: row {j + 2}, column {name}: {body[j][col[name]]!r} is not finite")
        return out

    def block(names):
        return np.stack([column(c) for c in names], 1) if all(c in col for c in names) else None

    for group in (RATES, REFERENCE):
        present = [c for c in group if c in col]
        if present and len(present) < 3:
            raise DSUDEInputError(f"{path}: columns {', '.join(group)} go together; found only {', '.join(present)}")
    t = column("t")
    w = block(RATES)
    return FlightLog(path, t, block(ANGLES), None if w is None else t, w, t, block(COMMANDS), block(REFERENCE), False)


def read_ulog(path: str, topic: str | None = None) -> FlightLog:
    try:
        from pyulog import ULog
    except ImportError:  # pragma: no cover - a dependency
        raise DSUDEInputError(f"{path}: reading a ULog needs pyulog (pip install pyulog)") from None
    try:
        ulog = ULog(path)
    except Exception as e:  # pyulog raises bare exceptions on a corrupt file
        raise DSUDEInputError(f"{path}: not a readable ULog ({type(e).__name__}: {e})") from None
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    t_start = ulog.start_timestamp  # [us]; times are kept from the log's start

    def has(name, fields):
        return name in data and all(f in data[name] for f in fields)

    def topic_data(name, fields):
        if name not in data:
            raise DSUDEInputError(f"{path}: no {name} topic in the log")
        miss = [f for f in fields if f not in data[name]]
        if miss:
            raise DSUDEInputError(f"{path}: topic {name} lacks field(s) {', '.join(miss)}")
        d = data[name]
        # the instant the sample was taken where the topic logs it; ``timestamp`` is when it was published
        ts = d["timestamp_sample"] if "timestamp_sample" in d else d["timestamp"]
        t = (np.asarray(ts, float) - t_start) * 1e-6
        x = np.stack([np.asarray(d[f], float) for f in fields], 1)
        keep = np.concatenate([[True], np.diff(t) > 0])  # a repeated sample time: the same sample
        return t[keep], x[keep]

    t, q = topic_data("vehicle_attitude", [f"q[{i}]" for i in range(4)])
    Theta = _euler_zyx(q)
    notes = []
    rates = (
        ("vehicle_angular_velocity", [f"xyz[{i}]" for i in range(3)]),
        ("vehicle_attitude", ["rollspeed", "pitchspeed", "yawspeed"]),
        ("sensor_combined", [f"gyro_rad[{i}]" for i in range(3)]),
    )
    src = next(((n, f) for n, f in rates if has(n, f)), None)
    tw, w = topic_data(*src) if src else (None, None)
    if src is None:
        notes.append(
            "no body rates in the log (vehicle_angular_velocity, vehicle_attitude's, sensor_combined): "
            "the fit uses the angles alone"
        )
    elif src[0] != "vehicle_angular_velocity":
        notes.append(f"body rates from {src[0]} ({', '.join(src[1])}): the log has no vehicle_angular_velocity")
    choices = [topic] if topic else ["vehicle_torque_setpoint", "actuator_controls_0"]
    fields = {"vehicle_torque_setpoint": [f"xyz[{i}]" for i in range(3)]}
    found = next((c for c in choices if c in data), None)
    if found is None:
        raise DSUDEInputError(f"{path}: no command topic ({' or '.join(choices)}) in the log")
    tu, u = topic_data(found, fields.get(found, [f"control[{i}]" for i in range(3)]))
    log = FlightLog(path, t, Theta, tw, w, tu, u, None, True, tuple(notes))
    return _ulog_airborne(log, data, t_start, has, topic_data)


# Where a ULog says the vehicle flew, after the land detector: its thrust command, by PX4 version.
ULOG_THRUSTS = (
    ("actuator_controls_0", "control[3]"),
    ("vehicle_thrust_setpoint", "xyz[2]"),
    ("vehicle_rates_setpoint", "thrust"),
    ("vehicle_rates_setpoint", "thrust_body[2]"),
)


def _ulog_airborne(log: FlightLog, data: dict, t_start, has, topic_data) -> FlightLog:
    """The log cut to the airborne part: by the land detector where it is logged, else by the
    thrust command (``ULOG_THRUSTS``); the whole log where neither is."""
    land = data.get("vehicle_land_detected")
    if land is not None and "landed" in land:
        tl = (np.asarray(land["timestamp"], float) - t_start) * 1e-6
        return _airborne(log, tl, np.asarray(land["landed"], bool), "the land detector (vehicle_land_detected)")
    th = next(((n, f) for n, f in ULOG_THRUSTS if has(n, [f])), None)
    if th is None:
        return log
    tt, thrust = topic_data(th[0], [th[1]])
    return _airborne(log, tt, np.abs(thrust[:, 0]) <= THRUST_AIRBORNE, f"the thrust ({th[0]} {th[1]})", thrust[:, 0])


def read_dataflash(path: str) -> FlightLog:
    """An ArduPilot DataFlash log: ATT's angles, RATE's rates and normalised outputs, cut to the
    airborne part (flight events, STAT.isFlying, else the throttle: CTUN.ThO or RATE.AOut)."""
    try:
        from pymavlink import DFReader
    except ImportError:  # pragma: no cover - a dependency
        raise DSUDEInputError(f"{path}: reading a DataFlash log needs pymavlink (pip install pymavlink)") from None
    want = {
        "ATT": ("TimeUS", "Roll", "Pitch", "Yaw"),
        "RATE": ("TimeUS", "R", "P", "Y", "ROut", "POut", "YOut", "AOut"),
        "CTUN": ("TimeUS", "ThO"),
        "STAT": ("TimeUS", "isFlying"),
        "EV": ("TimeUS", "Id"),
    }
    rows = {k: [] for k in want}
    try:
        reader = DFReader.DFReader_binary(path)
        while (m := reader.recv_match(type=list(want))) is not None:
            name = m.get_type()
            rows[name].append(tuple(getattr(m, f, np.nan) for f in want[name]))
    except Exception as e:  # pymavlink raises bare exceptions on a corrupt file
        raise DSUDEInputError(f"{path}: not a readable DataFlash log ({type(e).__name__}: {e})") from None
    for name, what in (("ATT", "attitude"), ("RATE", "the rate controller's rates and outputs")):
        if not rows[name]:
            raise DSUDEInputError(
                f"{path}: no {name} messages ({what}) in the log; ArduPilot logs them with LOG_BITMASK's "
                "attitude bits (ATTITUDE_FAST: at the loop rate)"
            )
    arr = {k: np.asarray(v, float).reshape(-1, len(want[k])) for k, v in rows.items()}

    def timed(a):
        t = a[:, 0] * 1e-6
        keep = np.concatenate([[True], np.diff(t) > 0])
        return t[keep], a[keep, 1:]

    t, att = timed(arr["ATT"])
    tr, rate = timed(arr["RATE"])
    Theta = np.unwrap(np.radians(att), axis=0)  # ArduPilot's yaw runs 0..360 deg
    log = FlightLog(path, t, Theta, tr, np.radians(rate[:, :3]), tr, rate[:, 3:6], None, True)
    ev = arr["EV"]
    # ArduPilot's flight events (AP_Logger LogEvent): 10 armed, 11 disarmed, 18 landed, 28 airborne
    ev = ev[np.isin(ev[:, 1], (10, 11, 18, 28))]
    if np.any(ev[:, 1] == 28):
        return _airborne(log, ev[:, 0] * 1e-6, ev[:, 1] != 28, "the flight events (EV: NOT_LANDED, LAND_COMPLETE)")
    if len(arr["STAT"]):
        ts, st = timed(arr["STAT"])
        return _airborne(log, ts, st[:, 0] < 0.5, "STAT.isFlying")
    tc, thr = timed(arr["CTUN"]) if len(arr["CTUN"]) else (tr, rate[:, 6:7])
    name = "CTUN.ThO" if len(arr["CTUN"]) else "RATE.AOut"
    return _airborne(log, tc, thr[:, 0] <= THRUST_AIRBORNE, f"the throttle ({name})", thr[:, 0])


def _airborne(log: FlightLog, tl, landed, what: str, thrust=None) -> FlightLog:
    """The log cut to its longest airborne interval by ``landed`` at times ``tl``; refused if it
    never flew, in one line naming ``what`` said so (and the largest ``thrust`` where it is the throttle)."""
    air = _longest_airborne(tl, landed, log.span)
    if air is None:
        if thrust is None:
            said = f"{what} says landed throughout"
        else:
            top = float(np.max(np.abs(thrust)))
            said = f"{what} never exceeds {top:.3g} (airborne above {THRUST_AIRBORNE:g} of full)"
        raise DSUDEInputError(f"{log.source}: the vehicle never flew: {said}; identification needs a log of a flight")
    return log.window(*air)


def _longest_airborne(tl, landed, span):
    """The longest interval ``landed`` (a series at times ``tl``, each value holding until the
    next) says is airborne, within ``span``; None if none."""
    best, start = None, None
    edges = list(zip(tl, landed)) + [(span[1], True)]
    for ti, lnd in edges:
        if not lnd and start is None:
            start = max(ti, span[0])
        elif lnd and start is not None:
            end = min(ti, span[1])
            if end > start and (best is None or end - start > best[1] - best[0]):
                best = (start, end)
            start = None
    return best


def _euler_zyx(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (phi, theta, psi) of unit quaternions (w, x, y, z), (n, 4) -> (n, 3)."""
    w, x, y, z = q.T
    phi = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.unwrap(np.stack([phi, theta, psi], 1), axis=0)


def check(log: FlightLog) -> None:
    """The checks ``read`` makes, one line per problem (the first found)."""
    p = log.source
    for name, t in (("t", log.t), ("t (rates)", log.t_omega), ("t (commands)", log.t_u)):
        if t is None:
            continue
        if len(t) < MIN_SAMPLES:
            raise DSUDEInputError(f"{p}: {len(t)} samples of {name}; a fit needs at least {MIN_SAMPLES}")
        d = np.diff(t)
        if np.any(d <= 0):
            j = int(np.argmax(d <= 0))
            raise DSUDEInputError(
                f"{p}: time not increasing: {name} goes from {t[j]:.6g} to {t[j + 1]:.6g} s at sample {j + 1}"
            )
    for name, x in (("angles", log.Theta), ("rates", log.omega), ("commands", log.u), ("reference", log.Theta_d)):
        if x is not None and not np.all(np.isfinite(x)):
            raise DSUDEInputError(f"{p}: the {name} hold NaN or inf")
    if np.all(np.ptp(log.u, axis=0) <= 1e-9 + 1e-6 * float(np.abs(log.u).max())):
        raise DSUDEInputError(
            f"{p}: the commands never move (each axis holds one value): a log identifies the airframe "
            "only through its response to changing commands"
        )
    a, b = log.span
    if b - a < MIN_DURATION:
        raise DSUDEInputError(f"{p}: {b - a:.3g} s of flight; a fit needs at least {MIN_DURATION:g} s")
    if np.abs(log.Theta[:, :2]).max() >= THETA_LIMIT:
        raise DSUDEInputError(
            f"{p}: roll or pitch reaches {math.degrees(THETA_LIMIT):g} deg or more (the Euler-angle model's "
            "domain); are the angles in degrees, not radians?"
        )
    if not log.normalised:
        top = float(np.abs(log.u).max())
        if top > TORQUE_HIGH:
            raise DSUDEInputError(
                f"{p}: largest |u| is {top:.4g}: more than {TORQUE_HIGH:g} N m; torques must be in N m "
                "(mN m or N mm would be 1000 times too large)"
            )
        if top < TORQUE_LOW:
            raise DSUDEInputError(
                f"{p}: largest |u| is {top:.3g}: less than {TORQUE_LOW:g} N m; torques must be in N m "
                "(kN m would be 1000 times too small), and the log needs commands that move"
            )


__all__ = ["FlightLog", "check", "dropouts", "read", "read_csv", "read_dataflash", "read_ulog", "without_dropouts"]
