"""Metrics accumulated in the scan carry, per sample and channel, and the per-sample status.

Error ``e = x1 - x1d`` on the step grid t_m = m dt, m = 0..N:

- ``rms``: sqrt of the trapezoidal mean of e^2 over ``rms_window`` [rad];
- ``peak``: max |e| over t >= ``peak_after`` [rad];
- ``iae``: trapezoidal integral of |e| over the horizon [rad s];
- ``overshoot``: max |e| over the grid points after e first changes sign from
  its initial sign; for a channel whose error starts at zero, over the whole
  run [rad] (the paper's steps at t = 0 start roll and yaw away from zero);
- ``effort``: integral of u_a^2 over the horizon [N^2 m^2 s] (command at the start of each step);
- ``u_max``: max |u_a| [N m];
- ``rate``: total variation of u_a over the horizon, sum |u_a(t_n) - u_a(t_{n-1})|
  [N m]: dt-independent for commands held between sensor samples, where a
  squared rate would grow as 1/dt;
- ``status``: OK, DIVERGED (a non-finite state or |state| > state_bound),
  LEFT_DOMAIN (|theta| > theta_limit, where Euler kinematics are singular);
- ``t_fail``: time of the first such event [s], inf if none.

A failed sample is frozen at its last good state and stops accumulating; its
metrics are reported as +inf (never NaN), so a batch's mean says "infinitely
bad" loudly and its neighbours are untouched.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Status(enum.IntEnum):
    """How a run ended, one vocabulary for every layer (as diffrax's ``RESULTS``: a code and
    a message). The engine's scan sets the first three per sample; the verdicts built on a
    run add the others: ``stability.simulate_verdict`` calls a run that is OK and settles
    OK, and one that is OK but does not settle OSCILLATING; a region-map cell that no dt
    tried resolves is UNRESOLVED. The codes are plain ints inside JAX programs."""

    OK = 0
    DIVERGED = 1
    LEFT_DOMAIN = 2
    OSCILLATING = 3
    UNRESOLVED = 4

    @property
    def label(self) -> str:
        """The word the tools print and write for this code ("left domain")."""
        return self.name.lower().replace("_", " ")

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.OK: "the run stayed finite and inside the Euler domain (a verdict: and settled within its tolerance)",
    Status.DIVERGED: "a state became non-finite or exceeded state_bound",
    Status.LEFT_DOMAIN: "|theta| exceeded theta_limit, where the Euler kinematics are singular",
    Status.OSCILLATING: "finite, but the peak |error| after peak_after exceeds the tolerance",
    Status.UNRESOLVED: "not simulated: the loop is too stiff for every dt tried",
}
OK, DIVERGED, LEFT_DOMAIN = Status.OK, Status.DIVERGED, Status.LEFT_DOMAIN
RUN_STATUSES = (OK, DIVERGED, LEFT_DOMAIN)  # the codes a run itself ends with


class Metrics(NamedTuple):
    rms: jax.Array  # (..., 3) [rad]
    peak: jax.Array  # (..., 3) [rad]
    iae: jax.Array  # (..., 3) [rad s]
    effort: jax.Array  # (..., 3) [N^2 m^2 s]
    u_max: jax.Array  # (..., 3) [N m]
    overshoot: jax.Array | None  # (..., 3) [rad]; None unless Scenario.transient
    rate: jax.Array | None  # (..., 3) total variation of u_a [N m]; None unless Scenario.transient
    status: jax.Array  # (...,) int32
    t_fail: jax.Array  # (...,) [s]

    @property
    def ok(self) -> jax.Array:
        return self.status == OK

    def summary(self) -> str:
        """One line: how many samples are ok, diverged, left the domain."""
        s = np.atleast_1d(np.asarray(self.status))
        parts = [f"{int(np.sum(s == k))} {k.label}" for k in RUN_STATUSES]
        return f"{s.size} samples: " + ", ".join(parts)


class Acc(NamedTuple):
    """Running sums in the scan carry."""

    sse: jax.Array
    peak: jax.Array
    iae: jax.Array
    effort: jax.Array
    u_max: jax.Array
    # The initial error's sign until the error first changes sign, 0 from then on (and
    # from the start where it starts at zero): the overshoot accumulates where it is 0.
    side: jax.Array
    overshoot: jax.Array
    u_prev: jax.Array  # the last step's command
    tv: jax.Array


# An initial error below this counts as zero: the overshoot is then taken over the whole run [rad].
E0_ZERO = 1e-9


def trap_weight(m, a: int, b: int, dt: float):
    """Trapezoid weight of grid point m for an integral over [a dt, b dt]."""
    inside = (m > a) & (m < b)
    edge = (m == a) | (m == b)
    return dt * jnp.where(inside, 1.0, jnp.where(edge, 0.5, 0.0))


TRANSIENT = ("side", "overshoot", "u_prev", "tv")


def acc_init(like: jax.Array, transient: bool = True) -> Acc:
    """Zero sums; without ``transient`` the overshoot's and rate's are None (not carried)."""
    z = jnp.zeros_like(like)
    return Acc(*(None if f in TRANSIENT and not transient else z for f in Acc._fields))


def acc_error(acc: Acc, e, m, live, static) -> Acc:
    """Add grid point m's tracking error (only while the sample is live); m = 0 (a Python
    int: the initial point, before the scan) also sets the initial error's sign."""
    w_rms = trap_weight(m, static.n_win[0], static.n_win[1], static.dt)
    w_iae = trap_weight(m, 0, static.n_steps, static.dt)
    a = jnp.abs(e)
    peak = jnp.where(m >= static.n_peak, jnp.maximum(acc.peak, a), acc.peak)
    keep = lambda n, o: jnp.where(live, n, o)  # noqa: E731
    acc = acc._replace(
        sse=keep(acc.sse + w_rms * e * e, acc.sse),
        iae=keep(acc.iae + w_iae * a, acc.iae),
        peak=keep(peak, acc.peak),
    )
    if not static.transient:
        return acc
    if isinstance(m, int) and m == 0:
        side = jnp.where(a > E0_ZERO, jnp.sign(e), 0.0)
    else:
        side = jnp.where(e * acc.side < 0, 0.0, acc.side)
    overshoot = jnp.where(side == 0, jnp.maximum(acc.overshoot, a), acc.overshoot)
    return acc._replace(side=keep(side, acc.side), overshoot=keep(overshoot, acc.overshoot))


