"""DSUDE, eqs. (9)-(50), and the reduced RDSUDE, for one airframe (three channels).

Controllers are shaped like optax transformations: a ``Controller`` is a pair
of pure functions and holds no state of its own.

- ``init(params, meas, ref) -> state``: filter states start on their inputs,
  x2d(0) = x2z(0) and xid(0) = xiz(0) (eqs. 17, 30); UDE integrators at zero.
- ``update(params, state, meas, ref) -> (u_a, state_dot, info)``: the torque
  command u_a [N m], the time derivative of the controller state (the rollout
  integrates controller and plant together, as the paper's continuous-time
  design does), and diagnostics (UDE estimates, virtual controls).

Each UDE is a PI term on its surface error; ``x2d_dot`` and ``xid_dot`` come
from the dynamic-surface filters themselves (Remark 3), so nothing is
differentiated numerically.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .references import RefSample
from .validation import channels

GAIN_FIELDS = ("k1", "Tf1", "Ts2", "k2", "Tf2", "Ts3", "k3", "Tfa")


class DSUDEGains(NamedTuple):
    """Controller gains (Table 1), each a scalar, a (3,) per-channel vector, or batched (B, 3).

    k1, k2, k3: surface-error gains of loops 1-3 [1/s]; Tf1, Tf2, Tfa: UDE
    filter time constants [s] (15), (29), (50); Ts2, Ts3: dynamic-surface
    filter time constants [s] (16), (30). RDSUDE ignores k3 and Tfa.
    """

    k1: jax.Array
    Tf1: jax.Array
    Ts2: jax.Array
    k2: jax.Array
    Tf2: jax.Array
    Ts3: jax.Array
    k3: jax.Array
    Tfa: jax.Array

    @classmethod
    def table1(cls) -> DSUDEGains:
        """The paper's default gains (Table 1), the same on all channels."""
        return cls(k1=2.0, Tf1=0.5, Ts2=0.01, k2=1.0, Tf2=0.2, Ts3=0.01, k3=1.0, Tfa=0.05)

    @classmethod
    def table3(cls) -> DSUDEGains:
        """The paper's "smaller parameters" (Table 3)."""
        return cls(k1=1.0, Tf1=0.08, Ts2=0.001, k2=1.0, Tf2=0.1, Ts3=0.001, k3=1.0, Tfa=0.05)

    def per_channel(self) -> DSUDEGains:
        """Every field as a float64 numpy array of shape (3,) or (B, 3); bad shapes name the field."""
        return DSUDEGains(*(np.asarray(channels(v, f"gains.{n}"), np.float64) for n, v in zip(self._fields, self)))

    def save(self, path: str | os.PathLike) -> None:
        """Write ``{"k1": [roll, pitch, yaw], ...}``; unbatched gains only."""
        g = self.per_channel()
        if np.ndim(g.k1) != 1:
            raise ValueError("DSUDEGains.save: batched gains; save one set (shape (3,) per field)")
        with open(path, "w") as f:
            json.dump({k: [float(x) for x in v] for k, v in g._asdict().items()}, f, indent=2)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DSUDEGains:
        """Read a ``gains.json`` (eight fields, a number or one value per channel)."""
        with open(path) as f:
            d = json.load(f)
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a JSON object with fields {', '.join(GAIN_FIELDS)}")
        missing = [k for k in GAIN_FIELDS if k not in d]
        extra = [k for k in d if k not in GAIN_FIELDS]
        if missing or extra:
            raise ValueError(
                f"{path}: missing fields {missing}, unknown fields {extra}; expected exactly {', '.join(GAIN_FIELDS)}"
            )
        return cls(**{k: np.asarray(d[k], np.float64) for k in GAIN_FIELDS})


class ControllerParams(NamedTuple):
    """What the controller knows: its gains and the nominal model (may differ from the plant)."""

    gains: DSUDEGains
    J: jax.Array  # nominal inertia [kg m^2], (3,)
    Ta: jax.Array  # nominal actuator time constant [s], (3,)


class Measurement(NamedTuple):
    Theta: jax.Array  # Euler angles, x1 [rad]
    omega: jax.Array  # body rates, x2 [rad/s]
    xi: jax.Array  # actuator torque per nominal inertia, tau / J [rad/s^2] (measured or modelled)


