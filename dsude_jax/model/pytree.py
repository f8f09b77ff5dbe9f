"""Frozen dataclasses as pytrees whose static fields are metadata (fixed under jit), not leaves."""

from __future__ import annotations

import dataclasses

import jax


def static_dataclass(cls):
    """Frozen dataclass registered as a pytree; fields marked static (``static_field``) are metadata."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def static_field(default):
    """A dataclass field that is pytree metadata (static under jit), not a leaf."""
    return dataclasses.field(default=default, metadata=dict(static=True))
