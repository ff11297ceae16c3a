"""Epsilon-greedy exploration and its temporally-extended form, ez-greedy (Dabney, Ostrovski and
Barreto, "Temporally-Extended epsilon-Greedy Exploration", ICLR 2021).

With `max_repeat` 1 this is plain epsilon-greedy: each step is random with probability epsilon.
With `max_repeat` > 1, a step that is not already repeating an action starts a random one with
probability epsilon and repeats it for n steps, n drawn from a zeta distribution
P(n) ~ n^-mu on 1 .. max_repeat (mu = 2: most repeats are short, some are long). A repeat ends
early when the episode ends. Why it was tried: the paper preset descends only at full thrust
with the nose held down, commands that the actions change in small increments, and single random
steps are a random walk around half thrust, where the blimp climbs. Measured: it did not make
the agent descend (docs/history.md, "Why the agent does not descend").

The teacher (`teach`, `TeacherController`) is the second behaviour policy: the PID flying a
share of the envs through the agent's own actions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.control.controllers import PIDController, PIDState
from blimpjax.control.teacher import TEACHER_GAINS as TEACHER_GAINS
from blimpjax.control.teacher import TeacherController as TeacherController
from blimpjax.control.teacher import residual_teacher_action
from blimpjax.control.teacher import teacher_action as teacher_action
from blimpjax.envs.config import make_config
from blimpjax.envs.pid import TEACHER_GAIN_SETS, PIDGains
from blimpjax.onboard.layout import OBS_NAMES, OBS_SCALE
from train.common.launch import UsageError
from train.common.sharding import AXIS


@struct.dataclass
class Exploration:
    """Per env: the random action being repeated, how many more steps it is repeated for, and the
    teacher's PID state (used only by the envs the teacher flies)."""

    action: jax.Array  # (num_envs,) int32
    left: jax.Array  # (num_envs,) int32, 0 = not repeating
    teacher: Any  # blimpjax.control.controllers.PIDState of (num_envs,) leaves


def init(num_envs: int) -> Exploration:
    zeros = jnp.zeros((num_envs,), jnp.float32)
    return Exploration(
        action=jnp.zeros((num_envs,), jnp.int32),
        left=jnp.zeros((num_envs,), jnp.int32),
        teacher=PIDState(*[zeros] * 4),
    )


def repeat_lengths(key: jax.Array, shape: tuple[int, ...], max_repeat: int, mu: float) -> jax.Array:
    """Durations n in 1 .. max_repeat with P(n) proportional to n^-mu."""
    n = jnp.arange(1, max_repeat + 1, dtype=jnp.float32)
    return 1 + jax.random.categorical(key, -mu * jnp.log(n), shape=shape).astype(jnp.int32)


def choose(
    greedy: jax.Array,
    exploration: Exploration,
    epsilon: jax.Array,
    keys: tuple[jax.Array, jax.Array, jax.Array],
    num_envs: int,
    num_actions: int,
    max_repeat: int,
    mu: float,
    mine=lambda x: x,
) -> tuple[jax.Array, Exploration]:
    """The actions to take (`greedy` where not exploring) and the repeat state after them.

    `keys` are the (explore, random action, duration) keys; every draw is made for all
    `num_envs` envs and cut to this device's with `mine`, so a run does not depend on the number
    of devices. With `max_repeat` 1 the duration key is unused: plain epsilon-greedy's draws."""
    k_explore, k_random, k_length = keys
    start = mine(jax.random.uniform(k_explore, (num_envs,))) < epsilon
    random_action = mine(jax.random.randint(k_random, (num_envs,), 0, num_actions)).astype(greedy.dtype)
    if max_repeat == 1:
        return jnp.where(start, random_action, greedy), exploration
    going = exploration.left > 0
    start = start & ~going
    length = mine(repeat_lengths(k_length, (num_envs,), max_repeat, mu))
    action = jnp.where(
        going, exploration.action.astype(greedy.dtype), jnp.where(start, random_action, greedy)
    )
    left = jnp.where(going, exploration.left - 1, jnp.where(start, length - 1, 0))
    return action, exploration.replace(action=action.astype(jnp.int32), left=left.astype(jnp.int32))


def after_step(exploration: Exploration, done: jax.Array) -> Exploration:
    """A repeat, and the teacher's integrators, do not outlive their episode."""
    fresh = lambda x: jnp.where(done > 0, jnp.zeros_like(x), x)  # noqa: E731
    return exploration.replace(left=fresh(exploration.left), teacher=jax.tree.map(fresh, exploration.teacher))


# ----------------------------------------------------------------------------------------------
# The PID as a teacher: a share of the envs is flown by the PID (blimpjax.control.controllers), its
# commands turned into the agent's own discrete actions; their transitions train the agent
# off-policy like any others (the replay does not know who acted).
# ----------------------------------------------------------------------------------------------


