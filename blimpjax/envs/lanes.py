"""Work that a batch of envs does only when one of its lanes needs it.

Under `jax.vmap` a `lax.cond` whose predicate differs between lanes becomes a select: both branches
run for every lane. `where_computed` keeps the branch a real conditional: its predicate is whether
*any* lane of the batch (of every enclosing `vmap`) needs the new value, so a step on which no env
needs it skips the work, and each lane still gets exactly what it would get on its own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


@jax.custom_batching.custom_vmap
def any_lane(flag: jax.Array) -> jax.Array:
    """`flag` for one env; under `vmap`, whether it holds in any lane of the batch (an unbatched bool).

    The batched value depends on the other lanes, so use it only where every lane's result is the same
    either way, as `where_computed` does.
    """
    return jnp.asarray(flag, jnp.bool_)


@any_lane.def_vmap
def _any_lane_batched(axis_size: int, in_batched: list[bool], flag: jax.Array) -> tuple[jax.Array, bool]:
    del axis_size
    if not in_batched[0]:
        return any_lane(flag), False
    # Calling itself: an enclosing vmap (seeds over envs) reduces its own axis too.
    return any_lane(jnp.any(flag)), False


def where(condition: jax.Array, new: Any, old: Any) -> Any:
    """`new` where `condition`, `old` elsewhere, leaf by leaf."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), new, old)


def where_computed(condition: jax.Array, compute: Callable[[], Any], old: Any) -> Any:
    """`compute()` where `condition`, `old` elsewhere; `compute` runs only if some lane needs it."""
    return jax.lax.cond(any_lane(condition), lambda: where(condition, compute(), old), lambda: old)
