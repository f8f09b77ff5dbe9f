"""Random inputs inside a rollout: sensor noise and a band-limited disturbance torque.

Both are generated on the step grid from a per-sample ``jax.random`` key, so a
run is a deterministic function of its key (same key, same noise, whatever the
batch, chunk or device it runs in) and stays differentiable in everything else.

Everything is redrawn once per noise period P (``Scenario.noise_period``, a
multiple of dt; default dt) and held in between: the sensor's sample rate, not
the integrator's step, sets the realization, so one seed gives the same noise
at any dt. Draws change only on the step grid, so all Runge-Kutta stages of a
step see the same values and the integrator keeps its order between them.

- Sensor noise: the controller measures ``Theta + n_Theta`` and ``omega + n_omega``,
  each a fresh N(0, sigma^2) draw per period (zero-order hold). sigma is the
  standard deviation per sample.
- Disturbance torque: an Ornstein-Uhlenbeck process eta with stationary
  standard deviation ``sigma_tau`` and correlation time ``tc``,
  d eta = -eta / tc dt + sigma_tau sqrt(2 / tc) dW, advanced by its exact
  discretization eta_{m+1} = a eta_m + sigma_tau sqrt(1 - a^2) z, a = exp(-P / tc),
  held over each period; eta_0 is drawn from the stationary law. Its spectrum is
  flat below 1 / (2 pi tc) Hz and falls off as 1/f^2 above.

Stream layout: period m's nine standard normals come from the Threefry-2x32-20
counter-based generator (Random123; the hash behind ``jax.random``) keyed by the
sample's key data, five blocks with counters (m, j), j = 0..4, each block's two
32-bit words turned into two normals by Box-Muller (the tenth is unused): rows
n_Theta, n_omega and the OU increment (for m = 0: eta_0 / sigma_tau).
Uniforms carry 24 bits, u = ((w >> 8) + 1/2) 2^-24 in (0, 1), so the
Box-Muller radius reaches 5.89: the law is exact but for the radii beyond,
a tail of probability 2^-25 = 3e-8.

Why not ``jax.random.normal(fold_in(key, m), (3, 3))``: with JAX's partitionable
threefry it costs ten hashes (one per word plus the fold-in) and an erfinv per
normal, and these draws cost about as much as the RK4 step of the whole model.
The counter layout above needs five hashes of the same generator and no
erfinv: 2.2-2.5x cheaper per step (186 vs 413 and 184 vs 466 ns per sample
and step on one device here, two runs of benchmarks/dev/noise_cost.py).
tests/test_noise_limits.py checks the stream against an independent
pure-Python Threefry (with Random123's known-answer vectors), and its
moments, tails and correlations.

The values for the coming step travel in the scan carry, drawn once at the end
of the step before: drawn inside the step instead, XLA's CPU fusion recomputes
them for every Runge-Kutta stage that reads them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32

from .trig import sin_cos


class NoiseParams(NamedTuple):
    Theta: jax.Array  # angle measurement noise, std per sample [rad], (3,)
    omega: jax.Array  # rate measurement noise, std per sample [rad/s], (3,)
    tau: jax.Array  # band-limited disturbance torque, stationary std [N m], (3,)
    tau_tc: jax.Array  # its correlation time [s], (3,)


def normals(key_data: jax.Array, m, dtype, fast_trig: bool = False) -> jax.Array:
    """Period m's standard normals, (3, 3), from the sample's key data (see the stream layout above).

    ``fast_trig`` (static): Box-Muller's sin and cos from ``trig.sincos`` (see
    ``trig.sin_cos``); the draws then differ in the last bits only.
    """
    m = jnp.asarray(m, jnp.uint32)
    count = jnp.concatenate([jnp.broadcast_to(m, (5,)), jnp.arange(5, dtype=jnp.uint32)])
    w = threefry_2x32(key_data, count)  # words 0..4: first word of blocks 0..4; 5..9: second word
    u = ((w >> 8).astype(dtype) + 0.5) * 2.0**-24
    r = jnp.sqrt(-2.0 * jnp.log(u[:5]))
    a = (2.0 * math.pi) * u[5:]
    s, c = sin_cos(a, fast_trig)
    return jnp.concatenate([r * c, r * s])[:9].reshape(3, 3)


def init(p: NoiseParams, key_data: jax.Array, fast_trig: bool = False) -> jax.Array:
    """The random inputs over period 0, (3, 3): rows n_Theta, n_omega, eta_0 (stationary law)."""
    z = normals(key_data, 0, p.tau.dtype, fast_trig)
    return jnp.stack([p.Theta * z[0], p.omega * z[1], p.tau * z[2]])


def advance(
    p: NoiseParams, key_data: jax.Array, n_next, nz: jax.Array, dt: float, every: int, fast_trig: bool = False
) -> jax.Array:
    """The random inputs over step ``n_next``: redrawn when it starts a period, else ``nz`` held.

    ``n_next`` is the scan's step counter, the same for every sample of a batch,
    so under vmap ``lax.cond`` stays a real branch and the draw is skipped
    inside a period.
    """

    def redraw(nz):
        m = n_next // every
        z = normals(key_data, m, p.tau.dtype, fast_trig)
        a = jnp.exp(-(every * dt) / p.tau_tc)
        eta = a * nz[2] + p.tau * jnp.sqrt(1.0 - a * a) * z[2]
        return jnp.stack([p.Theta * z[0], p.omega * z[1], eta])

    if every == 1:
        return redraw(nz)
    return jax.lax.cond(n_next % every == 0, redraw, lambda nz: nz, nz)


def seed_key(seed) -> jax.Array:
    """Raw key data, (2,) uint32, from an integer seed (or (B, 2) from (B,) seeds)."""
    seed = jnp.asarray(seed)
    if seed.ndim == 0:
        return jax.random.key_data(jax.random.key(seed, impl="threefry2x32"))
    return jax.vmap(lambda s: jax.random.key_data(jax.random.key(s, impl="threefry2x32")))(seed)


def seed_key_host(seed) -> np.ndarray:
    """``seed_key`` of concrete seeds in [0, 2**32), computed with numpy.

    A threefry2x32 key from a 32-bit seed is the pair (high word, low word) =
    (0, seed). Built here without dispatching JAX ops, which ``prepare`` would
    pay on every call (see there); tests check it against ``seed_key``.
    """
    lo = np.asarray(seed, np.uint32)
    return np.stack([np.zeros_like(lo), lo], axis=-1)