def acc_command(acc: Acc, u_a, live, static, first) -> Acc:
    """Add step n's command (``first``: n == 0, which has no previous command)."""
    keep = lambda n, o: jnp.where(live, n, o)  # noqa: E731
    acc = acc._replace(
        effort=keep(acc.effort + static.dt * u_a * u_a, acc.effort),
        u_max=keep(jnp.maximum(acc.u_max, jnp.abs(u_a)), acc.u_max),
    )
    if not static.transient:
        return acc
    du = jnp.where(first, 0.0, jnp.abs(u_a - acc.u_prev))
    return acc._replace(u_prev=keep(u_a, acc.u_prev), tv=keep(acc.tv + du, acc.tv))


def finalize(acc: Acc, status, t_fail, static) -> Metrics:
    window = (static.n_win[1] - static.n_win[0]) * static.dt
    bad = status != OK
    inf = jnp.array(jnp.inf, acc.sse.dtype)
    fix = lambda x: jnp.where(bad, inf, x)  # noqa: E731
    return Metrics(
        # A sample that failed before the window has sse = 0; sqrt'(0) = inf would turn
        # the (zero) cotangent of its masked value into NaN, so take the root of 1 there.
        rms=fix(jnp.sqrt(jnp.where(bad, 1.0, acc.sse) / window)),
        peak=fix(acc.peak),
        iae=fix(acc.iae),
        effort=fix(acc.effort),
        u_max=fix(acc.u_max),
        overshoot=fix(acc.overshoot) if static.transient else None,
        rate=fix(acc.tv) if static.transient else None,
        status=status,
        t_fail=t_fail,
    )
