"""A reward applied to flights already flown: what `reward_terms` reads of every step, recorded once, so
that any reward configuration's return is computed without flying again.

    samples = rollout(env, controller, state, steps, record_step)[1]   # (steps,) per leaf
    rewards = step_rewards(config, samples, start)                     # (steps,) under `config`

`eval.score.reward_check` ranks controllers by it, and `train.qrdqn`'s demonstrations (planner flights
flown once, shared by every member of a reward sweep) are rewarded by it under each member's own
reward. Under the reward the flight was flown with, it equals the env's own (tests/eval/test_reward_check.py).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.envs.blimp import State, reward_terms
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.time_to_go import time_to_go_s


def record_step(state: State, extra: Any = None, alive: jax.Array | float = 1.0) -> dict[str, jax.Array]:
    """What `reward_terms` reads of the step that ended in `state`, and the task's measures (a
    `blimpjax.envs.rollout.rollout` record)."""
    blimp, target = state.pipeline_state, state.info["target_ned"]
    m = state.metrics
    return {
        "obs": state.obs,
        "command": state.info["command"],
        "distance_m": m["distance_m"],
        "altitude_error_m": m["altitude_error_m"],
        "planar_m": jnp.sqrt(jnp.sum((target[:2] - blimp.position_ned[:2]) ** 2)),
        "crashed": m["crashed"],
        "time_to_go_s": m["time_to_go_s"],
        "inside": m["reward_success"] * (1.0 - m["crashed"]),
        "alive": jnp.asarray(alive, jnp.float32),
        "reward": state.reward,
    }


def record_start(state: State, success_radius_m: jax.Array | float) -> dict[str, jax.Array]:
    """What the first step's reward reads of the episode's first state: its distance and time to go."""
    blimp, target = state.pipeline_state, state.info["target_ned"]
    return {
        "start_distance_m": jnp.sqrt(jnp.sum((target - blimp.position_ned) ** 2)),
        "start_time_to_go_s": time_to_go_s(blimp, state.info["params"], target, success_radius_m)[0],
    }


def before_each_step(start: Any, after: Any) -> Any:
    """(..., steps): a recorded value before each step, from `record_start`'s value and `record_step`'s
    after each step (numpy in, numpy out; JAX in, JAX out)."""
    xp = jnp if isinstance(after, jax.Array) else np
    return xp.concatenate([xp.asarray(start)[..., None], after[..., :-1]], -1)


def step_rewards(config: EnvConfig, flight: dict[str, Any]) -> jax.Array:
    """(..., steps): every step's reward under `config` from recorded flights (`record_step` stacked over
    the last axis of steps, with `record_start`'s values), zero where the episode had ended."""
    step_s = config.ticks_per_step * config.dt
    distance, ttg = jnp.asarray(flight["distance_m"]), jnp.asarray(flight["time_to_go_s"])
    before = before_each_step(flight["start_distance_m"], distance)
    ttg_before = before_each_step(flight["start_time_to_go_s"], ttg)

    def one(obs, command, d, d_before, alt, planar, crashed, t_before, t_after):
        terms = reward_terms(
            config, obs, d, command, (d_before - d) / step_s, crashed > 0, alt, planar, (t_before, t_after)
        )
        return terms["reward"]

    flat = lambda x: jnp.reshape(jnp.asarray(x), (-1,) + jnp.shape(x)[distance.ndim :])  # noqa: E731
    args = (flight["obs"], flight["command"], distance, before, flight["altitude_error_m"])
    args += (flight["planar_m"], flight["crashed"], ttg_before, ttg)
    rewards = jax.vmap(one)(*[flat(x) for x in args]).reshape(distance.shape)
    return rewards * jnp.asarray(flight["alive"])
