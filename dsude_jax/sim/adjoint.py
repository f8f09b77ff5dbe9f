"""Reverse mode through the rollout's time scan: checkpointed chunks, a hand-written backward pass.

``scan(step, p, carry, n_steps, chunk, ring)`` is ``lax.scan`` of ``step(p, carry, n)``
over n = 0 .. n_steps - 1, returning the final carry. The forward pass is the
plain two-level scan. Its custom VJP keeps memory at O(n_steps / chunk + chunk)
carries, like ``jax.checkpoint`` on each chunk of a two-level scan, but decides
itself what is stored and how:

1. forward: run the chunks, storing each chunk's input carry (one packed row);
2. backward, chunk by chunk from the last: run the chunk again from its stored
   input, recording each step's input carry as one packed row; then walk the
   chunk's steps backwards, each one recomputing its step from the recorded
   carry and pulling the cotangent through it (``jax.vjp`` of one step).

Why not ``jax.checkpoint``: reverse mode of a checkpointed chunk records every
value the step's transpose needs, about 150 arrays per step, stacked one by one.
XLA's CPU compiler fuses those writes into multi-output fusions that it cannot
update in place once the loop is built into one kernel
(``devices.use_cpu_loop_kernels``): each step copied the whole recording, so
that loop had to stay kernel by kernel (slow) and took most of the gradient's
time. Here every loop writes at most one packed buffer per step, every loop
can be one kernel, which makes the gradient faster than ``jax.checkpoint``'s with
the loop kernels at every batch size measured (``benchmarks/gradients.py``). The
price is one more recomputation of each step inside the backward walk (about a third of the transpose's arithmetic,
``benchmarks/dev/gradient_hlo.py``), which makes this scheme the slower one
where the loops run kernel by kernel (``rollout.reverse_mode``).

``ring`` names the part of the carry that a step changes in one slot only (the
actuator's dead-time buffer, ``actuator``): instead of recording the whole
buffer every step, the recorder keeps the slot the step is about to overwrite
and the backward walk puts it back, recovering each step's buffer exactly.

Reverse mode only: forward-mode autodiff (``jax.jvp``, ``jax.jacfwd``) of a
custom VJP is refused by JAX; ``rollout.simulate`` has no custom rule and
supports both.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .arrays import Packer


class Ring(NamedTuple):
    """A part of the carry that step n changes at index ``slot(n)`` of its first axis only."""

    split: Callable  # carry -> (rest of the carry, buffer)
    join: Callable  # (rest, buffer) -> carry
    slot: Callable  # n -> the index step n writes


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


class _Parts(NamedTuple):
    """A pytree's leaves split into floats (differentiated) and the rest (integers, keys, flags)."""

    treedef: object
    is_float: tuple

    @staticmethod
    def of(tree):
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        mask = tuple(_is_float(x) for x in leaves)
        parts = _Parts(treedef, mask)
        return parts, [x for x, m in zip(leaves, mask) if m], [x for x, m in zip(leaves, mask) if not m]

    def split(self, tree):
        leaves = jax.tree_util.tree_leaves(tree)
        return [x for x, m in zip(leaves, self.is_float) if m], [x for x, m in zip(leaves, self.is_float) if not m]

    def merge(self, floats, others):
        f, o = iter(floats), iter(others)
        return jax.tree_util.tree_unflatten(self.treedef, [next(f) if m else next(o) for m in self.is_float])


def _zero_cotangents(shapes):
    """Cotangents of integer inputs (JAX's float0 zeros)."""
    return [np.zeros(s, jax.dtypes.float0) for s in shapes]


class _Layout(NamedTuple):
    """What the custom VJP needs to know about the pytrees, fixed at trace time."""

    p: _Parts
    c: _Parts
    ring: Ring
    chunk_row: Packer  # a chunk's input carry: its floats, then its other leaves
    rest: _Parts  # the carry without the ring buffer
    step_row: Packer  # a step's input carry: rest's floats, its other leaves, the ring slot


def scan(step: Callable, p, carry, n_steps: int, chunk: int, ring: Ring):
    """The carry after ``step(p, carry, n)`` for n = 0 .. n_steps - 1, differentiable in
    the floating-point leaves of ``p`` and ``carry`` (see the module docstring).

    ``chunk`` must divide ``n_steps``. ``step`` must return a carry of the
    same structure, dtypes and shapes.
    """
    ns = jnp.arange(n_steps, dtype=jnp.int32).reshape(-1, chunk)
    p_parts, p_f, p_o = _Parts.of(p)
    c_parts, c_f, c_o = _Parts.of(carry)
    rest, buf = ring.split(carry)
    r_parts, r_f, r_o = _Parts.of(rest)
    dtype = jnp.result_type(*c_f)
    layout = _Layout(
        p_parts,
        c_parts,
        ring,
        Packer.like(c_f + c_o, dtype),
        r_parts,
        Packer.like(r_f + r_o + [buf[0]], dtype),
    )
    c_f, c_o = _scan(step, layout, p_f, c_f, p_o, c_o, ns)
    return c_parts.merge(c_f, c_o)


