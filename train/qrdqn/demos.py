"""Demonstrations: the privileged planner's flights, flown once before training and kept beside the
replay (DQfD's design, Hester et al. 2018, arXiv 1704.03732), `--demo-episodes N`.

The planner (`blimpjax.control.planner`) flies N training episodes in the agent's own discrete
actions, from the true state and the episode's conditions, which the agent does not see. Every
gradient step then draws `--demo-share` of its batch from these transitions, with DQfD's margin loss
on their actions (the teacher's `--teacher-margin`), the rest from the replay as before.

The flights do not depend on the reward: they are recorded once (`blimpjax.envs.reward_replay`),
cached on disk under `--runs-dir`/demos, keyed by everything that changes them, and every member of a
reward sweep rewards them with its own reward and discount, inside its own `init`.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.control.planner import Planner, PlannerSettings
from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.reward_replay import before_each_step, record_start, record_step, step_rewards
from blimpjax.onboard import memory
from train.qrdqn import replay

# The demonstrations' episodes come from PRNGKey(DEMO_KEY + --seed): not the evaluation's (10_000 + seed).
DEMO_KEY = 20_000
# what a flight depends on besides the reward: the cache's key
REWARD_FIELDS = (
    "w_success w_track w_act navigate_z navigate_l navigate_psi hover_z hover_l action_weight w_progress "
    "crash_penalty w_altitude_hold altitude_hold_scale_m altitude_hold_planar_m w_time_to_go shaping_gamma "
    "reward_clip reward_from_noisy_obs"
).split()


def fly(config: EnvConfig, settings: PlannerSettings, episodes: int, key: jax.Array) -> dict[str, Any]:
    """`episodes` planner flights from `key`: per episode and step the observation the decision read
    (`obs_before`), its action, and `record_step` of the step (numpy, (episodes, steps, ...))."""
    env = BlimpEnv(config.replace(auto_reset=False))
    planner = Planner(config, settings)

    def one(state):
        def body(carry, _):
            state, ctrl, alive = carry
            ctrl = planner.decide_state(ctrl, state)
            new, ctrl = env.step_with(state, planner, ctrl)
            new = jax.tree.map(lambda a, b: jnp.where(alive, a, b), new, state)  # an ended episode stays
            sample = record_step(new, None, alive) | {"obs_before": state.obs, "action": ctrl.decider.action}
            return (new, ctrl, alive & (new.done == 0.0)), sample

        start = (state, planner.init(state.pipeline_state), jnp.bool_(True))
        _, samples = jax.lax.scan(body, start, None, length=config.episode_steps)
        return samples | record_start(state, config.success_radius_m)

    flights = jax.jit(jax.vmap(one))(jax.vmap(env.reset)(jax.random.split(key, episodes)))
    return jax.tree.map(np.asarray, flights)


def cache_key(config: EnvConfig, settings: PlannerSettings, episodes: int, seed: int) -> str:
    """A short hash of what the flights depend on: the env's fields but the reward's, the planner's
    settings, the number of episodes and the seed."""
    fields = {}
    for name in EnvConfig.__dataclass_fields__:
        if name in REWARD_FIELDS:
            continue
        value = getattr(config, name)
        static = isinstance(value, bool | int | str)
        fields[name] = value if static else np.asarray(value, np.float32).tolist()  # as the env holds it
    text = json.dumps(
        {"env": fields, "planner": settings.__dict__, "episodes": episodes, "seed": seed}, sort_keys=True
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_or_fly(
    config: EnvConfig, settings: PlannerSettings, episodes: int, seed: int, cache_dir: Path | None
) -> dict[str, np.ndarray]:
    """The demonstrations' flights, from `cache_dir` where they were flown before (else flown, and saved
    there), with a progress line."""
    path = None if cache_dir is None else cache_dir / f"{cache_key(config, settings, episodes, seed)}.npz"
    if path is not None and path.is_file():
        with np.load(path) as data:
            flights = {k: data[k] for k in data.files}
        print(f"demonstrations: {episodes} planner episodes from {path}", flush=True)
        return flights
    print(
        f"demonstrations: flying {episodes} planner episodes ({settings.samples} sequences of "
        f"{settings.horizon} steps every {settings.every}) ...",
        flush=True,
    )
    started = time.perf_counter()
    flights = fly(config, settings, episodes, jax.random.PRNGKey(DEMO_KEY + seed))
    wall = time.perf_counter() - started
    reached = float(np.mean(np.max(flights["inside"] * flights["alive"], axis=1)))
    decisions = int(flights["alive"].sum())
    print(
        f"demonstrations: {decisions:,} decisions in {wall:.0f} s ({decisions / wall:,.0f}/s), the planner "
        f"reached {reached:.0%} of its targets",
        flush=True,
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".partial.npz")
        np.savez(partial, **flights)
        partial.replace(path)  # a cache file is whole or absent
    return flights


def valid_rows(flights: dict[str, np.ndarray], radius_m: float | None = None) -> np.ndarray:
    """The flat (episode * steps + step) indices of the steps flown (before an episode ended); with
    `radius_m`, only those whose decision was taken within that distance of the target."""
    keep = np.asarray(flights["alive"]) > 0
    if radius_m is not None:
        before = before_each_step(flights["start_distance_m"], np.asarray(flights["distance_m"]))
        keep &= before <= radius_m
    rows = np.flatnonzero(keep.reshape(-1))
    if rows.size == 0:
        raise ValueError(f"no demonstrated decision within --demo-radius-m {radius_m} of its target")
    return rows


def stacks(flights: dict[str, Any], obs_stack: int, num_actions: int) -> tuple[jax.Array, jax.Array]:
    """What a network with memory (`--obs-stack k`) reads before and after each demonstrated step,
    (E, T, input size) each: the stacks the trainer builds for its own envs (`blimpjax.onboard.memory`),
    an episode's first observation repeated k times and no action, then each step's observation and the
    planner's action pushed in. k = 1: the observations themselves."""
    before, after = jnp.asarray(flights["obs_before"]), jnp.asarray(flights["obs"])
    if obs_stack == 1:
        return before, after
    actions = jnp.asarray(flights["action"], jnp.int32)

    def body(stack, step):  # the stack a decision read, and the one its step ended on
        obs_after, action = step
        pushed = memory.push(stack, obs_after, action, obs_stack, num_actions, jnp)
        return pushed, (stack, pushed)

    first = memory.start(before[:, 0], obs_stack, num_actions, jnp)
    over_time = (jnp.swapaxes(after, 0, 1), jnp.swapaxes(actions, 0, 1))
    _, (read, ended) = jax.lax.scan(body, first, over_time)
    return jnp.swapaxes(read, 0, 1), jnp.swapaxes(ended, 0, 1)


