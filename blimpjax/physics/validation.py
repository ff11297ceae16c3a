"""Range checks for values a user gives (params, env config): clear errors at the source."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(value: Any) -> bool:
    """True for a number or array whose value is known here and now (not a tracer or a placeholder,
    nor an array of a multi-host run that spans other processes' devices)."""
    if isinstance(value, jax.Array) and not isinstance(value, jax.core.Tracer):
        return value.is_fully_addressable
    return not isinstance(value, jax.core.Tracer) and isinstance(
        value, (bool, int, float, np.ndarray, np.generic)
    )


def check_range(owner: str, name: str, value: Any, low: float, high: float) -> None:
    """Raise ValueError naming `owner.name` when a concrete value is non-finite or outside [low, high]."""
    if not is_concrete(value):
        return
    array = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{owner}.{name} must be finite, got {array.tolist()}")
    if np.any(array < low) or np.any(array > high):
        raise ValueError(f"{owner}.{name} must be in [{low}, {high}], got {array.tolist()}")


def coerce_sequences(obj: Any) -> None:
    """Lists and tuples given for numeric fields become float32 arrays (and so get validated)."""
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if field.metadata.get("pytree_node", True) and isinstance(value, (list, tuple)):
            object.__setattr__(obj, field.name, jnp.asarray(value, jnp.float32))