def _run(step, lay: _Layout, p_f, p_o, c, ns):
    """Plain scan over the steps ``ns`` from the carry c = (floats, others)."""

    def body(c, n):
        out = step(lay.p.merge(p_f, p_o), lay.c.merge(*c), n)
        return tuple(lay.c.split(out)), None

    return jax.lax.scan(body, c, ns)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _scan(step, lay: _Layout, p_f, c_f, p_o, c_o, ns):
    def chunk(c, ns_k):
        return _run(step, lay, p_f, p_o, c, ns_k), None

    return jax.lax.scan(chunk, (c_f, c_o), ns)[0]


def _scan_fwd(step, lay: _Layout, p_f, c_f, p_o, c_o, ns):
    # Each chunk's input carry goes into one packed (n_chunks, width) buffer:
    # one in-place write per chunk (see the module docstring for why one).
    def chunk(state, xs):
        c, rows = state
        i, ns_k = xs
        rows = jax.lax.dynamic_update_index_in_dim(rows, lay.chunk_row.pack(c[0] + c[1]), i, axis=0)
        return (_run(step, lay, p_f, p_o, c, ns_k), rows), None

    n_chunks = ns.shape[0]
    rows = jnp.zeros((n_chunks, lay.chunk_row.width), lay.chunk_row.dtype)
    (c_end, rows), _ = jax.lax.scan(chunk, ((list(c_f), list(c_o)), rows), (jnp.arange(n_chunks), ns))
    return c_end, (p_f, p_o, rows, ns)


def _scan_bwd(step, lay: _Layout, res, g):
    p_f, p_o, rows, ns = res
    g_f, _ = g
    n_f = lay.c.is_float.count(True)
    n_rf = lay.rest.is_float.count(True)
    ring = lay.ring

    def step_f(p_f, c_f, c_o, n):
        """The float leaves of step n's output carry, as a function of the floats of p and the carry."""
        out = step(lay.p.merge(p_f, p_o), lay.c.merge(c_f, c_o), n)
        return lay.c.split(out)[0]

    # Run a chunk again from its input, recording each step's input carry
    # (without the ring buffer: the slot the step overwrites stands in for it).
    def record(c, n):
        carry = lay.c.merge(*c)
        rest, buf = ring.split(carry)
        r_f, r_o = lay.rest.split(rest)
        row = lay.step_row.pack(r_f + r_o + [buf[ring.slot(n)]])
        out = step(lay.p.merge(p_f, p_o), carry, n)
        return tuple(lay.c.split(out)), row

    # Walk a chunk's steps backwards: put back the slot the step overwrote,
    # rebuild its input carry, pull the cotangent through the step.
    def back(state, xs):
        g_c, g_p, buf = state
        row, n = xs
        vals = lay.step_row.unpack(row)
        buf = jax.lax.dynamic_update_index_in_dim(buf, vals[-1], ring.slot(n), axis=0)
        carry = ring.join(lay.rest.merge(vals[:n_rf], vals[n_rf:-1]), buf)
        c_f, c_o = lay.c.split(carry)
        _, pull = jax.vjp(lambda p_f, c_f: step_f(p_f, c_f, c_o, n), p_f, c_f)
        g_p_n, g_c = pull(g_c)
        return (g_c, [a + b for a, b in zip(g_p, g_p_n)], buf), None

    def chunk_back(state, xs):
        g_c, g_p = state
        row, ns_k = xs
        c = lay.chunk_row.unpack(row)
        c_end, steps = jax.lax.scan(record, (c[:n_f], c[n_f:]), ns_k)
        buf_end = ring.split(lay.c.merge(*c_end))[1]
        (g_c, g_p, _), _ = jax.lax.scan(back, (g_c, g_p, buf_end), (steps, ns_k), reverse=True)
        return (g_c, g_p), None

    g0 = [jnp.zeros_like(x) for x in p_f]
    (g_c, g_p), _ = jax.lax.scan(chunk_back, (list(g_f), g0), (rows, ns), reverse=True)
    p_o_zeros = _zero_cotangents([np.shape(x) for x in p_o])
    c_o_zeros = _zero_cotangents(lay.chunk_row.shapes[n_f:])
    return g_p, g_c, p_o_zeros, c_o_zeros, _zero_cotangents([ns.shape])[0]


_scan.defvjp(_scan_fwd, _scan_bwd)
