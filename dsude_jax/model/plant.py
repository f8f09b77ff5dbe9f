"""Quadrotor attitude plant, eqs. (1)-(3): Z-Y-X Euler kinematics and rigid-body rates.

One airframe, three channels; everything is a (3,) vector in channel order
(roll, pitch, yaw). Batching happens once, in the rollout.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .trig import sin_cos

# [rad] the Euler-angle model's domain: eq. (1)'s tan(theta) and 1/cos(theta) are clipped at this
# pitch, and a run that reaches it has left the model (metrics.LEFT_DOMAIN).
THETA_LIMIT = math.radians(85.0)


class Disturbance(NamedTuple):
    """External disturbance torque ``tau_d(t) = const + amp sin(2 pi freq t + phase)`` [N m].

    The paper uses a constant (amp = 0). All fields are (3,) and traced: changing
    them never recompiles, except that switching the sinusoid on (amp from all
    zero to nonzero) compiles once, because a constant torque skips its
    trigonometry (``Static.sinusoid``).
    """

    const: jax.Array  # constant part [N m]
    amp: jax.Array  # sinusoid amplitude [N m]
    freq: jax.Array  # sinusoid frequency [Hz]
    phase: jax.Array  # sinusoid phase [rad]

    def __call__(self, t) -> jax.Array:
        return self.const + self.amp * jnp.sin(2.0 * jnp.pi * self.freq * t + self.phase)

    def rotations(self, offsets) -> tuple[jax.Array, jax.Array]:
        """cos and sin of 2 pi freq dt_k for time offsets dt_k, each (len(offsets), 3).

        They carry the sinusoid from a step's start to its stage times (``at_offsets``)
        and depend on the parameters only, so the rollout computes them once, not per step.
        """
        a = 2.0 * jnp.pi * self.freq[None, :] * jnp.asarray(offsets, self.freq.dtype)[:, None]
        return jnp.cos(a), jnp.sin(a)

    def phasor(self, t, fast_trig: bool = False) -> jax.Array:
        """sin and cos of the sinusoid's argument at t, (2, 3), whole cycles taken out first.

        Why the reduction: with the argument growing to 2 pi freq T (250 rad
        for 2 Hz over 20 s) XLA's CPU sine spends most of its time reducing
        it, about 2.5x its cost near zero (``trig.sincos`` reduces cheaply
        itself). It loses nothing: freq t
        carries the same float error as the radian argument did. ``fast_trig``
        (static): ``trig.sin_cos``.
        """
        cycles = self.freq * t + self.phase / (2.0 * jnp.pi)
        arg = 2.0 * jnp.pi * (cycles - jnp.floor(cycles))  # floor: jnp.round was slower on CPU
        return jnp.stack(sin_cos(arg, fast_trig))

    def at_offsets(self, phasor: jax.Array, rot: tuple[jax.Array, jax.Array]) -> jax.Array:
        """tau_d(t + dt_k) for every offset of ``rot``, (len(offsets), 3), from ``phasor(t)``
        by angle addition: no trigonometry per stage."""
        cos_k, sin_k = rot
        return self.const[None] + self.amp[None] * (phasor[0][None] * cos_k + phasor[1][None] * sin_k)


class PlantParams(NamedTuple):
    J: jax.Array  # principal moments of inertia (Jx, Jy, Jz) [kg m^2]
    tau_d: Disturbance  # external disturbance torque [N m]


class PlantState(NamedTuple):
    Theta: jax.Array  # Euler angles (phi, theta, psi) [rad]
    omega: jax.Array  # body rates (p, q, r) [rad/s]
    tau: jax.Array  # actuator output torques [N m]


def euler_rates(Theta: jax.Array, omega: jax.Array, theta_limit: float, fast_trig: bool = False) -> jax.Array:
    """Eq. (1): Theta_dot from body rates; ``fast_trig`` (static): see ``trig.sin_cos``.

    ``tan(theta)`` and ``1/cos(theta)`` are singular at +-90 deg. The pitch fed
    to them is clipped at ``theta_limit`` so a sample that leaves the model's
    domain stays finite (it is flagged and frozen by the rollout); inside the
    domain the clip does nothing.
    """
    phi, theta = Theta[0], jnp.clip(Theta[1], -theta_limit, theta_limit)
    p, q, r = omega[0], omega[1], omega[2]
    sphi, cphi = sin_cos(phi, fast_trig)
    stheta, ctheta = sin_cos(theta, fast_trig)
    a = q * sphi + r * cphi
    sec = 1.0 / ctheta
    return jnp.stack([p + a * stheta * sec, q * cphi - r * sphi, a * sec])


def body_rates_dot(params: PlantParams, omega: jax.Array, tau: jax.Array, tau_ext: jax.Array) -> jax.Array:
    """Eq. (2): rigid-body rotational dynamics with gyroscopic coupling.

    ``tau_ext`` is the external torque at this instant [N m]: ``params.tau_d``
    at the stage time (the rollout evaluates it once per step for all stages,
    see ``Disturbance.at_offsets``) plus the random band-limited torque of ``noise``.
    """
    return (tau + gyroscopic(params.J, omega) + tau_ext) / params.J


def gyroscopic(J: jax.Array, omega: jax.Array) -> jax.Array:
    """Eq. (2)'s coupling torque of the body rates, ((Jy - Jz) q r, (Jz - Jx) p r, (Jx - Jy) p q) [N m]."""
    p, q, r = omega[0], omega[1], omega[2]
    return jnp.stack([(J[1] - J[2]) * q * r, (J[2] - J[0]) * p * r, (J[0] - J[1]) * p * q])
