"""Flight logs for identification: a CSV with a header row, or a PX4 ULog.

CSV columns (a header row; any order; other columns are ignored)::

    t                      time [s], strictly increasing
    phi, theta, psi        Euler angles (Z-Y-X, eq. (1)) [rad]
    p, q, r                body rates [rad/s]                    optional
    u_phi, u_theta, u_psi  commanded torques [N m]
    phi_d, theta_d, psi_d  the reference the loop flew [rad]     optional

A ULog (PX4; read with ``pyulog``) gives the angles from ``vehicle_attitude``
(quaternion), the rates from ``vehicle_angular_velocity`` and the commands from
``vehicle_torque_setpoint`` or ``actuator_controls_0``. Those commands are
normalised (-1..1), not N m: ``FlightLog.normalised`` is True and the
identification fits a torque scale per axis in place of J (see
``studies.identify``).

``read(path)`` checks what the identification relies on and raises
``DSUDEInputError`` with one line naming the file and the problem: a missing
column, a non-finite value, time not increasing, a log too short to fit, or
torques that look like mN m (or kN m) rather than N m.
"""

from __future__ import annotations

import csv
import math
import os
from typing import NamedTuple

import numpy as np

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


def read(path: str | os.PathLike, topic: str | None = None) -> FlightLog:
    """A CSV or a ULog (by extension ``.ulg``); ``topic`` picks the ULog command topic."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DSUDEInputError(f"{path}: no such file")
    log = read_ulog(path, topic) if path.lower().endswith(".ulg") else read_csv(path)
    check(log)
    return log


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
    data = {d.name: d for d in ulog.data_list if d.multi_id == 0}
    t_start = ulog.start_timestamp  # [us]; times are kept from the log's start

    def topic_data(name, fields):
        d = data.get(name)
        if d is None:
            raise DSUDEInputError(f"{path}: no {name} topic in the log")
        miss = [f for f in fields if f not in d.data]
        if miss:
            raise DSUDEInputError(f"{path}: topic {name} lacks field(s) {', '.join(miss)}")
        return (d.data["timestamp"] - t_start) * 1e-6, [np.asarray(d.data[f], float) for f in fields]

    t, q = topic_data("vehicle_attitude", [f"q[{i}]" for i in range(4)])
    Theta = _euler_zyx(np.stack(q, 1))
    tw, w = topic_data("vehicle_angular_velocity", [f"xyz[{i}]" for i in range(3)])
    choices = [topic] if topic else ["vehicle_torque_setpoint", "actuator_controls_0"]
    fields = {"vehicle_torque_setpoint": [f"xyz[{i}]" for i in range(3)]}
    found = next((c for c in choices if c in data), None)
    if found is None:
        raise DSUDEInputError(f"{path}: no command topic ({' or '.join(choices)}) in the log")
    tu, u = topic_data(found, fields.get(found, [f"control[{i}]" for i in range(3)]))
    # airborne only: the landed phases hold the commands at zero while the attitude rests on the ground
    land = data.get("vehicle_land_detected")
    log = FlightLog(path, t, Theta, tw, np.stack(w, 1), tu, np.stack(u, 1), None, True)
    if land is not None and "landed" in land.data:
        tl, landed = (land.data["timestamp"] - t_start) * 1e-6, np.asarray(land.data["landed"], bool)
        air = _longest_airborne(tl, landed, log.span)
        if air is not None:
            log = log.window(*air)
    return log


def _longest_airborne(tl, landed, span):
    """The longest interval the land detector says is airborne, within ``span``; None if none."""
    best, start = None, None
    edges = list(zip(tl, landed)) + [(span[1], True)]
    for ti, lnd in edges:
        if not lnd and start is None:
            start = max(ti, span[0])
        elif lnd and start is not None:
            if best is None or ti - start > best[1] - best[0]:
                best = (start, min(ti, span[1]))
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
    a, b = log.span
    if b - a < MIN_DURATION:
        raise DSUDEInputError(f"{p}: {b - a:.3g} s of flight; a fit needs at least {MIN_DURATION:g} s")
    if np.abs(log.Theta[:, :2]).max() >= math.radians(85):
        raise DSUDEInputError(f"{p}: roll or pitch reaches 85 deg or more; are the angles in degrees, not radians?")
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


__all__ = ["FlightLog", "check", "read", "read_csv", "read_ulog"]
