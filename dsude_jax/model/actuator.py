"""First-order-plus-dead-time actuator, eqs. (5)-(7), and the dead-time ring buffer.

    Ta tau_dot(t) = -tau(t) + sat(u_a(t - td)) + d_a,   |tau_dot| <= rate_limit

``sat`` clips the command to +-u_limit (the torque a motor set can deliver)
and the output's slew rate is clipped to +-rate_limit; both default to inf,
the paper's unlimited actuator, where the clips do nothing.

The delay is exact, not a Pade approximation. With td an integer number N of
steps, the delayed command over step n is the command over step n - N. The
ring buffer stores, for each past step, the command at every Runge-Kutta stage
of that step; stage k of the current step reads stage k of the step N back.
That is the method of steps with the same Runge-Kutta scheme applied to the
past interval, so the delayed input carries no interpolation error and the
scheme keeps its order (docs/model.md section 6 shows what interpolation costs
when the command jumps on the grid).

Buffer layout: ``hist[slot, stage, channel]`` with ``L`` slots, the batch's
largest delay in steps (or more). Each sample, and each channel, reads at its
own offset N, so td may differ inside one batch. Slots never written hold
zero, which is the paper's assumption that the command before t = 0 is zero.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class ActuatorParams(NamedTuple):
    Ta: jax.Array  # actuator time constant [s], (3,)
    td: jax.Array  # actuator dead time [s], (3,), an integer multiple of dt
    d_a: jax.Array  # actuator disturbance torque [N m], (3,)
    u_limit: jax.Array  # command saturation |u_a| <= u_limit [N m], (3,); inf = none
    rate_limit: jax.Array  # output slew limit |tau_dot| <= rate_limit [N m/s], (3,); inf = none


def torque_rate(Ta: jax.Array, tau: jax.Array, u_delayed: jax.Array, d_a, u_limit=None, rate_limit=None) -> jax.Array:
    """Eq. (5): tau_dot of the first-order lag driven by the delayed (saturated) command."""
    if u_limit is not None:
        u_delayed = jnp.clip(u_delayed, -u_limit, u_limit)
    rate = (-tau + u_delayed + d_a) / Ta
    return rate if rate_limit is None else jnp.clip(rate, -rate_limit, rate_limit)


def delay_steps(td: jax.Array, dt: float) -> jax.Array:
    """Dead time in whole steps (td / dt is checked to be integral before tracing)."""
    return jnp.round(td / dt).astype(jnp.int32)


def ring_slots(n_max: int) -> int:
    """Ring-buffer length for dead times of up to ``n_max`` steps: the next power of two
    (at least 1), so that buffers sized from different batches mostly coincide and
    share one compilation."""
    return 1 << (max(int(n_max), 1) - 1).bit_length()


def delay_init(slots: int, stages: int, dtype) -> jax.Array:
    """An all-zero history: the command before t = 0 is zero."""
    return jnp.zeros((slots, stages, 3), dtype)


def delay_read(hist: jax.Array, n, N: jax.Array, forward_only: bool = False) -> jax.Array:
    """Stage commands of step ``n - N`` per channel, shape (stages, 3).

    For n < N the slot ``(n - N) mod L`` has not been written yet and reads zero.
    For N = 0 this returns a stale slot; the caller substitutes the current
    stage's own command. ``forward_only`` (static): the read is differentiated in
    forward mode only, so its tangent can be the plain gather, one slot per channel,
    instead of the one-hot sum over every slot that reverse mode wants (``_read``);
    a tangent pushed through the whole buffer every step (``rollout.lyapunov``)
    would otherwise cost the buffer's length per step.
    """
    idx = jnp.mod(n - N, hist.shape[0])
    return _gather(hist, idx) if forward_only else _read(hist, idx)


def _gather(hist, idx):
    return hist[idx, :, jnp.arange(3)].T


_read = jax.custom_jvp(_gather)


@_read.defjvp
def _read_jvp(primals, tangents):
    # The read is a gather (one slot per channel), whose transpose in reverse mode
    # is a scatter, which would keep the gradient's backward walk (adjoint) out
    # of XLA CPU's one-kernel loops (devices.use_cpu_loop_kernels). The same
    # tangent as a one-hot sum over the few slots (exact: one term is nonzero)
    # transposes to a broadcast: with the loop kernels on, the gradient at batch
    # 256 takes about half the time it takes with the plain gather.
    hist, idx = primals
    d_hist, _ = tangents
    onehot = (jnp.arange(hist.shape[0])[:, None] == idx[None, :]).astype(d_hist.dtype)  # (slots, 3)
    return _gather(hist, idx), jnp.einsum("sc,skc->kc", onehot, d_hist)


def delay_write(hist: jax.Array, n, u_stages: jax.Array, recorded: bool = False) -> jax.Array:
    """Store step n's stage commands (stages, 3) in slot n mod L.

    ``recorded`` (static): reverse mode through the loop that runs this step
    records its residuals JAX's way, about 150 arrays per step written one by
    one (``simulate``, or ``evaluate`` under ``jax.checkpoint``). Same values
    either way; the flag only steers XLA's CPU compiler, which builds a small
    while loop into one kernel (``devices.use_cpu_loop_kernels``) unless the
    loop holds a scatter, and that form is slow for a loop writing several
    per-step outputs. With ``recorded`` the write differentiates through
    ``_write``, whose tangent slot comes out of a scatter that reverse mode
    computes in that recording loop, keeping it kernel by kernel, while the
    forward loop stays free to be one kernel (without it, the gradient of the
    RMS through ``simulate`` saving every step is two orders of magnitude
    slower). ``evaluate``'s own reverse mode (``adjoint``) needs none of this.
    ``benchmarks/dev/cpu_loops.py`` times these calls with the option off and on.
    """
    slot = delay_slot(hist.shape[0], n)
    return _write(hist, slot, u_stages) if recorded else _put(hist, slot, u_stages)


def delay_slot(slots: int, n):
    """The slot step n writes (and the only one it changes)."""
    return jnp.mod(n, slots)


def _through_scatter(i):
    """The integer scalar ``i``, computed by a scatter (see ``delay_write``)."""
    return jnp.zeros(3, i.dtype).at[jnp.arange(3)].set(jnp.broadcast_to(i, (3,)), unique_indices=True)[0]


def _put(hist, slot, u_stages):
    return jax.lax.dynamic_update_index_in_dim(hist, u_stages, slot, axis=0)


_write = jax.custom_jvp(_put)


@_write.defjvp
def _write_jvp(primals, tangents):
    # The primal stays a plain in-place write; only the tangent's slot goes
    # through the scatter (see delay_write).
    hist, slot, u_stages = primals
    d_hist, _, d_u = tangents
    return _put(hist, slot, u_stages), _put(d_hist, _through_scatter(slot), d_u)