def teacher_envs(num_envs: int, share: float, offset: jax.Array, local: int) -> jax.Array:
    """1.0 for this device's envs that the teacher flies: the first round(share * num_envs) of all."""
    return flown_by_teacher(offset + jnp.arange(local), num_envs, share)


def flown_by_teacher(env: jax.Array, num_envs: int, share: float | jax.Array) -> jax.Array:
    """1.0 where the global env index `env` is one of the teacher's envs (the first round(share *
    num_envs)). `share` may be traced (`teacher_scale`)."""
    return (env < jnp.round(jnp.asarray(share, jnp.float32) * num_envs)).astype(jnp.float32)


def teacher_scale(algo: Any, env_steps: jax.Array) -> jax.Array:
    """What the teacher's share and margin weight are multiplied by after `env_steps` env steps: 1 until
    the last `algo.teacher_decay` of `algo.total_steps`, then linearly down to 0 at the end (--teacher-decay;
    0: always 1). Since the share only falls, an env below the current count was always the teacher's, so
    its replayed rows are demonstrations."""
    if algo.teacher_decay <= 0.0:
        return jnp.float32(1.0)
    left = 1.0 - jnp.asarray(env_steps, jnp.float32) / algo.total_steps
    return jnp.clip(left / algo.teacher_decay, 0.0, 1.0)


# The teacher's share of the envs where --teacher-share is not given (the teacher flies the paper's actuators
# only).
PRESET_TEACHER_SHARE = {"paper": 0.5, "full": 0.0}


def with_teacher_share(algo: Any, preset: str) -> Any:
    """The trainer's config (`QRDQNConfig`) with the preset's teacher share where --teacher-share was not
    given."""
    if algo.teacher_share is not None:
        return algo
    return dataclasses.replace(algo, teacher_share=PRESET_TEACHER_SHARE[preset])


def check_teacher(share: float, margin: float, preset: str, residual: str = "none") -> None:
    """A clear error for a teacher the preset cannot have, or a negative margin weight. A residual agent's
    teacher (no correction) flies either preset."""
    if share > 0 and ((preset != "paper" and residual == "none") or share == 1.0):
        raise UsageError(
            "--teacher-share (the PID in the paper's 7 actions) needs --preset paper (or --residual pid) "
            "and a share < 1"
        )
    if margin < 0:
        raise UsageError(f"--teacher-margin must be >= 0, got {margin}")


def margin_on(algo: Any) -> bool:
    """Whether the trainer's margin loss runs: a margin weight, and a teacher that flies or the planner's
    demonstrations."""
    teacher = algo.teacher_margin > 0 and algo.teacher_share > 0
    return teacher or (has_demos(algo) and demo_margin(algo) > 0)


def has_demos(algo: Any) -> bool:
    """Whether batches draw from demonstrations: the planner's flights, or DAgger's."""
    return getattr(algo, "demo_episodes", 0) > 0 or getattr(algo, "dagger_episodes", 0) > 0


def demo_margin(algo: Any) -> float:
    """The margin loss's weight on the demonstrations' rows (--demo-margin; default: --teacher-margin)."""
    margin = getattr(algo, "demo_margin", None)
    return algo.teacher_margin if margin is None else margin


def demo_rows(algo: Any) -> int:
    """Rows of each batch drawn from the planner's demonstrations (--demo-share of --batch-size)."""
    return int(round(algo.demo_share * algo.batch_size)) if has_demos(algo) else 0


def demo_planner(algo: Any) -> Any:
    """The demonstrations' planner budget (--demo-planner-samples, -horizon, -every)."""
    from blimpjax.control.planner import PlannerSettings

    return PlannerSettings(
        samples=algo.demo_planner_samples, horizon=algo.demo_planner_horizon, every=algo.demo_planner_every
    )


def taught_rows(
    rows_env: jax.Array, algo: Any, num_envs: int, devices: int, scale: jax.Array | float = 1.0
) -> jax.Array:
    """(batches, batch_size / devices): `scale` for the rows of this device's share of each batch (the
    trainer scatters each batch over the devices) whose env, `rows_env` (batches, batch_size) counted
    over all envs, is one of the teacher's (its share times `scale`, `teacher_scale`); zeros where the
    margin loss is off (`margin_on`)."""
    size = rows_env.shape[1] // devices
    if not margin_on(algo):
        return jnp.zeros((rows_env.shape[0], size))
    flown = scale * flown_by_teacher(rows_env, num_envs, algo.teacher_share * scale)
    return device_rows(flown, devices)


