"""Small array helpers: one packed row per step (loops as one kernel), padding a batch."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Packer(NamedTuple):
    """Packs a list of arrays (floats and integers) into one 1-D row of ``dtype`` and back.

    A loop that stacks one such row per step, rather than each array on its
    own, writes one buffer in place, which XLA's CPU one-kernel loops handle
    well (see ``devices.use_cpu_loop_kernels``; used by ``adjoint`` and by
    ``rollout.simulate``).

    Integers travel bit for bit when their width matches the row's; otherwise
    (int32 in a float64 row) as exact float values.
    """

    shapes: tuple
    dtypes: tuple
    dtype: object

    @staticmethod
    def like(arrays, dtype):
        dtype = jnp.dtype(dtype)
        dtypes = tuple(jnp.dtype(jnp.result_type(a)) for a in arrays)
        for d in dtypes:
            if d.itemsize > dtype.itemsize:  # would not survive the trip
                raise TypeError(f"Packer: a {d} array does not fit a {dtype} row")
        return Packer(tuple(np.shape(a) for a in arrays), dtypes, dtype)

    def _to(self, a):
        a = jnp.asarray(a)
        if a.dtype == self.dtype:
            return a
        if a.dtype == jnp.bool_:
            a = a.astype(jnp.int32)
        if a.dtype.itemsize == self.dtype.itemsize:
            return jax.lax.bitcast_convert_type(a, self.dtype)
        return a.astype(self.dtype)

    def _from(self, a, dtype):
        dtype = jnp.dtype(dtype)
        if dtype == self.dtype:
            return a
        if dtype == jnp.bool_:
            return self._from(a, jnp.int32).astype(jnp.bool_)
        if dtype.itemsize == self.dtype.itemsize:
            return jax.lax.bitcast_convert_type(a, dtype)
        return a.astype(dtype)

    @property
    def width(self) -> int:
        return int(sum(np.prod(s) for s in self.shapes))

    def pack(self, arrays):
        return jnp.concatenate([jnp.ravel(self._to(a)) for a in arrays])

    def unpack(self, row):
        sizes = [int(np.prod(s)) for s in self.shapes]
        offsets = np.cumsum([0] + sizes)
        return [
            self._from(row[o : o + n], d).reshape(s)
            for o, n, s, d in zip(offsets[:-1], sizes, self.shapes, self.dtypes)
        ]


def pad_rows(x, n: int):
    """``x`` with its last row repeated ``n`` more times along axis 0: padding a batch
    with a real sample, whose results are finite and cut off afterwards. numpy in,
    numpy out (on the host); a JAX array (a tracer, say) stays in JAX."""
    if n == 0:
        return x
    if isinstance(x, jax.Array):
        return jnp.concatenate([x, jnp.repeat(x[-1:], n, axis=0)])
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], n, axis=0)])
