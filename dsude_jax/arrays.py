"""Small array helpers whose derivatives matter for the cost of the gradient."""

from __future__ import annotations

import jax


def unstack(a: jax.Array) -> tuple[jax.Array, ...]:
    """``tuple(a)`` along the leading axis, by ``lax.split``.

    Same values as ``list(a)``, but reverse mode transposes a split into one
    concatenate of the pieces' cotangents, where indexing transposes each piece
    into a zero-padded copy of the whole array and then adds them up.
    """
    return tuple(x[0] for x in jax.lax.split(a, (1,) * a.shape[0]))