class DSUDEState(NamedTuple):
    I1: jax.Array  # integral of s1, UDE of loop 1 (15)
    x2d: jax.Array  # dynamic-surface filter output (16)
    I2: jax.Array  # integral of s2, UDE of loop 2 (29)
    xid: jax.Array  # dynamic-surface filter output (30)
    I3: jax.Array  # integral of s3, UDE of loop 3 (50); unused by RDSUDE


class Info(NamedTuple):
    """Diagnostics at one instant, (3,) each; the lumped-disturbance estimates give Fig. 7."""

    f1_hat: jax.Array
    f2_hat: jax.Array
    fa_hat: jax.Array
    x2z: jax.Array
    xiz: jax.Array


class Controller(NamedTuple):
    init: Callable
    update: Callable


def _loops12(g: DSUDEGains, st: DSUDEState, meas: Measurement, ref: RefSample):
    """Loops 1 and 2, eqs. (11), (15), (16), (25), (29), (30)."""
    s1 = ref.x1d - meas.Theta
    f1_hat = -(s1 + g.k1 * st.I1) / g.Tf1  # (15)
    x2z = g.k1 * s1 + ref.x1d_dot - f1_hat  # (11)
    x2d_dot = (x2z - st.x2d) / g.Ts2  # (16)
    s2 = st.x2d - meas.omega
    f2_hat = -(s2 + g.k2 * st.I2) / g.Tf2  # (29)
    xiz = g.k2 * s2 + x2d_dot - f2_hat  # (25)
    xid_dot = (xiz - st.xid) / g.Ts3  # (30)
    return s1, f1_hat, x2z, x2d_dot, s2, f2_hat, xiz, xid_dot


def _init(params: ControllerParams, meas: Measurement, ref: RefSample) -> DSUDEState:
    """Filters start on their inputs (17), (30): x2d(0) = x2z(0), xid(0) = xiz(0)."""
    z = jnp.zeros_like(meas.Theta)
    g = params.gains
    st = DSUDEState(I1=z, x2d=z, I2=z, xid=z, I3=z)
    x2z = _loops12(g, st, meas, ref)[2]
    st = st._replace(x2d=x2z)
    xiz = _loops12(g, st, meas, ref)[6]  # x2d_dot = 0 now, as x2d = x2z
    return st._replace(xid=xiz)


def _dsude_update(params: ControllerParams, st: DSUDEState, meas: Measurement, ref: RefSample):
    """DSUDE command, eqs. (46), (50): u = Ta k3 s3 + Ta xid_dot + xi - fa_hat, u_a = J u."""
    g, Ta = params.gains, params.Ta
    s1, f1_hat, x2z, x2d_dot, s2, f2_hat, xiz, xid_dot = _loops12(g, st, meas, ref)
    s3 = st.xid - meas.xi
    fa_hat = -(Ta / g.Tfa) * (s3 + g.k3 * st.I3)  # (50)
    u = Ta * g.k3 * s3 + Ta * xid_dot + meas.xi - fa_hat  # (46)
    dst = DSUDEState(I1=s1, x2d=x2d_dot, I2=s2, xid=xid_dot, I3=s3)
    return params.J * u, dst, Info(f1_hat, f2_hat, fa_hat, x2z, xiz)


def _rdsude_update(params: ControllerParams, st: DSUDEState, meas: Measurement, ref: RefSample):
    """RDSUDE: loops 1-2 of DSUDE, actuator ignored, u = xi_d (Section 4)."""
    s1, f1_hat, x2z, x2d_dot, s2, f2_hat, xiz, xid_dot = _loops12(params.gains, st, meas, ref)
    z = jnp.zeros_like(s1)
    dst = DSUDEState(I1=s1, x2d=x2d_dot, I2=s2, xid=xid_dot, I3=z)
    # RDSUDE has no actuator UDE: its "estimate" of fa is zero by construction.
    return params.J * st.xid, dst, Info(f1_hat, f2_hat, z, x2z, xiz)


dsude = Controller(init=_init, update=_dsude_update)
rdsude = Controller(init=_init, update=_rdsude_update)

CONTROLLERS = {"dsude": dsude, "rdsude": rdsude}
