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

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

OK, DIVERGED, LEFT_DOMAIN = 0, 1, 2
STATUS_NAMES = {OK: "ok", DIVERGED: "diverged", LEFT_DOMAIN: "left domain"}


class Metrics(NamedTuple):
    rms: jax.Array  # (..., 3) [rad]
    peak: jax.Array  # (..., 3) [rad]
    iae: jax.Array  # (..., 3) [rad s]
    effort: jax.Array  # (..., 3) [N^2 m^2 s]
    u_max: jax.Array  # (..., 3) [N m]
    overshoot: jax.Array  # (..., 3) [rad]
    rate: jax.Array  # (..., 3) total variation of u_a [N m]
    status: jax.Array  # (...,) int32
    t_fail: jax.Array  # (...,) [s]

    @property
    def ok(self) -> jax.Array:
        return self.status == OK

    def summary(self) -> str:
        """One line: how many samples are ok, diverged, left the domain."""
        s = np.atleast_1d(np.asarray(self.status))
        parts = [f"{int(np.sum(s == k))} {name}" for k, name in STATUS_NAMES.items()]
        return f"{s.size} samples: " + ", ".join(parts)


class Acc(NamedTuple):
    """Running sums in the scan carry."""

    sse: jax.Array
    peak: jax.Array
    iae: jax.Array
    effort: jax.Array
    u_max: jax.Array
    sign0: jax.Array  # sign of the initial error (0 where it starts at zero)
    crossed: jax.Array  # 1.0 once the error has changed sign (float: the adjoint carries it)
    overshoot: jax.Array
    u_prev: jax.Array  # last step's command
    tv: jax.Array


# An initial error below this counts as zero: the overshoot is then taken over the whole run [rad].
E0_ZERO = 1e-9


def trap_weight(m, a: int, b: int, dt: float):
    """Trapezoid weight of grid point m for an integral over [a dt, b dt]."""
    inside = (m > a) & (m < b)
    edge = (m == a) | (m == b)
    return dt * jnp.where(inside, 1.0, jnp.where(edge, 0.5, 0.0))


def acc_init(like: jax.Array) -> Acc:
    z = jnp.zeros_like(like)
    return Acc(*(z for _ in Acc._fields))


def acc_error(acc: Acc, e, m, live, static) -> Acc:
    """Add grid point m's tracking error (only while the sample is live)."""
    w_rms = trap_weight(m, static.n_win[0], static.n_win[1], static.dt)
    w_iae = trap_weight(m, 0, static.n_steps, static.dt)
    a = jnp.abs(e)
    peak = jnp.where(m >= static.n_peak, jnp.maximum(acc.peak, a), acc.peak)
    first = m == 0
    sign0 = jnp.where(first, jnp.where(a > E0_ZERO, jnp.sign(e), 0.0), acc.sign0)
    crossed = jnp.where((sign0 == 0) | (e * sign0 < 0), 1.0, acc.crossed)
    overshoot = jnp.where(crossed > 0, jnp.maximum(acc.overshoot, a), acc.overshoot)
    new = acc._replace(
        sse=acc.sse + w_rms * e * e,
        iae=acc.iae + w_iae * a,
        peak=peak,
        sign0=sign0,
        crossed=crossed,
        overshoot=overshoot,
    )
    return jax.tree_util.tree_map(lambda n, o: jnp.where(live, n, o), new, acc)


def acc_command(acc: Acc, u_a, live, dt: float, first) -> Acc:
    """Add step n's command (``first``: n == 0, which has no previous command)."""
    du = jnp.where(first, 0.0, jnp.abs(u_a - acc.u_prev))
    new = acc._replace(
        effort=acc.effort + dt * u_a * u_a,
        u_max=jnp.maximum(acc.u_max, jnp.abs(u_a)),
        u_prev=u_a,
        tv=acc.tv + du,
    )
    return jax.tree_util.tree_map(lambda n, o: jnp.where(live, n, o), new, acc)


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
        overshoot=fix(acc.overshoot),
        rate=fix(acc.tv),
        status=status,
        t_fail=t_fail,
    )
