"""adjoint.scan: same values and same gradients as reverse mode of a plain lax.scan."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsude_jax.sim import adjoint
from dsude_jax.sim.arrays import Packer

L = 5  # ring slots


def step(p, c, n):
    """A toy step with what the rollout's has: a ring buffer written one slot per step and
    read L steps back (the slot this step overwrites, as the actuator with slots = its
    delay in steps) and 2 steps back, an integer state, an integer parameter, a nonsmooth update."""
    x, ring, count, peak = c
    a, k = p["a"], p["k"]
    past = ring[jnp.mod(n - L, L)] + 0.5 * ring[jnp.mod(n - 2, L)]
    x_new = x + 0.01 * (-a * x + jnp.sin(past) + 0.1 * k)
    ring = ring.at[jnp.mod(n, L)].set(x_new * p["b"])
    count = count + (x_new[0] > 0).astype(jnp.int32)
    return x_new, ring, count, jnp.maximum(peak, jnp.abs(x_new))


RING = adjoint.Ring(
    split=lambda c: ((c[0], None, c[2], c[3]), c[1]),
    join=lambda rest, ring: (rest[0], ring, rest[2], rest[3]),
    slot=lambda n: jnp.mod(n, L),
)


def plain(p, c, n_steps):
    return jax.lax.scan(lambda c, n: (step(p, c, n), None), c, jnp.arange(n_steps, dtype=jnp.int32))[0]


def loss(run, p, x0):
    c0 = (x0, jnp.zeros((L, 2), x0.dtype), jnp.array(0, jnp.int32), jnp.zeros(2, x0.dtype))
    x, ring, count, peak = run(p, c0)
    return jnp.sum(x**2) + jnp.sum(ring * ring[::-1]) + jnp.sum(peak) + 1e-3 * count


@pytest.mark.parametrize("dtype", [jnp.float32, pytest.param(jnp.float64, marks=pytest.mark.x64)])
@pytest.mark.parametrize("chunk", [1, 6, 60])
def test_values_and_gradients_match_plain_scan(dtype, chunk):
    # Python scalars are weakly typed, so float32 stays float32 under x64 too
    p = dict(a=jnp.array([0.7, 1.3], dtype), b=jnp.array(0.9, dtype), k=jnp.array(3, jnp.int32))
    x0 = jnp.array([0.5, -0.2], dtype)
    ours = lambda p, c: adjoint.scan(step, p, c, 60, chunk, RING)
    ref = lambda p, c: plain(p, c, 60)
    np.testing.assert_array_equal(loss(ours, p, x0), loss(ref, p, x0))
    g_ours = jax.grad(lambda p, x0: loss(ours, p, x0), argnums=(0, 1), allow_int=True)(p, x0)
    g_ref = jax.grad(lambda p, x0: loss(ref, p, x0), argnums=(0, 1), allow_int=True)(p, x0)
    tol = 1e-6 if dtype == jnp.float32 else 1e-13
    for a, b in zip(jax.tree_util.tree_leaves(g_ours), jax.tree_util.tree_leaves(g_ref)):
        if a.dtype == jax.dtypes.float0:
            continue
        assert np.max(np.abs(np.asarray(b))) > 0
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)
    # batched: vmap over the initial state, shared parameters
    xs = jnp.stack([x0, -x0, 2 * x0])
    gb = jax.grad(lambda p: jnp.sum(jax.vmap(lambda x: loss(ours, p, x))(xs)), allow_int=True)(p)
    gr = jax.grad(lambda p: jnp.sum(jax.vmap(lambda x: loss(ref, p, x))(xs)), allow_int=True)(p)
    for k in ("a", "b"):
        np.testing.assert_allclose(gb[k], gr[k], rtol=tol, atol=tol)


@pytest.mark.x64  # a float64 array among the inputs
@pytest.mark.parametrize("row", [jnp.float32, jnp.float64])
def test_packer_round_trip_is_exact(row):
    arrays = [
        jnp.array([1.5, -2.25, 3e-8], jnp.float32),
        jnp.array([[7, -3], [2**31 - 1, -(2**31)]], jnp.int32),
        jnp.array(4_000_000_001, jnp.uint32),
        jnp.array([True, False]),
    ]
    packer = Packer.like(arrays, row)
    packed = packer.pack(arrays)
    assert packed.dtype == row and packed.shape == (packer.width,) == (3 + 4 + 1 + 2,)
    for a, b in zip(packer.unpack(packed), arrays):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    with pytest.raises(TypeError, match="float64 array does not fit a float32 row"):
        Packer.like([jnp.zeros(2, jnp.float64)], jnp.float32)
