"""Input checks that run on concrete values before anything is traced or compiled.

Every traced parameter (gains and scenario fields) is per channel: a scalar
(same on all channels), a (3,) vector, or a batch (B, 3) / (B, 1). Errors name
the field and the allowed range.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


class DSUDEInputError(ValueError):
    """Bad input to a simulation; the message names the field and what is allowed."""


def is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def channels(value, name: str = "value"):
    """Broadcast a per-channel value to (3,) or (B, 3); refuse any other shape.

    A 1-D array of length B != 3 is refused rather than guessed at: with B = 3
    it would silently mean "per channel" instead of "batch".
    """
    if is_tracer(value):
        shape = value.shape
    else:
        try:
            value = np.asarray(value, dtype=np.float64) if not hasattr(value, "dtype") else value
        except (TypeError, ValueError):
            raise DSUDEInputError(f"{name}: expected a number or an array of numbers, got {value!r}") from None
        if not np.issubdtype(np.asarray(value).dtype, np.number):
            raise DSUDEInputError(f"{name}: expected a number or an array of numbers, got {value!r}")
        shape = np.shape(value)
    if shape == () or shape == (1,):
        target = (3,)
    elif shape == (3,):
        return value
    elif len(shape) == 2 and shape[1] in (1, 3):
        target = (shape[0], 3)
    else:
        raise DSUDEInputError(
            f"{name}: expected shape (), (3,) [per channel], (B, 3) or (B, 1) [batch of B], got {tuple(shape)}"
        )
    return (jnp if is_tracer(value) else np).broadcast_to(value, target)


def check_values(
    name: str, value, low: float, low_inclusive: bool, high: float = math.inf, what: str = "", allow_inf: bool = False
):
    """Finite (or +inf where allowed) and within (low, high] / [low, high]; skipped for traced values."""
    if is_tracer(value):
        return
    a = np.asarray(value, dtype=np.float64)
    bad = np.isnan(a) | (a == -np.inf) if allow_inf else ~np.isfinite(a)
    if np.any(bad):
        must = "must not be NaN or -inf" if allow_inf else "must be finite"
        raise DSUDEInputError(f"{name}: {must}, got {_show(a[bad])}")
    bad = (a < low) if low_inclusive else (a <= low)
    bad |= a > high
    if np.any(bad):
        lo = "[" if low_inclusive else "("
        rng = f"{lo}{low:g}, {high:g}]" if math.isfinite(high) else f"{lo}{low:g}, inf)"
        raise DSUDEInputError(f"{name}: allowed range {rng}{what}, got {_show(a[bad])}")


def on_grid(value, dt: float) -> np.ndarray:
    """Whether ``value`` is an integer multiple of dt, elementwise: within 1e-6 of the
    step count (relative, for counts above one). The one rule for "on the dt grid"."""
    a = np.asarray(value, dtype=np.float64) / dt
    return np.abs(a - np.round(a)) <= 1e-6 * np.maximum(1.0, np.abs(a))


def check_multiple(name: str, value, dt: float):
    """``value`` must be an integer multiple of dt (dead times, switch times)."""
    if is_tracer(value):
        return
    off = ~on_grid(value, dt)
    if np.any(off):
        raise DSUDEInputError(
            f"{name}: must be an integer multiple of dt = {dt:g} s (fractional delays are not "
            f"interpolated: that would cost accuracy at command jumps), got {_show(np.asarray(value)[off])}"
        )


def _show(a) -> str:
    """The offending values as given (each once, at full precision: 0.0437 is not "0.04")."""
    a = np.unique(np.ravel(a))
    s = ", ".join(repr(float(x)) for x in a[:4])
    return s + (f", ... ({a.size} values)" if a.size > 4 else "")
