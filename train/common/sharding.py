"""A stack of agents (a sweep's members), jitted, with each agent's envs sharded over a device mesh.

`make_train` gives `init(env_config, key)` and `update(env_config, runner)` for one agent, with
`update` written for `shard_map` over the mesh axis `AXIS` (one device is a mesh of one). Here
they are vmapped over the members and jitted with the training state placed by `specs`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

# The mesh axis the envs, the replay buffer and the batch are sharded over.
AXIS = "envs"


def on_env_axis(tree: Any, axis: int) -> Any:
    """Specs for a tree whose leaves have the member axis, then the env axis at `axis` of one agent's leaf."""
    return jax.tree.map(lambda _: P(*([None] * (axis + 1)), AXIS), tree)


def replicated(tree: Any) -> Any:
    return jax.tree.map(lambda _: P(), tree)


def compile_stack(
    init: Callable,
    update: Callable,
    specs: Callable[[Any], Any],
    example_config: Any,
    devices: list,
    donate: bool = True,
) -> tuple[Callable, Callable]:
    """`start(configs, keys)` builds one agent per member of the stacked `configs` and `keys`;
    `chunk(configs, runner)` runs `update` for every member. `specs(abstract_state)` says where
    each leaf of one agent's state goes; `chunk` donates the runner unless `donate` is false."""
    mesh = Mesh(np.array(devices), (AXIS,))
    abstract = jax.eval_shape(init, example_config, jax.ShapeDtypeStruct((2,), jnp.uint32))
    state_specs = specs(abstract)
    shardings = jax.tree.map(lambda spec: NamedSharding(mesh, spec), state_specs)
    whole = NamedSharding(mesh, P())
    v_init = jax.jit(jax.vmap(init), in_shardings=whole, out_shardings=shardings)
    sharded = jax.shard_map(
        jax.vmap(update),
        mesh=mesh,
        in_specs=(P(), state_specs),
        out_specs=(state_specs, P()),
        check_vma=False,
    )
    donated = 1 if donate else ()
    v_update = jax.jit(
        sharded, in_shardings=(whole, shardings), out_shardings=(shardings, whole), donate_argnums=donated
    )

    def host(tree):  # inputs that every process holds alike, placed by jit on every device
        return jax.tree.map(np.asarray, tree)

    def start(configs, keys):
        return v_init(host(configs), host(keys))

    def chunk(configs, runner):
        return v_update(host(configs), runner)

    return start, chunk


def to_host(tree: Any) -> Any:
    """Replicated (or single-device) arrays as numpy, on any process of a multi-host run."""
    return jax.tree.map(
        lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else np.asarray(x), tree
    )


def stack(trees: list) -> Any:
    """Trees of the same structure stacked leaf by leaf along a new first (member) axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)
