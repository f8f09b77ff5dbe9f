"""DSUDE, eqs. (9)-(50), the reduced RDSUDE, back-stepping UDE and cascaded PID, for one airframe.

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

Every controller shares this interface, declares its gains and state types and
how many reference derivatives it needs, so the rollout, metrics, Monte Carlo
and tuning treat them alike:

- ``dsude`` / ``rdsude``: the paper's (DSUDEGains);
- ``bsude``: back-stepping with the same UDE loops and no dynamic-surface
  filters; the virtual-control derivatives that DSC exists to avoid are
  computed exactly by ``jax.jvp`` (DSUDEGains; Ts2, Ts3 unused);
- ``pid``: the cascaded angle-P / rate-PID structure of flight stacks (PIDGains).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import DSUDEInputError, channels
from .references import RefSample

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
        return _per_channel(self)

    def save(self, path: str | os.PathLike, verified: dict | None = None) -> None:
        """Write ``{"k1": [roll, pitch, yaw], ...}``; unbatched gains only. ``verified``: what the
        gains were checked against (plain data, the tune job's), kept under that key; ``load``
        reads the gains alone."""
        _save(self, path, verified)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DSUDEGains:
        """Read a ``gains.json`` (eight fields, a number or one value per channel)."""
        return _load(cls, path)


def _per_channel(g):
    return type(g)(*(np.asarray(channels(v, f"gains.{n}"), np.float64) for n, v in zip(g._fields, g)))


METADATA = ("verified",)  # keys of a gains file that are not gains: read by whoever wants them


def _save(g, path, verified: dict | None = None) -> None:
    g = g.per_channel()
    if np.ndim(g[0]) != 1:
        raise ValueError(f"{type(g).__name__}.save: batched gains; save one set (shape (3,) per field)")
    d = {k: [float(x) for x in v] for k, v in g._asdict().items()}
    if verified is not None:
        d["verified"] = verified
    with open(path, "w") as f:
        json.dump(d, f, indent=2)


def _load(cls, path):
    fields = cls._fields
    try:
        with open(path) as f:
            d = json.load(f)
    except OSError as e:
        raise DSUDEInputError(f"{path}: cannot read a gains file ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DSUDEInputError(
            f"{path}: not a gains JSON ({e}); expected an object with fields {', '.join(fields)}"
        ) from None
    if not isinstance(d, dict):
        raise DSUDEInputError(f"{path}: not a gains JSON; expected an object with fields {', '.join(fields)}")
    missing = [k for k in fields if k not in d]
    extra = [k for k in d if k not in fields and k not in METADATA]
    if missing or extra:
        raise DSUDEInputError(
            f"{path}: missing fields {missing}, unknown fields {extra}; expected exactly {', '.join(fields)} "
            f"({cls.__name__})"
        )
    g = cls(**{k: np.asarray(channels(d[k], f"{path}: {k}"), np.float64) for k in fields})
    bad = [k for k in fields if np.ndim(getattr(g, k)) != 1]
    if bad:
        raise DSUDEInputError(f"{path}: {bad[0]} must be a number or 3 numbers (roll, pitch, yaw)")
    return g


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
    """A controller: pure ``init`` / ``update`` plus what the rollout needs to know about it.

    gains_cls: the gains type it takes; state_cls: its state type (integrated
    with the plant); ref_order: reference derivatives it reads (1: x1d_dot; 3:
    up to x1d_dddot); rates: ``rates(gains, Ta_nom) -> |eigenvalues|`` of its
    linear error dynamics (numpy, for ``recommended_dt`` and the dt check), or
    None where there is no such analysis (then dt is the user's choice);
    loop_states: the fields of state_cls in the closed loop that
    ``stability``'s linearization about hover keeps (None: all). A field that
    nothing feeds back and that integrates nothing would add a root at 0 that
    says nothing about the loop (RDSUDE carries DSUDE's I3 unused).
    """

    init: Callable
    update: Callable
    gains_cls: type = DSUDEGains
    state_cls: type = DSUDEState
    ref_order: int = 1
    rates: Callable | None = None
    loop_states: tuple[str, ...] | None = None

    @property
    def has_55(self) -> bool:
        """Whether the paper's sufficient condition (55) applies: it is stated for DSUDE's gains."""
        return self.gains_cls is DSUDEGains

    @property
    def has_rates(self) -> bool:
        """Whether its linear error dynamics give closed-loop rates (``rates``): what sizes dt
        and what the tuner's linear checks about hover (``stability.hover_loop``) rest on."""
        return self.rates is not None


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


def _dsc_rates(g, Ta_nom):
    from .linear import fastest_rate

    return fastest_rate(g, Ta_nom)


def _rdsude_rates(g, Ta_nom):
    # No loop 3: neutralise its entries in DSUDE's error matrix.
    return _dsc_rates(g._replace(k3=np.ones_like(g.k3), Tfa=np.full_like(g.Tfa, 1e3)), Ta_nom)


dsude = Controller(init=_init, update=_dsude_update, rates=_dsc_rates)
rdsude = Controller(init=_init, update=_rdsude_update, rates=_rdsude_rates, loop_states=("I1", "x2d", "I2", "xid"))


# --- Back-stepping UDE with exact virtual-control derivatives -------------------------------


class BSUDEState(NamedTuple):
    I1: jax.Array  # integral of s1 (UDE of loop 1)
    I2: jax.Array  # integral of s2 (UDE of loop 2)
    I3: jax.Array  # integral of s3 (UDE of loop 3)


def bsude_virtual(params: ControllerParams, st: BSUDEState, meas: Measurement, ref: RefSample):
    """Virtual controls and their exact time derivatives along the model flow.

    Back-stepping uses x2d = x2z and xid = xiz directly and needs x2z_dot and
    xiz_dot. Written out by hand these are the "explosion of complexity" that
    the paper's DSC filters (16), (30) avoid. Here the loops are ordinary
    functions of z = (Theta, omega, I1, I2) and time, and the derivatives are
    forward-mode derivatives along the model the controller believes,
        Theta_dot = omega + f1_hat,  omega_dot = xi + f2_hat,  I1_dot = s1,  I2_dot = s2,
    with the reference locally its third-order Taylor polynomial (exact
    derivatives at the current instant). xiz contains x2z_dot, so xiz_dot is a
    jvp of a jvp. Returns (x2z, x2z_dot, xiz, xiz_dot, s1, s2, f1_hat, f2_hat).
    """
    g = params.gains
    xi = meas.xi

    def x1d(tau):
        return ref.x1d + tau * (ref.x1d_dot + tau * (ref.x1d_ddot / 2 + tau * ref.x1d_dddot / 6))

    def x1d_dot(tau):
        return ref.x1d_dot + tau * (ref.x1d_ddot + tau * ref.x1d_dddot / 2)

    def loop1(z, tau):
        Theta, omega, I1, I2 = z
        s1 = x1d(tau) - Theta
        f1_hat = -(s1 + g.k1 * I1) / g.Tf1  # (15)
        return g.k1 * s1 + x1d_dot(tau) - f1_hat, s1, f1_hat  # (11)

    def loop2(z, tau):
        x2z, s1, f1_hat = loop1(z, tau)
        s2 = x2z - z[1]
        f2_hat = -(s2 + g.k2 * z[3]) / g.Tf2  # (29)
        return x2z, s1, f1_hat, s2, f2_hat

    def flow(z, tau):
        _, s1, f1_hat, s2, f2_hat = loop2(z, tau)
        return (z[1] + f1_hat, xi + f2_hat, s1, s2)

    def along(f, z, tau):
        """f(z, tau) and its derivative along the model flow."""
        return jax.jvp(f, (z, tau), (flow(z, tau), jnp.ones_like(tau)))

    def xiz(z, tau):
        x2z_dot = along(lambda z, t: loop1(z, t)[0], z, tau)[1]
        _, _, _, s2, f2_hat = loop2(z, tau)
        return g.k2 * s2 + x2z_dot - f2_hat, x2z_dot  # (25) with x2d = x2z

    z = (meas.Theta, meas.omega, st.I1, st.I2)
    tau0 = jnp.zeros_like(meas.Theta[0])
    x2z, s1, f1_hat, s2, f2_hat = loop2(z, tau0)
    (xiz_v, x2z_dot), (xiz_dot, _) = along(xiz, z, tau0)
    return x2z, x2z_dot, xiz_v, xiz_dot, s1, s2, f1_hat, f2_hat


def _bsude_init(params: ControllerParams, meas: Measurement, ref: RefSample) -> BSUDEState:
    z = jnp.zeros_like(meas.Theta)
    return BSUDEState(z, z, z)


def _bsude_update(params: ControllerParams, st: BSUDEState, meas: Measurement, ref: RefSample):
    """Loop 3 as DSUDE's (46), (50) with xid = xiz and the exact xid_dot = xiz_dot."""
    g, Ta = params.gains, params.Ta
    x2z, _, xiz, xiz_dot, s1, s2, f1_hat, f2_hat = bsude_virtual(params, st, meas, ref)
    s3 = xiz - meas.xi
    fa_hat = -(Ta / g.Tfa) * (s3 + g.k3 * st.I3)  # (50)
    u = Ta * g.k3 * s3 + Ta * xiz_dot + meas.xi - fa_hat  # (46)
    return params.J * u, BSUDEState(s1, s2, s3), Info(f1_hat, f2_hat, fa_hat, x2z, xiz)


bsude = Controller(init=_bsude_init, update=_bsude_update, state_cls=BSUDEState, ref_order=3)


# --- Cascaded PID -----------------------------------------------------------------------------


class PIDGains(NamedTuple):
    """Cascaded attitude controller of flight stacks, each field scalar, (3,) or (B, 3).

    Angle loop: omega_ref = Kp_att (x1d - Theta) + x1d_dot. Rate loop (on body
    rates, per channel): v = Kp_rate e + Ki_rate I + Kd_rate D, e = omega_ref - omega,
    D = derivative of -omega through a first-order filter Tf_d (derivative on the
    measurement: no kick on reference steps), u_a = J_nom sat(v). Anti-windup by
    back-calculation: I_dot = e + Kaw (sat(v) - v) / Ki_rate, with sat at the
    controller's torque limit u_max [N m] (inf: none).

    Kp_att [1/s], Kp_rate [1/s], Ki_rate [1/s^2], Kd_rate [-], Tf_d [s], Kaw [1/s], u_max [N m].
    """

    Kp_att: jax.Array
    Kp_rate: jax.Array
    Ki_rate: jax.Array
    Kd_rate: jax.Array
    Tf_d: jax.Array
    Kaw: jax.Array
    u_max: jax.Array

    # Fields that may be zero (the others must be > 0); u_max may be inf.
    NONNEGATIVE = ("Ki_rate", "Kd_rate", "Kaw")
    MAY_BE_INF = ("u_max",)

    @classmethod
    def hand_placed(cls) -> PIDGains:
        """Placed by hand for the paper's airframe: rate-loop crossover ~5 rad/s, below what the
        0.05 s lag + 0.04 s dead time allow; angle loop ~3x slower. The tuner's starting point."""
        return cls(Kp_att=2.0, Kp_rate=6.0, Ki_rate=4.0, Kd_rate=0.05, Tf_d=0.02, Kaw=3.0, u_max=math.inf)

    @classmethod
    def default(cls) -> PIDGains:
        """``hand_placed`` tuned on the paper's scenario by the same machinery as DSUDE:
        ``tune.py --set tuning.controller=pid --set scenario.dt=5e-3`` (150 Adam steps, 4 starts),
        rounded to 4 digits. Tuned for the nominal airframe only: it fails in many of the Monte
        Carlo notebook's airframes, where Table 1 DSUDE fails in none (notebooks/monte_carlo.ipynb)."""
        return cls(
            Kp_att=(17.17, 13.14, 15.89),
            Kp_rate=(11.66, 14.89, 9.781),
            Ki_rate=(7.644, 0.2661, 12.74),
            Kd_rate=(1.082, 0.5555, 1.295),
            Tf_d=(0.02004, 0.02166, 0.03877),
            Kaw=(2.632, 2.923, 3.509),
            u_max=math.inf,
        )

    def per_channel(self) -> PIDGains:
        return _per_channel(self)

    def save(self, path: str | os.PathLike, verified: dict | None = None) -> None:
        _save(self, path, verified)

    @classmethod
    def load(cls, path: str | os.PathLike) -> PIDGains:
        return _load(cls, path)


class PIDState(NamedTuple):
    I: jax.Array  # integral of the rate error [rad]
    w_f: jax.Array  # filtered body rate, for the derivative term [rad/s]


def _pid_terms(params: ControllerParams, st: PIDState, meas: Measurement, ref: RefSample):
    g = params.gains
    omega_ref = g.Kp_att * (ref.x1d - meas.Theta) + ref.x1d_dot
    e = omega_ref - meas.omega
    w_f_dot = (meas.omega - st.w_f) / g.Tf_d
    v = g.Kp_rate * e + g.Ki_rate * st.I - g.Kd_rate * w_f_dot
    v_max = g.u_max / params.J
    v_sat = jnp.clip(v, -v_max, v_max)
    return e, w_f_dot, v, v_sat


def _pid_init(params: ControllerParams, meas: Measurement, ref: RefSample) -> PIDState:
    return PIDState(I=jnp.zeros_like(meas.Theta), w_f=meas.omega)


def _pid_update(params: ControllerParams, st: PIDState, meas: Measurement, ref: RefSample):
    g = params.gains
    e, w_f_dot, v, v_sat = _pid_terms(params, st, meas, ref)
    # Back-calculation; with Ki_rate = 0 the integrator is unused, keep its derivative finite.
    I_dot = e + g.Kaw * (v_sat - v) / jnp.where(g.Ki_rate > 0, g.Ki_rate, 1.0)
    z = jnp.zeros_like(e)
    return params.J * v_sat, PIDState(I_dot, w_f_dot), Info(z, z, z, z, z)


pid = Controller(init=_pid_init, update=_pid_update, gains_cls=PIDGains, state_cls=PIDState)

CONTROLLERS = {"dsude": dsude, "rdsude": rdsude, "bsude": bsude, "pid": pid}


def resolve(controller) -> Controller:
    """A controller given by name (a key of ``CONTROLLERS``) or as a ``Controller``: every entry
    point takes either, and an unknown name gets this one line."""
    if isinstance(controller, Controller):
        return controller
    if not isinstance(controller, str) or controller not in CONTROLLERS:
        raise DSUDEInputError(
            f"controller: unknown {controller!r}; choose one of {sorted(CONTROLLERS)} or pass a Controller"
        )
    return CONTROLLERS[controller]


def controller_name(controller) -> str:
    """How messages name a controller: its key, or the name of its update function."""
    return controller if isinstance(controller, str) else getattr(controller.update, "__name__", "Controller")
