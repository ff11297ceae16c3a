"""The planner in the training loop (`train.qrdqn.planned`, `--planner-envs`): its envs fly as the planner
alone flies them, a fresh episode is searched at once, and a trainer with it trains."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams
from blimpjax.control.planner import Planner, PlannerSettings
from blimpjax.envs.blimp import BlimpEnv, idle_command
from blimpjax.envs.config import make_config
from blimpjax.envs.rollout import rollout
from blimpjax.physics import dynamics
from train.common import sweep
from train.common.launch import UsageError
from train.common.sharding import stack
from train.qrdqn import planned
from train.qrdqn.config import check_args, make_args
from train.qrdqn.trainer import compile_train

STEPS = 12
CONFIG = make_config("paper", auto_reset=False, episode_steps=400)
SETTINGS = PlannerSettings(samples=4, horizon=6, every=2)
TARGETS = jnp.array([[30.0, 10.0, -35.0], [-20.0, 30.0, -30.0], [10.0, -25.0, -32.0]])


@pytest.fixture(scope="module")
def planner():
    return Planner(CONFIG, SETTINGS)


def starts(config):
    env = BlimpEnv(config)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0).replace(actuators=idle_command(config))
    keys = jax.random.split(jax.random.PRNGKey(5), len(TARGETS))
    return env, jax.vmap(lambda k, t: env.start(k, blimp, BlimpParams(), t))(keys, TARGETS)


def test_its_envs_fly_as_the_planner_alone_flies_them(planner):
    """The trainer's auto-reset envs, flown by `planned.act` step by step from episode start, take the
    commands and reach the positions of the planner's own rollout of the same episodes."""
    env, start = starts(CONFIG)

    def record(state, extra, alive):
        return state.pipeline_state.position_ned, state.info["command"]

    alone = jax.jit(jax.vmap(lambda s: rollout(env, planner, s, STEPS, record)[1]))(start)
    trainer_env, state = starts(CONFIG.replace(auto_reset=True))
    act = jax.jit(lambda c, s, i: planned.act(planner, c, s, i))
    step = jax.jit(jax.vmap(trainer_env.step))
    carry = planned.init(len(TARGETS), SETTINGS.horizon)
    commands, positions = [], []
    for i in range(STEPS):
        action, carry = act(carry, state, jnp.int32(i))
        state = step(state, action)
        carry = planned.after_step(carry, state.done)
        positions.append(state.pipeline_state.position_ned)
        commands.append(state.info["command"])
    np.testing.assert_array_equal(np.stack(commands, 1), np.asarray(alone[1]))
    np.testing.assert_allclose(np.stack(positions, 1), np.asarray(alone[0]), atol=1e-4)
    # and the commands moved: the planner flew more than idle
    assert float(np.abs(np.stack(commands, 1)[:, -1] - np.asarray(start.info["command"])).max()) > 0.0


