"""sin and cos of one argument together, in float32 several times as fast as XLA's CPU sin and cos.

Why hand-written: the Euler kinematics (1) need sin and cos of roll and pitch
at every Runge-Kutta stage, 16 evaluations per sample and step, and XLA's CPU
sine and cosine cost a large share of the forward pass at a few hundred
samples. ``python benchmarks/dev/trig_cost.py --gradient --seconds 8 --batches 1
4 16 32 64 128 256`` times the two alternating in one process: ``sincos`` wins
from a few tens of samples per call on, XLA's functions below that, so the
rollout chooses by batch size (``scenario.FAST_TRIG_FROM``, ``sin_cos``).
``tests/test_trig.py`` holds ``sincos`` to the float64 values; the two agree to
within an ulp.

The scheme is the classic one of Cephes' ``sinf``/``cosf``: reduce x by the
nearest multiple q of pi/2, with pi/2 split in three parts so that the first
two products are exact (Cody and Waite), then evaluate the minimax
polynomials of sin and cos on the remainder |z| <= pi/4 and pick and sign
them by the quadrant q mod 4. Both functions share the reduction. Absolute
error below 1e-7 (under one unit in the last place at 1) for |x| up to 1e5;
beyond that, where only a diverged sample goes, the reduction loses digits
but the values stay bounded (the remainder is clipped). NaN and +-inf give NaN,
as jnp.sin does.

float64 (the verification dtype) uses ``jnp.sin`` and ``jnp.cos``: these
polynomials are float32's. The derivative is exact by construction, d sin = cos
dx and d cos = -sin dx, from the same pair (a custom JVP), not the derivative of
the polynomials.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# pi/2 = PIO2_1 + PIO2_2 + PIO2_3; PIO2_1 has 8 significant bits and PIO2_2 11,
# so q * PIO2_1 and q * PIO2_2 are exact in float32 for |q| < 2^13.
PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
# Cephes sinf / cosf minimax coefficients on [-pi/4, pi/4].
SIN = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
COS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
# The float32 quotient x * 2/pi can round q one off near a quadrant boundary,
# leaving |z| a little above pi/4 (1.2e-6 at |x| = 68); the polynomials are
# still accurate there. The clip only bounds the remainder for huge |x|.
Z_MAX = 0.8


@jax.custom_jvp
def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(sin x, cos x), elementwise."""
    if jnp.result_type(x) != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    q = jnp.floor(x * np.float32(2.0 / np.pi) + 0.5)  # floor(. + 0.5): jnp.round was slower on CPU
    z = ((x - q * PIO2[0]) - q * PIO2[1]) - q * PIO2[2]
    z = jnp.clip(z, -Z_MAX, Z_MAX)
    zz = z * z
    s = z + z * zz * (SIN[0] + zz * (SIN[1] + zz * SIN[2]))
    c = 1.0 - 0.5 * zz + zz * zz * (COS[0] + zz * (COS[1] + zz * COS[2]))
    quadrant = q - 4.0 * jnp.floor(q * 0.25)  # q mod 4, exact
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    sin = jnp.where(quadrant >= 2.0, -sin, sin)
    cos = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos)
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin_cos(x: jax.Array, fast: bool) -> tuple[jax.Array, jax.Array]:
    """(sin x, cos x) by ``sincos`` if ``fast`` (static), else by XLA's own functions."""
    return sincos(x) if fast else (jnp.sin(x), jnp.cos(x))