def taught_beyond_radius(
    taught: jax.Array, obs: jax.Array, rows_env: jax.Array, algo: Any, devices: int
) -> jax.Array:
    """The rows' margin weights `taught` (batches, rows) with --teacher-radius-m applied: the PID's rows
    taught only where their observation `obs` puts the target beyond the radius, the planner's
    (--planner-envs, `planner_rows`) everywhere."""
    near = 1.0 - beyond_radius(obs, algo.teacher_radius_m)
    return taught * (1.0 - near * (1.0 - planner_rows(rows_env, algo, devices)))


def planner_rows(rows_env: jax.Array, algo: Any, devices: int) -> jax.Array:
    """(batches, batch_size / devices): 1.0 for the rows of this device's share of each batch whose env is
    one the planner flies (--planner-envs: the first of all envs), else 0.0."""
    return device_rows((rows_env < algo.planner_envs).astype(jnp.float32), devices)


def device_rows(rows: jax.Array, devices: int) -> jax.Array:
    """This device's share of every batch's rows `rows` (batches, batch_size): the trainer scatters each
    batch over the devices in order."""
    size = rows.shape[1] // devices
    return jax.lax.dynamic_slice_in_dim(rows, jax.lax.axis_index(AXIS) * size, size, 1)


_PLANAR, _ALTITUDE = OBS_NAMES.index("planar_distance"), OBS_NAMES.index("altitude_difference")


def beyond_radius(obs: jax.Array, radius_m: float | None) -> jax.Array:
    """(...): 1.0 where the observation `obs` (..., input size; a memory's newest observation comes first)
    puts the target farther than `radius_m` (3-D, from the scaled planar distance and altitude difference,
    which the observation clips at 141 m and 100 m), 0.0 within it; all ones without a radius
    (--teacher-radius-m)."""
    if radius_m is None:
        return jnp.ones(obs.shape[:-1], obs.dtype)
    planar_m = obs[..., _PLANAR] * OBS_SCALE[_PLANAR]
    altitude_m = obs[..., _ALTITUDE] * OBS_SCALE[_ALTITUDE]
    return (planar_m**2 + altitude_m**2 > radius_m**2).astype(obs.dtype)


def act(
    greedy: jax.Array,
    exploration: Exploration,
    epsilon: jax.Array,
    keys: tuple[jax.Array, jax.Array, jax.Array],
    state: Any,
    env_config: Any,
    algo: Any,
    sizes: tuple[int, int],
    offset: jax.Array,
    mine=lambda x: x,
    scale: jax.Array | float = 1.0,
) -> tuple[jax.Array, Exploration, jax.Array]:
    """The trainer's behaviour policy: `choose` (epsilon- or ez-greedy, `algo.explore_repeat`), then
    `teach` (the teacher's actions for its `algo.teacher_share` times `scale` of the envs). `sizes`:
    (num_envs, num_actions)."""
    num_envs, num_actions = sizes
    action, exploration = choose(
        greedy, exploration, epsilon, keys, num_envs, num_actions, algo.explore_repeat, 2.0, mine
    )
    gains = TEACHER_GAIN_SETS[algo.teacher_gains]
    return teach(env_config, state, action, exploration, algo.teacher_share, num_envs, offset, scale, gains)


def teach(
    env_config: Any,
    state: Any,
    action: jax.Array,
    exploration: Exploration,
    share: float,
    num_envs: int,
    offset: jax.Array,
    scale: jax.Array | float = 1.0,
    gains: PIDGains = TEACHER_GAINS,
) -> tuple[jax.Array, Exploration, jax.Array]:
    """The actions with the teacher's in place for its envs (the first `share * scale`), the new
    exploration state, and the 0/1 mask of the envs the agent itself flies (for the training
    statistics). `share` 0: unchanged. A residual env's teacher is its PID alone: it steers the
    correction back to zero (`residual_teacher_action`)."""
    local = action.shape[0]
    if share == 0.0:
        return action, exploration, jnp.ones((local,), jnp.float32)
    if env_config.residual == "pid":
        taught = jax.vmap(lambda c: residual_teacher_action(env_config, c))(state.info["correction"])
        teacher = exploration.teacher
    else:
        # a concrete config, also when traced: the PID reads its servo range
        with jax.ensure_compile_time_eval():
            # the preset's limits: the paper's actuators
            pid = PIDController(make_config(env_config.preset), gains)
        taught, teacher = jax.vmap(lambda p, b, t: teacher_action(pid, p, b, t))(
            exploration.teacher, state.pipeline_state, state.info["target_ned"]
        )
    flown = teacher_envs(num_envs, share * scale, offset, local)
    return jnp.where(flown > 0, taught, action), exploration.replace(teacher=teacher), 1.0 - flown
