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
    """Transitions stored as (slot, env): each iteration writes one slot for every env.

    The env axis is the one a multi-device trainer shards, so every device holds the rows of
    its own envs and writing never crosses devices.
    """

    data: Transition  # leaves with leading axes (slots, num_envs)
    position: jax.Array  # next slot to write
    size: jax.Array  # slots filled


def init(slots: int, num_envs: int, obs_size: int) -> Buffer:
    """An empty buffer of `slots * num_envs` transitions."""
    zeros = jnp.zeros
    data = Transition(
        obs=zeros((slots, num_envs, obs_size)),
        action=zeros((slots, num_envs), jnp.int32),
        reward=zeros((slots, num_envs)),
        next_obs=zeros((slots, num_envs, obs_size)),
        discount=zeros((slots, num_envs)),
    )
    return Buffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add(buffer: Buffer, batch: Transition, valid: jax.Array | bool = True) -> Buffer:
    """Write one transition per env (leading axis num_envs) into the slot at the ring position.

    With `valid` false the slot is written but neither counted nor advanced past, so the next
    add overwrites it and `sample` never sees it (used while an n-step window fills).
    """
    slots = buffer.data.reward.shape[0]
    data = jax.tree.map(
        lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x, buffer.position, 0), buffer.data, batch
    )
    step = jnp.where(valid, 1, 0)
    return Buffer(
        data=data, position=(buffer.position + step) % slots, size=jnp.minimum(buffer.size + step, slots)
    )


def sample_rows(
    buffer: Buffer, key: jax.Array, batch_size: int, num_envs: int
) -> tuple[jax.Array, jax.Array]:
    """The (slot, env) of each row `sample` draws with `key`: env counts over all `num_envs` envs."""
    rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size * num_envs, 1))
    return rows // num_envs, rows % num_envs


def sample(
    buffer: Buffer, key: jax.Array, batch_size: int, num_envs: int | None = None, env_offset=0
) -> Transition:
    """Uniform sample of filled rows (with replacement).

    Rows are drawn over all `num_envs` envs (default: the buffer's). When the env axis is
    sharded, each device holds envs `env_offset ..` of them, draws the same rows from the same
    key and fills only those of its own envs (the others are zeros): the sum over devices of
    their samples is the sample one device holding every env would draw.
    """
    num_envs = buffer.data.reward.shape[1] if num_envs is None else num_envs
    return gather_rows(buffer, *sample_rows(buffer, key, batch_size, num_envs), env_offset)


def gather_rows(buffer: Buffer, slot: jax.Array, env: jax.Array, env_offset=0) -> Transition:
    """The transitions at (slot, env) (`sample_rows`, env counted over all envs): this device's
    envs `env_offset ..` filled, the other rows zeros (see `sample`)."""
    local_envs = buffer.data.reward.shape[1]
    env = env - env_offset
    mine = (env >= 0) & (env < local_envs)
    env = jnp.clip(env, 0, local_envs - 1)

    def gather(store):
        picked = store[slot, env]
        return jnp.where(mine.reshape(mine.shape + (1,) * (picked.ndim - 1)), picked, jnp.zeros_like(picked))

    return jax.tree.map(gather, buffer.data)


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
