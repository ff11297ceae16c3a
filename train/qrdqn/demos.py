"""Demonstrations: the privileged planner's flights, flown once before training and kept beside the
replay (DQfD's design, Hester et al. 2018, arXiv 1704.03732), `--demo-episodes N`.

The planner (`blimpjax.control.planner`) flies N training episodes in the agent's own discrete
actions, from the true state and the episode's conditions, which the agent does not see. Every
gradient step then draws `--demo-share` of its batch from these transitions, with DQfD's margin loss
on their actions (the teacher's `--teacher-margin`), the rest from the replay as before.

DAgger (Ross et al. 2011, arXiv 1011.0686), `--dagger-policy P --dagger-episodes N`: the policy P (a
policy.npz, e.g. an agent trained with the demonstrations) flies N more training episodes while the
planner labels each of its decisions from the same true state. Those rows join the demonstrations: the
returns train on the action the policy flew, the margin loss teaches the planner's label, on the states
the policy reaches and the planner's own flights never do (a hover that drifts up, say).

The flights do not depend on the reward: they are recorded once (`blimpjax.envs.reward_replay`),
cached on disk under `--runs-dir`/demos, keyed by everything that changes them, and every member of a
reward sweep rewards them with its own reward and discount, inside its own `init`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.control.controllers import PolicyController
from blimpjax.control.planner import Planner, PlannerSettings
from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.reward_replay import before_each_step, record_start, record_step, step_rewards
from blimpjax.onboard import memory
from train.common.launch import UsageError
from train.qrdqn import explore, replay

# The demonstrations' episodes come from PRNGKey(DEMO_KEY + --seed): not the evaluation's (10_000 + seed);
# DAgger's from PRNGKey(DAGGER_KEY + --seed), other episodes again.
DEMO_KEY = 20_000
DAGGER_KEY = 30_000
# what a flight depends on besides the reward: the cache's key
REWARD_FIELDS = (
    "w_success w_track w_act navigate_z navigate_l navigate_psi hover_z hover_l action_weight w_progress "
    "crash_penalty w_altitude_hold altitude_hold_scale_m altitude_hold_planar_m w_time_to_go shaping_gamma "
    "reward_clip reward_from_noisy_obs"
).split()


def fly(
    config: EnvConfig,
    settings: PlannerSettings,
    episodes: int,
    key: jax.Array,
    policy: str | Path | None = None,
) -> dict[str, Any]:
    """`episodes` planner flights from `key`: per episode and step the observation the decision read
    (`obs_before`), its action, and `record_step` of the step (numpy, (episodes, steps, ...)).

    With `policy` (a policy.npz), DAgger's flights instead: the policy flies, and the planner, riding
    along and searching at every step from the same true state, labels each decision with the action
    it would take (`label`); `action` is the policy's, the one flown."""
    env = BlimpEnv(config.replace(auto_reset=False))
    labelling = policy is not None
    planner = Planner(config, search_settings(settings, policy))
    flier = PolicyController(policy, config) if labelling else None

    def body(carry, _):
        state, ctrl, flown, alive = carry
        ctrl = planner.decide_state(ctrl, state)
        sample = {"obs_before": state.obs, "action": ctrl.decider.action}
        if labelling:  # the policy's action is flown; the planner's is its label
            blimp, target = state.pipeline_state, state.info["target_ned"]
            action, decider = flier.choose(flown.decider, state.obs, blimp, target)
            flown = flier.start_action(action, decider)
            sample = sample | {"action": action.astype(jnp.int32), "label": ctrl.decider.action}
            new, flown = env.step_with(state, flier, flown)
        else:
            new, ctrl = env.step_with(state, planner, ctrl)
        new = jax.tree.map(lambda a, b: jnp.where(alive, a, b), new, state)  # an ended episode stays
        sample = record_step(new, None, alive) | sample
        return (new, ctrl, flown, alive & (new.done == 0.0)), sample

    def one(state):
        blimp = state.pipeline_state
        flown = flier.init(blimp) if labelling else jnp.int32(0)
        start = (state, planner.init(blimp), flown, jnp.bool_(True))
        _, samples = jax.lax.scan(body, start, None, length=config.episode_steps)
        return samples | record_start(state, config.success_radius_m)

    flights = jax.jit(jax.vmap(one))(jax.vmap(env.reset)(jax.random.split(key, episodes)))
    return jax.tree.map(np.asarray, flights)


def search_settings(settings: PlannerSettings, policy: str | Path | None = None) -> PlannerSettings:
    """The planner's settings as it flies: as given, or, labelling a policy's flights, searching at every
    step (each decision of the policy gets a label)."""
    return settings if policy is None else dataclasses.replace(settings, every=1)