def test_a_fresh_episode_is_searched_at_once_and_the_rest_fly_their_plans(planner):
    env, state = starts(CONFIG.replace(auto_reset=True))
    carry = planned.init(len(TARGETS), SETTINGS.horizon)
    plan = jnp.tile(jnp.arange(SETTINGS.horizon, dtype=jnp.int32) % 7, (len(TARGETS), 1))
    carry = carry.replace(plan=plan, fresh=jnp.array([False, True, False]))
    action, after = jax.jit(lambda c, s: planned.act(planner, c, s, jnp.int32(1)))(carry, state)
    # an odd iteration: envs 0 and 2 fly their plan's first action and shift it, env 1 searches
    searched = jax.jit(planner.search)(
        jax.tree.map(lambda x: x[1], planned.planning_view(state, 3)),
        plan[1],
        jax.tree.map(lambda x: x[1], carry.teacher),
    )[0]
    np.testing.assert_array_equal(np.asarray(action), [0, int(searched[0]), 0])
    np.testing.assert_array_equal(np.asarray(after.plan[0]), np.r_[np.arange(1, SETTINGS.horizon) % 7, 5])
    np.testing.assert_array_equal(np.asarray(after.plan[1]), np.r_[np.asarray(searched[1:]), searched[-1]])
    assert not bool(after.fresh.any())
    # an episode's end: fresh again, its teacher's integrators zeroed, the others kept
    moved = after.replace(teacher=jax.tree.map(lambda x: x + 1.0, after.teacher))
    ended = planned.after_step(moved, jnp.array([0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(ended.fresh), [False, False, True])
    kept = np.asarray(moved.teacher.speed_integral)
    np.testing.assert_array_equal(np.asarray(ended.teacher.speed_integral), [kept[0], kept[1], 0.0])


def _run(flags):
    args = make_args(**flags)
    check_args(args)
    start, chunk, _ = compile_train(args, jax.devices()[:1], donate=False)
    configs = stack(sweep.env_configs(args.env))
    runner = start(configs, jax.random.PRNGKey(0)[None])
    runner, summary = chunk(configs, runner)
    assert bool(np.all(summary["finite"]))
    return runner


def test_a_trainer_with_planner_envs_flies_them_by_the_planner_and_the_rest_as_before(tiny_trainer):
    """The same run with and without 4 planner envs: the PID teacher's other 4 envs and their actions are
    the same, the planner's 4 fly other actions; more than a device holds is refused."""
    with_planner, without = _run(tiny_trainer | dict(planner_envs=4)), _run(tiny_trainer)
    assert with_planner.planner_carry.plan.shape == (1, 4, 4) and without.planner_carry is None
    # the actions of the 4 iterations, in the n-step window (its last 4 of 5 steps)
    ours, theirs = np.asarray(with_planner.window.action[0, 1:]), np.asarray(without.window.action[0, 1:])
    np.testing.assert_array_equal(ours[:, 4:8], theirs[:, 4:8])  # the PID's envs: the same flights
    assert (ours[:, :4] != theirs[:, :4]).any()  # the planner's envs
    assert ours.max() < CONFIG.num_actions
    with pytest.raises(UsageError, match="--planner-envs 12 must fit one device's envs"):
        flags = tiny_trainer | dict(planner_envs=12, teacher_share=0.75)
        compile_train(make_args(**flags), [jax.devices()[0]] * 2)


def test_the_radius_keeps_the_pids_margin_beyond_it_and_the_planners_everywhere():
    """--teacher-radius-m with --planner-envs: each device's share of the rows, the planner's envs (0, 1)
    taught near the target, the PID's (2-5) only beyond 15 m."""
    from types import SimpleNamespace

    from blimpjax.onboard.layout import OBS_NAMES, OBS_SCALE
    from train.common.sharding import AXIS
    from train.qrdqn import explore

    algo = SimpleNamespace(planner_envs=2, teacher_radius_m=15.0)
    rows_env = jnp.array([[0, 2, 1, 5]])  # one batch of 4 rows, 2 per device
    obs = np.zeros((1, 4, len(OBS_NAMES)), np.float32)
    planar = OBS_NAMES.index("planar_distance")
    obs[0, :, planar] = np.array([5.0, 5.0, 40.0, 40.0]) / OBS_SCALE[planar]  # near, near, far, far
    taught = jnp.ones((1, 4))

    def on_device(d):
        mine = lambda x: jax.lax.dynamic_slice_in_dim(x, d * 2, 2, 1)  # noqa: E731
        return explore.taught_beyond_radius(mine(taught), mine(jnp.asarray(obs)), rows_env, algo, 2)

    got = jax.vmap(on_device, axis_name=AXIS)(jnp.arange(2))
    # device 0: env 0 (planner, near) taught, env 2 (PID, near) not; device 1: env 1 (planner) and 5 (PID),
    # both far, taught
    np.testing.assert_array_equal(np.asarray(got)[:, 0], [[1.0, 0.0], [1.0, 1.0]])
    none = SimpleNamespace(planner_envs=0, teacher_radius_m=None)
    rows = jax.vmap(lambda d: explore.planner_rows(rows_env, none, 2), axis_name=AXIS)(jnp.arange(2))
    np.testing.assert_array_equal(np.asarray(rows), np.zeros((2, 1, 2)))
