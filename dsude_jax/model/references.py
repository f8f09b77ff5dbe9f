"""Reference trajectories x1d(t) with their derivatives x1d_dot(t).

A reference is a pytree whose leaves are traced parameters (amplitudes, step
times, ...) and whose structure is static. It is called as
``ref(t, seg) -> RefSample`` for one airframe, three channels.

Why two times: ``t`` is the stage time inside an integration step and ``seg``
is a time strictly inside the current step (its midpoint). Piecewise signals
choose their branch with ``seg`` and evaluate the branch with ``t``. A jump on
the grid (the paper's yaw reference has a derivative jump at t = 8 s) is then
seen by a step as the right limit at its start and the left limit at its end,
which keeps a fixed-step Runge-Kutta scheme at its design order. Picking the
branch by stage time instead makes the end-of-step stage see the other branch
and costs an order (docs/model.md section 6).

``breakpoints()`` returns the times where a branch changes, from concrete
values, so that the scenario can check they lie on the dt grid.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .pytree import static_dataclass, static_field

DEG = np.pi / 180.0


class RefSample(NamedTuple):
    """Desired angles and their time derivatives, shape (3,) each.

    ``x1d_ddot`` and ``x1d_dddot`` are filled in (by ``with_derivatives``) only
    for controllers that need them (back-stepping differentiates its virtual
    controls exactly); otherwise None.
    """

    x1d: jax.Array  # desired Euler angles (phi, theta, psi) [rad]
    x1d_dot: jax.Array  # their time derivatives [rad/s]
    x1d_ddot: jax.Array | None = None  # [rad/s^2]
    x1d_dddot: jax.Array | None = None  # [rad/s^3]


def with_derivatives(ref, t, seg, order: int) -> RefSample:
    """``ref(t, seg)`` with time derivatives up to ``order`` (1..3), by nested ``jax.jvp`` in t.

    The branch stays fixed by ``seg``, so each derivative is the one of the
    branch the step integrates (no delta at a switch, as for x1d_dot itself).
    """
    if order <= 1:
        return ref(t, seg)

    def d(f):
        return lambda tt: jax.jvp(f, (tt,), (jnp.ones_like(tt),))[1]

    f1 = lambda tt: ref(tt, seg).x1d_dot  # noqa: E731
    f2 = d(f1)
    out = ref(t, seg)._replace(x1d_ddot=f2(t))
    return out._replace(x1d_dddot=d(f2)(t)) if order >= 3 else out


@static_dataclass
class PaperReference:
    """The paper's Fig. 3 trajectories (Section 4), analytic derivatives.

    phi_d = 10 deg for t >= 0; theta_d = 30 deg sin(2 pi t / 10);
    psi_d = 10 deg for t < 8 s, then 20 deg sin(2 pi (t - 8) / 8) + 10 deg.
    All numbers are static: changing them recompiles (they are the paper's).
    """

    phi_d: float = static_field(10.0 * DEG)
    theta_amp: float = static_field(30.0 * DEG)
    theta_period: float = static_field(10.0)
    psi_0: float = static_field(10.0 * DEG)
    psi_amp: float = static_field(20.0 * DEG)
    psi_period: float = static_field(8.0)
    psi_switch: float = static_field(8.0)

    def __call__(self, t, seg) -> RefSample:
        w_th = 2.0 * jnp.pi / self.theta_period
        w_psi = 2.0 * jnp.pi / self.psi_period
        after = seg >= self.psi_switch
        tau = t - self.psi_switch
        psi = jnp.where(after, self.psi_0 + self.psi_amp * jnp.sin(w_psi * tau), self.psi_0)
        psi_dot = jnp.where(after, self.psi_amp * w_psi * jnp.cos(w_psi * tau), 0.0)
        x1d = jnp.stack([jnp.full_like(t, self.phi_d), self.theta_amp * jnp.sin(w_th * t), psi])
        x1d_dot = jnp.stack([jnp.zeros_like(t), self.theta_amp * w_th * jnp.cos(w_th * t), psi_dot])
        return RefSample(x1d, x1d_dot)

    def breakpoints(self) -> tuple[float, ...]:
        return (self.psi_switch,)


@static_dataclass
class Step:
    """Per-channel step: ``initial`` before ``t_step``, ``value`` from ``t_step`` on [rad, s]."""

    value: jax.Array
    t_step: jax.Array = 0.0
    initial: jax.Array = 0.0

    def __call__(self, t, seg) -> RefSample:
        x1d = jnp.where(seg >= self.t_step, self.value, self.initial) + 0.0 * t
        return RefSample(x1d, jnp.zeros_like(x1d))

    def breakpoints(self) -> tuple[float, ...]:
        return tuple(float(v) for v in np.unique(np.asarray(self.t_step)) if v > 0.0)


@static_dataclass
class Sinusoid:
    """Per-channel ``offset + amp sin(2 pi freq t + phase)`` [rad, Hz, rad]."""

    amp: jax.Array
    freq: jax.Array
    phase: jax.Array = 0.0
    offset: jax.Array = 0.0

    def __call__(self, t, seg) -> RefSample:
        w = 2.0 * jnp.pi * self.freq
        arg = w * t + self.phase
        return RefSample(self.offset + self.amp * jnp.sin(arg), self.amp * w * jnp.cos(arg))

    def breakpoints(self) -> tuple[float, ...]:
        return ()


@static_dataclass
class FromFunction:
    """A user reference ``fn(t, seg) -> (3,) angles``; the derivative comes from ``jax.jvp``.

    ``fn`` must be a pure JAX function. If it is piecewise, select branches with
    ``seg`` (not ``t``) and list the switch times in ``breakpoints``.
    """

    fn: Callable = static_field(None)
    breaks: tuple = static_field(())

    def __call__(self, t, seg) -> RefSample:
        x1d, x1d_dot = jax.jvp(lambda tt: self.fn(tt, seg), (t,), (jnp.ones_like(t),))
        return RefSample(jnp.broadcast_to(x1d, (3,)), jnp.broadcast_to(x1d_dot, (3,)))

    def breakpoints(self) -> tuple[float, ...]:
        return tuple(float(b) for b in self.breaks)


class FrozenArray:
    """A read-only numpy array that hashes and compares by content: a static field that holds
    a table (the jit cache key compares it, so equal tables share one compilation)."""

    def __init__(self, a):
        self.a = np.array(a, np.float64)
        self.a.setflags(write=False)
        self._digest = hashlib.sha1(repr(self.a.shape).encode() + self.a.tobytes()).hexdigest()

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other) -> bool:
        return isinstance(other, FrozenArray) and self._digest == other._digest

    def __repr__(self) -> str:
        return f"FrozenArray(shape={self.a.shape}, sha1={self._digest[:16]})"


def _tridiagonal(sub: np.ndarray, diag: np.ndarray, sup: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the tridiagonal system (Thomas algorithm) for rhs (n, k); sub[0], sup[-1] unused."""
    n = diag.size
    c, d = np.zeros(n), np.zeros_like(rhs)
    c[0], d[0] = sup[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        m = diag[i] - sub[i] * c[i - 1]
        c[i] = sup[i] / m if i < n - 1 else 0.0
        d[i] = (rhs[i] - sub[i] * d[i - 1]) / m
    x = np.zeros_like(rhs)
    x[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    return x


def _second_derivatives(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The natural cubic spline's second derivatives at the knots t (n,), values y (n, k)."""
    n, h = t.size, np.diff(t)
    sub, diag, sup, rhs = np.zeros(n), np.ones(n), np.zeros(n), np.zeros_like(y)
    sub[1:-1], diag[1:-1], sup[1:-1] = h[:-1], 2 * (h[:-1] + h[1:]), h[1:]
    rhs[1:-1] = 6 * ((y[2:] - y[1:-1]) / h[1:, None] - (y[1:-1] - y[:-2]) / h[:-1, None])
    return _tridiagonal(sub, diag, sup, rhs)


def natural_spline(y: np.ndarray, h: float) -> np.ndarray:
    """Coefficients (n - 1, 4, 3) of the natural cubic spline through y (n, 3) at spacing h:
    on interval i, y(t_i + s) = c0 + s (c1 + s (c2 + s c3)); C2 at every knot."""
    M = _second_derivatives(h * np.arange(y.shape[0]), y)
    b = (y[1:] - y[:-1]) / h - h * (2 * M[:-1] + M[1:]) / 6.0
    return np.stack([y[:-1], b, M[:-1] / 2.0, (M[1:] - M[:-1]) / (6.0 * h)], axis=1)


def _uneven_spline(t: np.ndarray, y: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """The natural cubic spline through uneven samples (t, y), evaluated at tq (numpy)."""
    M = _second_derivatives(t, y)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    h = (t[i + 1] - t[i])[:, None]
    a, b = (t[i + 1][:, None] - tq[:, None]) / h, (tq[:, None] - t[i][:, None]) / h
    return a * y[i] + b * y[i + 1] + ((a**3 - a) * M[i] + (b**3 - b) * M[i + 1]) * h**2 / 6.0


@static_dataclass
class Tabulated:
    """Reference angles tabulated against time (a manoeuvre from a CSV file) [s, rad].

    A natural cubic spline through samples at uniform spacing ``h`` from ``t0``:
    angles, rates and their higher derivatives are continuous (C2), so no step
    is a switch and ``breakpoints`` is empty. The interval is chosen by ``seg``
    as for the piecewise references. ``from_samples`` builds one from (possibly
    uneven) samples. The table is static: a new manoeuvre compiles once.
    """

    coef: FrozenArray = static_field(None)  # (n - 1, 4, 3) spline coefficients
    t0: float = static_field(0.0)
    h: float = static_field(0.01)

    @classmethod
    def from_samples(cls, t, angles) -> Tabulated:
        """The spline through (t (n,), angles (n, 3)); uneven samples are first resampled by
        the spline through them, at about their median spacing (the span divided evenly)."""
        t, y = np.asarray(t, np.float64), np.asarray(angles, np.float64)
        span = float(t[-1] - t[0])
        n = int(round(span / float(np.median(np.diff(t))))) + 1
        h = span / (n - 1)
        if not np.allclose(np.diff(t), h, rtol=1e-6, atol=1e-9):
            y = _uneven_spline(t, y, np.minimum(t[0] + h * np.arange(n), t[-1]))
        return cls(FrozenArray(natural_spline(y, h)), float(t[0]), h)

    @property
    def t_end(self) -> float:
        return self.t0 + self.h * self.coef.a.shape[0]

    def __call__(self, t, seg) -> RefSample:
        coef = jnp.asarray(self.coef.a, jnp.result_type(t))
        i = jnp.clip(jnp.floor((seg - self.t0) / self.h).astype(jnp.int32), 0, coef.shape[0] - 1)
        s = t - (self.t0 + i.astype(coef.dtype) * self.h)
        c0, c1, c2, c3 = coef[i]
        x1d = c0 + s * (c1 + s * (c2 + s * c3))
        x1d_dot = c1 + s * (2.0 * c2 + 3.0 * s * c3)
        return RefSample(x1d, x1d_dot)

    def breakpoints(self) -> tuple[float, ...]:
        return ()