def transitions(
    config: EnvConfig,
    flights: dict[str, Any],
    gamma: float,
    n: int,
    radius_m: float | None = None,
    obs_stack: int = 1,
) -> replay.Transition:
    """The demonstrations' n-step transitions under `config`'s reward (traceable in `config`), one row per
    step flown (within `radius_m` of the target, where given), as the trainer's replay holds them: the
    return stops at an episode's end and bootstraps from its last observation at the time limit, not
    after a crash. With `obs_stack` k > 1 each row holds the memory (`stacks`) instead of the observation."""
    rewards = step_rewards(config, flights)  # (E, T)
    steps = rewards.shape[1]
    crashed = jnp.asarray(flights["crashed"])
    done = jnp.maximum(crashed, (jnp.arange(steps) == steps - 1).astype(jnp.float32))
    obs, next_obs = stacks(flights, obs_stack, config.num_actions)
    one = replay.Transition(
        obs=obs,
        action=jnp.asarray(flights["action"], jnp.int32),
        reward=rewards,
        next_obs=next_obs,
        discount=gamma * (1.0 - crashed),
    )

    def shifted(x, k, fill):  # x at steps t + k, past the end `fill`
        pad = jnp.full((x.shape[0], k) + x.shape[2:], fill, x.dtype)
        return jnp.concatenate([x[:, k:], pad], axis=1)

    window = jax.tree.map(lambda x: jnp.stack([shifted(x, k, 0) for k in range(n)]), one)
    dones = jnp.stack([shifted(done, k, 1.0) for k in range(n)])
    rows = valid_rows(flights, radius_m)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])[rows]  # noqa: E731
    return jax.tree.map(flat, replay.n_step(window, dones, gamma))
