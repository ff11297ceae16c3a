"""The planner (`blimpjax.control.planner`): it plans through the env's own step, never costs more than the
teacher in its own model, gives each blimp of a batch what it gets alone, and beats a random policy
and the PID on a short case."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams
from blimpjax.control.controllers import ActionController, PIDController
from blimpjax.control.planner import Planner, PlannerSettings
from blimpjax.envs.blimp import BlimpEnv, idle_command
from blimpjax.envs.config import make_config
from blimpjax.envs.rollout import rollout
from blimpjax.physics import dynamics

# Short flights: 160 steps (80 s) from rest at 50 m to targets 20-40 m away and 15-20 m below (where
# the paper preset's PID is weakest), under the task's noise.
STEPS = 160
CONFIG = make_config("paper", auto_reset=False, episode_steps=STEPS)
SETTINGS = PlannerSettings(samples=16, horizon=40, every=2)
TARGETS = jnp.array([[30.0, 10.0, -35.0], [-20.0, 30.0, -30.0], [10.0, -25.0, -32.0]])


def starts(config=CONFIG, targets=TARGETS):
    env = BlimpEnv(config)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0).replace(actuators=idle_command(config))
    keys = jax.random.split(jax.random.PRNGKey(3), len(targets))
    return env, jax.vmap(lambda k, t: env.start(k, blimp, BlimpParams(), t))(keys, targets)


def fly(controller, start, env, steps=STEPS):
    def record(state, extra, alive):
        return state.metrics["distance_m"], state.pipeline_state.position_ned, state.info["command"]

    return jax.jit(jax.vmap(lambda s: rollout(env, controller, s, steps, record)[1]))(start)


@pytest.fixture(scope="module")
def planner():
    return Planner(CONFIG, SETTINGS)


@pytest.fixture(scope="module")
def planned(planner):
    env, start = starts()
    return env, start, fly(planner, start, env)


def test_it_plans_from_the_state_the_env_step_reaches(planner):
    """`predict` (what the search scores) is `BlimpEnv.step` without noise, from the flight's state."""
    env, start = starts()
    state = jax.tree.map(lambda x: x[0], start)
    actions = jnp.tile(jnp.array([1, 1, 1, 4, 4, 0, 5, 5, 6, 2, 3, 0, 1, 1, 4, 4, 0, 6, 5, 2], jnp.int32), 2)
    predicted = jax.jit(planner.predict)(state, actions)
    quiet = BlimpEnv(CONFIG.replace(obs_noise_std=0.0, action_noise_std=0.0))
    step = jax.jit(quiet.step)
    s = state
    for i, a in enumerate(actions):
        s = step(s, a)
        np.testing.assert_allclose(
            np.asarray(predicted.pipeline_state.position_ned[i]),
            np.asarray(s.pipeline_state.position_ned),
            atol=1e-4,
        )
        np.testing.assert_allclose(
            np.asarray(predicted.info["command"][i]), np.asarray(s.info["command"]), atol=1e-6
        )
    # and the flight itself moved: a plan of this length changes the state
    assert float(jnp.abs(s.pipeline_state.position_ned - state.pipeline_state.position_ned).max()) > 0.3


def test_the_chosen_plan_never_costs_more_than_the_teachers(planner):
    env, start = starts()
    state = jax.tree.map(lambda x: x[1], start)
    teacher = planner.teacher.init(state.pipeline_state)
    warm = jnp.zeros(SETTINGS.horizon, jnp.int32)
    plan, cost, teacher_cost = jax.jit(planner.search)(state, warm, teacher)
    assert float(cost) <= float(teacher_cost)
    # the costs are the model's: the teacher's plan scored again gives its cost
    taught = jax.jit(planner.teacher_plan)(state, teacher)
    assert float(jax.jit(planner.cost_s)(state, taught, teacher)) == pytest.approx(
        float(teacher_cost), rel=1e-5
    )
    assert float(jax.jit(planner.cost_s)(state, plan, teacher)) == pytest.approx(float(cost), rel=1e-5)


def test_a_batch_of_planners_flies_as_each_alone(planner, planned):
    env, start, (distance, position, command) = planned
    one = jax.tree.map(lambda x: x[2:3], start)
    _, alone_position, alone_command = fly(planner, one, env)
    np.testing.assert_array_equal(np.asarray(alone_command[0]), np.asarray(command[2]))
    np.testing.assert_allclose(np.asarray(alone_position[0]), np.asarray(position[2]), atol=1e-4)


def test_it_beats_a_random_policy_and_the_pid(planned):
    env, start, (distance, _, _) = planned
    random = ActionController(
        lambda obs: jax.random.randint(jax.random.PRNGKey(jnp.sum(obs * 1e4).astype(jnp.int32)), (), 0, 7),
        CONFIG,
    )
    rand_distance = fly(random, start, env)[0]
    pid_distance = fly(PIDController(CONFIG), start, env)[0]
    # the task's own measure: a target reached (within the success radius once), and the distance at the end
    radius = CONFIG.success_radius_m
    mine = np.asarray(distance)
    assert np.all(mine.min(axis=1) <= radius), mine.min(axis=1)
    for name, other in (("random", np.asarray(rand_distance)), ("pid", np.asarray(pid_distance))):
        assert np.sum(other.min(axis=1) <= radius) < len(TARGETS), (name, other.min(axis=1))
        assert mine[:, -1].mean() < other[:, -1].mean(), (name, mine[:, -1], other[:, -1])


def test_settings_are_checked():
    for bad in (
        dict(samples=1),
        dict(horizon=0),
        dict(every=0),
        dict(every=13, horizon=12),
        dict(climb_mps=0.0),
    ):
        with pytest.raises(ValueError, match="planner"):
            PlannerSettings(**bad).check()
    with pytest.raises(ValueError, match="discrete actions"):
        Planner(make_config("paper", continuous=True))


@pytest.mark.slow
def test_it_flies_the_full_presets_nine_actions():
    config = make_config("full", auto_reset=False, episode_steps=6)
    env, start = starts(config, TARGETS[:1])
    planner = Planner(config, PlannerSettings(samples=4, horizon=4, every=2))
    assert planner.name == "planner-full"
    _, _, command = fly(planner, start, env, steps=6)
    assert np.all(np.isfinite(np.asarray(command)))
