"""Epsilon-greedy exploration and its temporally-extended form, ez-greedy (Dabney, Ostrovski and
Barreto, "Temporally-Extended epsilon-Greedy Exploration", ICLR 2021).

With `max_repeat` 1 this is plain epsilon-greedy: each step is random with probability epsilon.
With `max_repeat` > 1, a step that is not already repeating an action starts a random one with
probability epsilon and repeats it for n steps, n drawn from a zeta distribution
P(n) ~ n^-mu on 1 .. max_repeat (mu = 2: most repeats are short, some are long). A repeat ends
early when the episode ends. Why the blimp needs it: the paper preset descends only at full
thrust with the nose held down, commands that the actions change in small increments; single
random steps are a random walk around half thrust, where the blimp climbs, so plain
epsilon-greedy never shows the learner a descent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Repeat:
    """Per env: the random action being repeated and how many more steps it is repeated for."""

    action: jax.Array  # (num_envs,) int32
    left: jax.Array  # (num_envs,) int32, 0 = not repeating


def init(num_envs: int) -> Repeat:
    return Repeat(action=jnp.zeros((num_envs,), jnp.int32), left=jnp.zeros((num_envs,), jnp.int32))


def repeat_lengths(key: jax.Array, shape: tuple[int, ...], max_repeat: int, mu: float) -> jax.Array:
    """Durations n in 1 .. max_repeat with P(n) proportional to n^-mu."""
    n = jnp.arange(1, max_repeat + 1, dtype=jnp.float32)
    return 1 + jax.random.categorical(key, -mu * jnp.log(n), shape=shape).astype(jnp.int32)


def choose(
    greedy: jax.Array,
    repeat: Repeat,
    epsilon: jax.Array,
    keys: tuple[jax.Array, jax.Array, jax.Array],
    num_envs: int,
    num_actions: int,
    max_repeat: int,
    mu: float,
    mine=lambda x: x,
) -> tuple[jax.Array, Repeat]:
    """The actions to take (`greedy` where not exploring) and the repeat state after them.

    `keys` are the (explore, random action, duration) keys; every draw is made for all
    `num_envs` envs and cut to this device's with `mine`, so a run does not depend on the number
    of devices. With `max_repeat` 1 the duration key is unused: plain epsilon-greedy's draws."""
    k_explore, k_random, k_length = keys
    start = mine(jax.random.uniform(k_explore, (num_envs,))) < epsilon
    random_action = mine(jax.random.randint(k_random, (num_envs,), 0, num_actions)).astype(greedy.dtype)
    if max_repeat == 1:
        return jnp.where(start, random_action, greedy), repeat
    going = repeat.left > 0
    start = start & ~going
    length = mine(repeat_lengths(k_length, (num_envs,), max_repeat, mu))
    action = jnp.where(going, repeat.action.astype(greedy.dtype), jnp.where(start, random_action, greedy))
    left = jnp.where(going, repeat.left - 1, jnp.where(start, length - 1, 0))
    return action, Repeat(action=action.astype(jnp.int32), left=left.astype(jnp.int32))


def after_step(repeat: Repeat, done: jax.Array) -> Repeat:
    """A repeat does not outlive its episode."""
    return repeat.replace(left=jnp.where(done > 0, 0, repeat.left))
