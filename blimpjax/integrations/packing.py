"""A pytree packed into one flat array per dtype, and back, inside `jit`: how the gym envs
(`blimpjax.integrations.gym`) keep the brax `State` on the device."""

from __future__ import annotations

from typing import Any

import numpy as np


class PackedLayout:
    """Packs a pytree (a brax `State`) into one flat array per dtype (and back) inside jit.

    Passing the 76-leaf state to a jitted function costs ~1.5 us per leaf, and unflattening it on
    the host runs `BlimpParams` validation (~0.6 ms); a handful of flat arrays costs neither.
    Packing moves data only, so the numbers are bit-identical to `BlimpEnv.step`'s.
    """

    def __init__(self, example: Any):
        import jax

        leaves, self.treedef = jax.tree.flatten(example)
        self.dtypes = tuple(dict.fromkeys(np.dtype(leaf.dtype) for leaf in leaves))
        self.slots = []  # (group, offset, size, shape) per leaf
        offsets = dict.fromkeys(self.dtypes, 0)
        for leaf in leaves:
            dtype, size = np.dtype(leaf.dtype), int(np.prod(leaf.shape, dtype=np.int64))
            self.slots.append((self.dtypes.index(dtype), offsets[dtype], size, tuple(leaf.shape)))
            offsets[dtype] += size

    def pack(self, tree: Any, batch_ndim: int = 0) -> tuple:
        import jax
        import jax.numpy as jnp

        leaves = jax.tree.leaves(tree)
        groups: list[list] = [[] for _ in self.dtypes]
        for leaf, (group, _, _, _) in zip(leaves, self.slots, strict=True):
            groups[group].append(jnp.reshape(leaf, (*leaf.shape[:batch_ndim], -1)))
        return tuple(jnp.concatenate(g, axis=-1) for g in groups)

    def unpack(self, arrays: tuple) -> Any:
        import jax

        leaves = []
        for group, offset, size, shape in self.slots:
            flat = arrays[group][..., offset : offset + size]
            leaves.append(flat.reshape(*flat.shape[:-1], *shape))
        return jax.tree.unflatten(self.treedef, leaves)