def cache_key(
    config: EnvConfig, settings: PlannerSettings, episodes: int, seed: int, policy: str | Path | None = None
) -> str:
    """A short hash of what the flights depend on: the env's fields but the reward's, the planner's
    settings, the number of episodes and the seed, and the flying policy's file (DAgger's flights)."""
    fields = {}
    for name in EnvConfig.__dataclass_fields__:
        if name in REWARD_FIELDS:
            continue
        value = getattr(config, name)
        static = isinstance(value, bool | int | str)
        fields[name] = value if static else np.asarray(value, np.float32).tolist()  # as the env holds it
    what = {"env": fields, "planner": settings.__dict__, "episodes": episodes, "seed": seed}
    if policy is not None:
        what["policy"] = hashlib.sha256(Path(policy).read_bytes()).hexdigest()
    text = json.dumps(what, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_or_fly(
    config: EnvConfig,
    settings: PlannerSettings,
    episodes: int,
    seed: int,
    cache_dir: Path | None,
    policy: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """The demonstrations' flights, from `cache_dir` where they were flown before (else flown, and saved
    there), with a progress line; with `policy`, DAgger's: that policy flies, the planner labels."""
    key = cache_key(config, settings, episodes, seed, policy)
    path = None if cache_dir is None else cache_dir / f"{key}.npz"
    what = "planner episodes" if policy is None else f"episodes of {policy}, labelled by the planner,"
    if path is not None and path.is_file():
        with np.load(path) as data:
            flights = {k: data[k] for k in data.files}
        print(f"demonstrations: {episodes} {what} from {path}", flush=True)
        return flights
    print(
        f"demonstrations: flying {episodes} {what} ({settings.samples} sequences of "
        f"{settings.horizon} steps every {search_settings(settings, policy).every}) ...",
        flush=True,
    )
    started = time.perf_counter()
    first = DEMO_KEY if policy is None else DAGGER_KEY
    flights = fly(config, settings, episodes, jax.random.PRNGKey(first + seed), policy)
    wall = time.perf_counter() - started
    reached = float(np.mean(np.max(flights["inside"] * flights["alive"], axis=1)))
    decisions = int(flights["alive"].sum())
    flier = "the planner" if policy is None else "the policy"
    print(
        f"demonstrations: {decisions:,} decisions in {wall:.0f} s ({decisions / wall:,.0f}/s), {flier} "
        f"reached {reached:.0%} of its targets",
        flush=True,
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".partial.npz")
        np.savez(partial, **flights)
        partial.replace(path)  # a cache file is whole or absent
    return flights


def planner_actions(flights: dict[str, np.ndarray]) -> np.ndarray:
    """(E, T) int32: the planner's decision at each step, its own action on its flights, its label on
    DAgger's (whose `action` is the one the policy flew)."""
    return np.asarray(flights.get("label", flights["action"]), np.int32)


def combine(*sets: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flights of the same episode length as one set, episodes after episodes, each labelled with the
    planner's decisions (`planner_actions`)."""
    labelled = [f | {"label": planner_actions(f)} for f in sets]
    return {k: np.concatenate([f[k] for f in labelled]) for k in labelled[0]}


def labels(flights: dict[str, np.ndarray], radius_m: float | None = None) -> np.ndarray:
    """The action the margin loss teaches on each row of `transitions`: the planner's."""
    return planner_actions(flights).reshape(-1)[valid_rows(flights, radius_m)]


def decisions(flights: dict[str, np.ndarray], radius_m: float | None = None) -> np.ndarray:
    """(E, T) bool: the steps flown (before an episode ended); with `radius_m`, only those whose decision
    was taken within that distance of the target."""
    keep = np.asarray(flights["alive"]) > 0
    if radius_m is not None:
        before = before_each_step(flights["start_distance_m"], np.asarray(flights["distance_m"]))
        keep &= np.asarray(before) <= radius_m
    return keep


def valid_rows(flights: dict[str, np.ndarray], radius_m: float | None = None) -> np.ndarray:
    """The flat (episode * steps + step) indices of `decisions`; a ValueError where there is none."""
    rows = np.flatnonzero(decisions(flights, radius_m).reshape(-1))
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


def for_training(config: EnvConfig, algo: Any, run: Any) -> dict[str, Any]:
    """The trainer's demonstrations (`algo`: the QRDQNConfig; `run`: the RunConfig): the planner's flights
    (--demo-episodes) and each DAgger policy's (--dagger-policy), from the cache or flown, combined; a
    UsageError where no row is left to learn from."""
    cache = Path(run.demo_cache or Path(run.runs_dir) / "demos")
    planner, seed = explore.demo_planner(algo), run.seed
    sets = []
    if algo.demo_episodes:
        sets.append(load_or_fly(config, planner, algo.demo_episodes, seed, cache))
    for policy in algo.dagger_policy if algo.dagger_episodes else ():  # it flies, the planner labels
        sets.append(load_or_fly(config, planner, algo.dagger_episodes, seed, cache, policy))
    flights = combine(*sets)
    try:
        valid_rows(flights, algo.demo_radius_m)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return flights
