"""Autopilot logs of tests/reference_solver.py's flights, written from the formats' documents.

- ``write_dataflash``: an ArduPilot DataFlash ``.bin``. Each message is the header
  0xA3 0x95, a type byte and its fields packed little-endian; FMT messages (type 128)
  define the types. ATT is written as ArduPilot 4.x logs it (angles in centidegrees,
  int16/uint16, which the reader scales), RATE as floats in deg/s, EV as flight events.
- ``write_px4_ulog``: a ULog as an older PX4 (1.7-1.9) logs it: rates in
  ``vehicle_attitude``, no ``vehicle_angular_velocity``, thrust in ``actuator_controls_0``'s
  control[3]. Its message formats come from a real log of such a PX4 (tests/data, pyulog's
  sample, BSD-3), whose data are replaced by the flight's.
"""

from __future__ import annotations

import os
import struct

import numpy as np

OLD_PX4 = os.path.join(os.path.dirname(__file__), "data", "sample_px4_auav_noflight.ulg")

_STRUCT = {"B": "B", "b": "b", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "Q": "Q", "q": "q",
           "c": "h", "C": "H", "e": "i", "E": "I", "n": "4s", "N": "16s", "Z": "64s"}  # fmt: skip
_SCALED = {"c": 100, "C": 100, "e": 100, "E": 100}  # stored as value x 100
_HEAD = b"\xa3\x95"


def _pack(fmt: str, values) -> bytes:
    out = []
    for c, v in zip(fmt, values):
        if c in _SCALED:
            v = int(round(v * _SCALED[c]))
        elif c in "nNZ":
            v = v.encode()
        elif c not in "fd":
            v = int(v)
        out.append(v)
    return struct.pack("<" + "".join(_STRUCT[c] for c in fmt), *out)


class DataFlash:
    """Messages by name, written in time order with their FMT definitions first."""

    FORMATS = {
        "ATT": (35, "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
        "RATE": (36, "Qfffffffffffff", "TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut,AOutSlew"),
        "EV": (37, "QB", "TimeUS,Id"),
        "CTUN": (38, "Qffffffeffffhh", "TimeUS,ThI,ABst,ThO,ThH,DAlt,Alt,BAlt,DSAlt,SAlt,TAlt,DCRt,CRt,N"),
    }

    def __init__(self):
        self.rows = []  # (time_us, name, values)

    def add(self, name: str, time_us: int, **fields):
        cols = self.FORMATS[name][2].split(",")
        self.rows.append((int(time_us), name, [time_us] + [fields.get(c, 0) for c in cols[1:]]))

    def write(self, path) -> None:
        body = [_HEAD + bytes([128]) + _pack("BBnNZ", (128, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))]
        for name, (tid, fmt, cols) in self.FORMATS.items():
            length = 3 + struct.calcsize("<" + "".join(_STRUCT[c] for c in fmt))
            body.append(_HEAD + bytes([128]) + _pack("BBnNZ", (tid, length, name, fmt, cols)))
        for _, name, values in sorted(self.rows, key=lambda r: r[0]):
            tid, fmt, _ = self.FORMATS[name]
            body.append(_HEAD + bytes([tid]) + _pack(fmt, values))
        with open(path, "wb") as f:
            f.write(b"".join(body))


def write_dataflash(path, log: dict, scale, *, t_boot=3.0, takeoff=1.0, events=True) -> None:
    """``SampledFlight.fly``'s log as ArduPilot writes it: ATT and RATE at every sample, the
    commands normalised by ``scale`` [N m per unit], ``t_boot`` [s] after boot. Before
    ``takeoff`` [s] the vehicle sits armed on the ground (throttle at idle, attitude level);
    ``events``: the armed and airborne events (EV 10, 28), else CTUN's throttle alone."""
    df = DataFlash()
    us = lambda t: int(round((t + t_boot) * 1e6))  # noqa: E731
    h = float(np.median(np.diff(log["t"])))
    ground = np.arange(-takeoff, 0, h)
    for t in ground:
        df.add("ATT", us(t), Yaw=0.0)
        df.add("RATE", us(t), AOut=0.1)
        df.add("CTUN", us(t), ThO=0.1)
    for t, Th, om, u in zip(log["t"], log["Theta"], log["omega"], log["u"]):
        deg, rate, out = np.degrees(Th), np.degrees(om), np.asarray(u) / np.asarray(scale)
        df.add("ATT", us(t), Roll=deg[0], Pitch=deg[1], Yaw=deg[2] % 360.0)
        df.add("RATE", us(t), R=rate[0], P=rate[1], Y=rate[2], ROut=out[0], POut=out[1], YOut=out[2], AOut=0.45)
        df.add("CTUN", us(t), ThO=0.45)
    if events:
        df.add("EV", us(-takeoff), Id=10)
        df.add("EV", us(0.0), Id=28)
    df.write(path)


def write_px4_ulog(path, log: dict, scale, *, command_every=1, attitude_every=1, thrust=0.5, gap=None) -> None:
    """``SampledFlight.fly``'s log as an older PX4 writes it (``OLD_PX4``'s formats): the
    attitude (quaternion and rates) every ``attitude_every`` samples, the normalised commands
    every ``command_every`` (a logger slower than the loop), thrust ``thrust``; ``gap``
    (t0, t1) [s]: a dropout, no data in it."""
    from pyulog import ULog

    ulog = ULog(OLD_PX4)
    t0 = ulog.start_timestamp + 1_000_000
    t = np.asarray(log["t"])
    keep = np.ones(len(t), bool) if gap is None else (t < gap[0]) | (t > gap[1])
    ia = np.flatnonzero(keep & (np.arange(len(t)) % attitude_every == 0))
    iu = np.flatnonzero(keep & (np.arange(len(t)) % command_every == 0))
    for d in ulog.data_list:
        n = len(ia) if d.name == "vehicle_attitude" else len(iu)
        data = {k: np.zeros(n, v.dtype) for k, v in d.data.items()}
        if d.name == "vehicle_attitude":
            data["timestamp"][:] = t0 + np.round(t[ia] * 1e6).astype(np.uint64)
            q = _quaternion(np.asarray(log["Theta"])[ia])
            for i in range(4):
                data[f"q[{i}]"][:] = q[:, i]
            for i, f in enumerate(("rollspeed", "pitchspeed", "yawspeed")):
                data[f][:] = np.asarray(log["omega"])[ia, i]
        else:
            stamp = t0 + np.round(t[iu] * 1e6).astype(np.uint64)
            data["timestamp_sample"][:] = stamp
            data["timestamp"][:] = stamp + 300  # published after the sample
            u = np.asarray(log["u"])[iu] / np.asarray(scale)
            for i in range(3):
                data[f"control[{i}]"][:] = u[:, i]
            data["control[3]"][:] = thrust
        d.data = data
    ulog._last_timestamp = t0 + int(round(t[-1] * 1e6))
    ulog.write_ulog(str(path))


def _quaternion(Theta: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of Z-Y-X Euler angles (phi, theta, psi), (n, 3) -> (n, 4)."""
    h = np.asarray(Theta) / 2
    (cr, cp, cy), (sr, sp, sy) = np.cos(h).T, np.sin(h).T
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], 1)  # fmt: skip


__all__ = ["DataFlash", "OLD_PX4", "write_dataflash", "write_px4_ulog"]
