"""Random inputs inside a rollout: sensor noise and a band-limited disturbance torque.

Both are generated on the step grid from a per-sample ``jax.random`` key, so a
run is a deterministic function of its key (same key, same noise, whatever the
batch, chunk or device it runs in) and stays differentiable in everything else.

- Sensor noise: the controller measures ``Theta + n_Theta`` and ``omega + n_omega``,
  each a fresh N(0, sigma^2) draw per step held over the step (a sensor sampled
  at 1/dt with zero-order hold, so all Runge-Kutta stages of a step see the
  same sample and the integrator keeps its order between samples). sigma is the
  standard deviation per sample; its spectral density therefore scales with dt.
- Disturbance torque: an Ornstein-Uhlenbeck process eta with stationary
  standard deviation ``sigma_tau`` and correlation time ``tc``,
  d eta = -eta / tc dt + sigma_tau sqrt(2 / tc) dW, advanced by its exact
  discretization eta_{n+1} = a eta_n + sigma_tau sqrt(1 - a^2) z, a = exp(-dt / tc),
  held over each step; eta_0 is drawn from the stationary law. Its spectrum is
  flat below 1 / (2 pi tc) Hz and falls off as 1/f^2 above.

Stream layout: ``fold_in(key, 0)`` gives eta_0; ``fold_in(key, n + 1)`` gives
step n's (3, 3) standard normals: rows n_Theta, n_omega, z.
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


def eta_init(p: NoiseParams, key_data: jax.Array) -> jax.Array:
    """eta_0 from the stationary law N(0, sigma_tau^2) [N m]."""
    z = jax.random.normal(jax.random.fold_in(_key(key_data), 0), (3,), p.tau.dtype)
    return p.tau * z


def draw(p: NoiseParams, key_data: jax.Array, n, eta: jax.Array, dt: float):
    """Step n's sensor noise (n_Theta, n_omega) and eta_{n+1}."""
    z = jax.random.normal(jax.random.fold_in(_key(key_data), n + 1), (3, 3), p.tau.dtype)
    a = jnp.exp(-dt / p.tau_tc)
    eta_next = a * eta + p.tau * jnp.sqrt(1.0 - a * a) * z[2]
    return p.Theta * z[0], p.omega * z[1], eta_next


def seed_key(seed) -> jax.Array:
    """Raw key data, (2,) uint32, from an integer seed (or (B, 2) from (B,) seeds)."""
    seed = jnp.asarray(seed)
    if seed.ndim == 0:
        return jax.random.key_data(jax.random.key(seed))
    return jax.vmap(lambda s: jax.random.key_data(jax.random.key(s)))(seed)
