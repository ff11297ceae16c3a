"""A policy's memory: its last k observations and the k - 1 actions between them, as one input.

The paper's policy sees one noisy observation, so it cannot tell its own buoyancy bias, trim or
the wind from what it sees now; the paper names memory as future work. With `k` > 1 the network's input is the
stack (newest first)

    [o_t, o_(t-1), ..., o_(t-k+1), a_(t-1), ..., a_(t-k+1)]

of `k` observations (10 values each, `env.OBS_NAMES`) and the one-hot `num_actions` discrete
actions taken between them. An episode starts with its first observation repeated k times and
no action (zeros). `k` = 1 is the observation alone, today's policy, unchanged.

A recurrent core (`--core gru`) reads the same stack as a sequence, oldest first (`sequence`).

Written once for any array module (`xp` is `numpy` or `jax.numpy`): the trainer (`train.qrdqn`),
the JAX controller (`controllers.ActionController`) and the numpy `NumpyPolicy` build the same
stack, so a policy sees on the blimp what it was trained on. numpy only: no JAX import here.
"""

from __future__ import annotations

from typing import Any


def input_size(obs_stack: int, num_actions: int, obs_size: int = 10) -> int:
    """The stacked input's length: k observations and k - 1 one-hot actions."""
    return obs_stack * obs_size + (obs_stack - 1) * num_actions


def start(obs: Any, obs_stack: int, num_actions: int, xp: Any) -> Any:
    """The stack of an episode's first observation `obs` (..., obs_size): repeated k times, no actions."""
    if obs_stack == 1:
        return obs
    no_actions = xp.zeros(obs.shape[:-1] + ((obs_stack - 1) * num_actions,), obs.dtype)
    return xp.concatenate([obs] * obs_stack + [no_actions], axis=-1)


def push(stack: Any, obs: Any, action: Any, obs_stack: int, num_actions: int, xp: Any) -> Any:
    """The stack one step on: the new observation `obs` (..., obs_size) in front, the discrete
    `action` (...) that led to it first among the actions; the oldest of each drops out."""
    if obs_stack == 1:
        return obs
    size = obs.shape[-1]
    one_hot = (xp.arange(num_actions) == xp.asarray(action)[..., None]).astype(obs.dtype)
    older_obs = stack[..., : size * (obs_stack - 1)]
    older_actions = stack[..., size * obs_stack : size * obs_stack + num_actions * (obs_stack - 2)]
    return xp.concatenate([obs, older_obs, one_hot, older_actions], axis=-1)


def sequence(stack: Any, obs_stack: int, num_actions: int, xp: Any, obs_size: int = 10) -> Any:
    """The stack (..., input_size) as the sequence a recurrent core reads, oldest first: (..., k,
    obs_size + num_actions), step j the observation o_(t-k+1+j) and the one-hot action that led to it
    (zeros for the oldest, whose action the stack no longer holds)."""
    # newest first
    observations = [stack[..., obs_size * i : obs_size * (i + 1)] for i in range(obs_stack)]
    base = obs_size * obs_stack
    actions = [
        stack[..., base + num_actions * i : base + num_actions * (i + 1)] for i in range(obs_stack - 1)
    ]
    # before the oldest observation
    actions.append(xp.zeros(stack.shape[:-1] + (num_actions,), stack.dtype))
    steps = [xp.concatenate([o, a], axis=-1) for o, a in zip(observations, actions, strict=True)]
    return xp.stack(steps[::-1], axis=-2)
