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

Stream layout: ``fold_in(key, m + 1)`` gives period m's (3, 3) standard normals,
rows n_Theta, n_omega and the OU increment (for m = 0: eta_0 / sigma_tau).

The values for the coming step travel in the scan carry, drawn once at the end
of the step before: drawn inside the step instead, XLA's CPU fusion appeared to
recompute them for every Runge-Kutta stage that read them, and moving them to
the carry made noisy runs faster (measured during development). What
remains is threefry itself: nine normals per step cost about as much as the
RK4 step (benchmarks/noise_cost.py).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class NoiseParams(NamedTuple):
    Theta: jax.Array  # angle measurement noise, std per sample [rad], (3,)
    omega: jax.Array  # rate measurement noise, std per sample [rad/s], (3,)
    tau: jax.Array  # band-limited disturbance torque, stationary std [N m], (3,)
    tau_tc: jax.Array  # its correlation time [s], (3,)


def _key(key_data: jax.Array):
    return jax.random.wrap_key_data(key_data)


def init(p: NoiseParams, key_data: jax.Array) -> jax.Array:
    """The random inputs over period 0, (3, 3): rows n_Theta, n_omega, eta_0 (stationary law)."""
    z = jax.random.normal(jax.random.fold_in(_key(key_data), 1), (3, 3), p.tau.dtype)
    return jnp.stack([p.Theta * z[0], p.omega * z[1], p.tau * z[2]])


def advance(p: NoiseParams, key_data: jax.Array, n_next, nz: jax.Array, dt: float, every: int) -> jax.Array:
    """The random inputs over step ``n_next``: redrawn when it starts a period, else ``nz`` held.

    ``n_next`` is the scan's step counter, the same for every sample of a batch,
    so under vmap ``lax.cond`` stays a real branch and the draw is skipped
    inside a period.
    """

    def redraw(nz):
        m = n_next // every
        z = jax.random.normal(jax.random.fold_in(_key(key_data), m + 1), (3, 3), p.tau.dtype)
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
        return jax.random.key_data(jax.random.key(seed))
    return jax.vmap(lambda s: jax.random.key_data(jax.random.key(s)))(seed)
