"""A replay buffer on device: a ring buffer in a pytree, filled num_envs transitions at a time."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (...,) int32
    reward: jax.Array  # (...,)
    next_obs: jax.Array  # (..., obs_size): the true next observation, also at truncation
    terminal: jax.Array  # (...,) 1.0 after a ground crash (no bootstrap), 0.0 otherwise


@struct.dataclass
class Buffer:
    data: Transition  # leaves with a leading axis of `capacity`
    position: jax.Array  # next row to write
    size: jax.Array  # rows filled


def init(capacity: int, obs_size: int) -> Buffer:
    zeros = jnp.zeros
    data = Transition(
        obs=zeros((capacity, obs_size)),
        action=zeros((capacity,), jnp.int32),
        reward=zeros((capacity,)),
        next_obs=zeros((capacity, obs_size)),
        terminal=zeros((capacity,)),
    )
    return Buffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add(buffer: Buffer, batch: Transition) -> Buffer:
    """Write a batch of transitions (leading axis n <= capacity) at the ring position."""
    capacity = buffer.data.reward.shape[0]
    n = batch.reward.shape[0]
    rows = (buffer.position + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda store, x: store.at[rows].set(x), buffer.data, batch)
    return Buffer(data=data, position=(buffer.position + n) % capacity, size=jnp.minimum(buffer.size + n, capacity))


def sample(buffer: Buffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample of filled rows (with replacement)."""
    rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda store: store[rows], buffer.data)
