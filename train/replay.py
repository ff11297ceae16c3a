"""A replay buffer on device: a ring buffer in a pytree, filled num_envs transitions at a time."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (...,) int32
    reward: jax.Array  # (...,) discounted sum of the n rewards (n = 1: the step's reward)
    next_obs: jax.Array  # (..., obs_size): the true observation n steps on, also at truncation
    discount: jax.Array  # (...,) gamma^n, or 0.0 after a ground crash (no bootstrap)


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
        discount=zeros((capacity,)),
    )
    return Buffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add(buffer: Buffer, batch: Transition, valid: jax.Array | bool = True) -> Buffer:
    """Write a batch of transitions (leading axis n <= capacity) at the ring position.

    With `valid` false the rows are written but neither counted nor advanced past, so the next
    add overwrites them and `sample` never sees them (used while an n-step window fills).
    """
    capacity = buffer.data.reward.shape[0]
    n = batch.reward.shape[0]
    rows = (buffer.position + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda store, x: store.at[rows].set(x), buffer.data, batch)
    step = jnp.where(valid, n, 0)
    return Buffer(data=data, position=(buffer.position + step) % capacity, size=jnp.minimum(buffer.size + step, capacity))


def sample(buffer: Buffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample of filled rows (with replacement)."""
    rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda store: store[rows], buffer.data)


def n_step(window: Transition, done: jax.Array, gamma: float) -> Transition:
    """The n-step transition starting at the oldest of a window of n one-step transitions.

    `window` leaves have a leading time axis of n (oldest first), each one-step transition with
    `discount` = gamma * (1 - crashed); `done` (n, ...) marks steps that ended an episode. The
    return stops at the first step that ended an episode, and bootstraps from that step's true
    final observation (truncation) or not at all (crash). n = 1 is the one-step transition.
    """
    n = done.shape[0]
    # alive[k]: no episode ended in steps 0 .. k-1; stop[k] = 1 at the step the return stops at.
    # Written out over the (small) window: elementwise, no gather or cumulative product.
    alive = [jnp.ones_like(done[0])]
    for k in range(1, n):
        alive.append(alive[-1] * (1.0 - done[k - 1]))
    stop = [alive[k] - (alive[k + 1] if k + 1 < n else 0.0) for k in range(n)]
    expand = lambda w, x: w.reshape(w.shape + (1,) * (x.ndim - w.ndim))  # noqa: E731
    return Transition(
        obs=window.obs[0],
        action=window.action[0],
        reward=sum(alive[k] * gamma**k * window.reward[k] for k in range(n)),
        next_obs=sum(expand(stop[k], window.next_obs[k]) * window.next_obs[k] for k in range(n)),
        discount=sum(stop[k] * gamma**k * window.discount[k] for k in range(n)),
    )
