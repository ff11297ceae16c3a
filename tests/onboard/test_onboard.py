"""Tests of the numpy onboard loop (`blimpjax.onboard.loop`) against the JAX env it restates.

The onboard computer builds the observation, picks the action and updates the actuator
commands with numpy alone, so each piece must equal the env's: `observation` is `env.observe`,
the command update is what `BlimpEnv.step` leaves in `info["command"]`, the actuation numbers are
`make_config(preset)`'s, the action is the JAX network's, and importing it must not pull in JAX.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.envs import blimp as env
from blimpjax.envs.config import PAPER_SERVO, PRESETS, make_config
from blimpjax.onboard.loop import (
    ACTION_NAMES,
    OBS_NAMES,
    Actuation,
    ActuatorModel,
    OnboardController,
    observation,
)
from blimpjax.physics import dynamics
from blimpjax.physics.dynamics import BlimpState
from blimpjax.physics.frames import body_to_ned
from blimpjax.physics.params import BlimpParams
from train.common.policy_file import export_policy
from train.qrdqn.networks import QuantileNetwork, greedy_action

NUM_QUANTILES = 5


def random_states(rng: np.random.Generator, n: int, low: np.ndarray, high: np.ndarray):
    """n blimps (positions, velocities, unit quaternions, actuators within low..high) and targets,
    spread beyond the observation's scales so that the clip is exercised."""
    q = rng.normal(size=(n, 4))
    blimp = BlimpState(
        position_ned=jnp.asarray(rng.uniform(-250.0, 250.0, (n, 3)), jnp.float32),
        quaternion=jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32),
        velocity_body=jnp.asarray(rng.normal(0.0, 4.0, (n, 3)), jnp.float32),
        angular_velocity_body=jnp.zeros((n, 3), jnp.float32),
        actuators=jnp.asarray(rng.uniform(low, high, (n, 8)), jnp.float32),
        gust_ned=jnp.zeros((n, 3), jnp.float32),
    )
    target = rng.uniform(-250.0, 250.0, (n, 3)).astype(np.float32)
    # straight above or below: planar distance 0
    target[:10, :2] = np.asarray(blimp.position_ned)[:10, :2]
    return blimp, jnp.asarray(target)


def velocity_ned(blimp: BlimpState) -> np.ndarray:
    return np.asarray(jax.vmap(body_to_ned)(blimp.quaternion, blimp.velocity_body))


# ----- (0) the numbers restated from the env and its config -----


@pytest.mark.parametrize("preset", PRESETS)
def test_actuation_numbers_equal_the_presets_config(preset):
    config = make_config(preset)
    actuation = Actuation.for_preset(preset)
    for field in dataclasses.fields(Actuation):
        got, expected = getattr(actuation, field.name), _as_python(getattr(config, field.name))
        if isinstance(expected, str | bool | int):
            assert type(got) is type(expected) and got == expected, field.name
        else:  # the env holds its numbers as float32
            np.testing.assert_array_equal(np.float32(got), np.float32(expected), err_msg=field.name)
    low, high = env.command_limits(config)
    np.testing.assert_array_equal(actuation.limits(), (np.asarray(low), np.asarray(high)))
    np.testing.assert_array_equal(actuation.idle_command(), np.asarray(env.idle_command(config)))
    np.testing.assert_array_equal(actuation.action_table(), np.asarray(env.action_table(config)))
    np.testing.assert_array_equal(actuation.continuous_basis(), np.asarray(env.continuous_basis(config)))


def test_layout_and_names_equal_the_envs():
    # The observation layout is blimpjax.onboard.layout's in both (one source); the names restated here:
    assert ACTION_NAMES == env.ACTION_NAMES
    assert PAPER_SERVO == Actuation.for_preset("paper").servo_range[0]


# ----- (1) observation == env.observe -----


@pytest.fixture(scope="module")
def jax_observe():
    return jax.jit(jax.vmap(env.observe))


@pytest.mark.parametrize("preset", PRESETS)
def test_observation_equals_env_observe(preset, jax_observe):
    low, high = (np.asarray(b) for b in env.command_limits(make_config(preset)))
    blimp, target = random_states(np.random.default_rng(PRESETS.index(preset)), 1000, low, high)
    expected = np.asarray(jax_observe(blimp, target))
    velocity = velocity_ned(blimp)
    position, quaternion, actuators = (
        np.asarray(a) for a in (blimp.position_ned, blimp.quaternion, blimp.actuators)
    )
    target = np.asarray(target)
    got = np.stack(
        [observation(position[i], velocity[i], quaternion[i], actuators[i], target[i]) for i in range(1000)]
    )
    assert got.dtype == np.float32 and got.shape == (1000, 10)
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-5)
    # Meaningful: distances and speeds are clipped at +-1 in some states and not in others; bearings span (-1,
    # 1).
    for column in (5, 7, 8, 9):
        assert 0 < np.sum(np.abs(expected[:, column]) == 1.0) < 900, OBS_NAMES[column]
    assert expected[:, 6].min() < -0.99 and expected[:, 6].max() > 0.99


def test_observation_takes_euler_angles_like_the_quaternion(jax_observe):
    rng = np.random.default_rng(5)
    blimp, target = random_states(rng, 50, -np.ones(8), np.ones(8))
    roll, pitch, yaw = (np.asarray(a) for a in jax.jit(dynamics.euler_angles)(blimp))
    expected = np.asarray(jax_observe(blimp, target))
    velocity = velocity_ned(blimp)
    for i in range(50):
        euler = (roll[i], pitch[i], yaw[i])
        got = observation(blimp.position_ned[i], velocity[i], euler, blimp.actuators[i], target[i])
        np.testing.assert_allclose(got, expected[i], rtol=0.0, atol=1e-5)
    with pytest.raises(ValueError, match="quaternion"):
        observation(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(8), np.ones(3))


# ----- (2) the command update == what BlimpEnv.step leaves in info["command"] -----

# Each config's step runs every action from random commands (inside the limits, at them, and beyond them).
COMMAND_CONFIGS = {
    "paper": {},
    "full": {},
    "paper-once": {"increment_per_tick": False},
    "full-once": {"increment_per_tick": False},
    "full-continuous-3-ticks": {"continuous": True, "ticks_per_step": 3, "thrust_increment": 0.04},
}
COMMANDS_PER_ACTION = 40


def _random_commands(rng: np.random.Generator, n: int, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    commands = rng.uniform(low, high, (n, 8))
    at_bound = rng.random((n, 8)) < 0.3
    commands = np.where(at_bound, np.where(rng.random((n, 8)) < 0.5, low, high), commands)
    # a command out of range (not one the env makes): clipped tick by tick
    beyond = rng.random((n, 8)) < 0.1
    return np.where(beyond, rng.uniform(-1.5, 1.5, (n, 8)), commands).astype(np.float32)


@pytest.fixture(scope="module")
def env_command_updates():
    """Per config: the commands before, the actions, and info["command"] after `BlimpEnv.step`.

    The command path of the step (command_delta, Increment.tick, the clip in each tick) does not
    read the physics, so `dynamics.step` is swapped for one that keeps the blimp where it is (at
    100 m, with auto_reset off: no episode ends): the env's own step, compiled in a fraction of a
    second instead of three."""
    rng = np.random.default_rng(7)
    results = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(dynamics, "step", lambda params, blimp, sent, dt, gust_noise=None: blimp)
        # One batch of starts for every config (a blimp at rest at 100 m; the info of any preset has the same
        # structure).
        blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -100.0]), 0.3)
        begin = env.BlimpEnv(make_config("paper")).start
        keys = jax.random.split(jax.random.PRNGKey(0), 9 * COMMANDS_PER_ACTION)
        start = jax.jit(jax.vmap(begin, in_axes=(0, None, None, None)))(
            keys, blimp, BlimpParams(), jnp.array([50.0, 20.0, -80.0])
        )
        for name, overrides in COMMAND_CONFIGS.items():
            config = make_config(name.split("-")[0], auto_reset=False, **overrides)
            blimp_env = env.BlimpEnv(config)
            if config.continuous:
                n = 8 * COMMANDS_PER_ACTION
                actions = rng.uniform(-1.5, 1.5, (n, config.num_actions)).astype(np.float32)
                actions[: n // 4] = np.round(actions[: n // 4])  # whole rates -1, 0, 1 too
            else:
                n = config.num_actions * COMMANDS_PER_ACTION
                actions = np.repeat(np.arange(config.num_actions, dtype=np.int32), COMMANDS_PER_ACTION)
            states = jax.tree.map(lambda leaf, n=n: leaf[:n], start)
            low, high = (np.asarray(b) for b in env.command_limits(config))
            before = _random_commands(rng, n, low, high)
            states = states.replace(info={**states.info, "command": jnp.asarray(before)})
            # Only the command comes out of the compiled step: XLA leaves out what does not lead to it.
            after = jax.jit(lambda s, a, e=blimp_env: jax.vmap(e.step)(s, a).info["command"])(
                states, jnp.asarray(actions)
            )
            results[name] = (config, before, actions, np.asarray(after))
    return results


class _NoNetwork:
    """Stands in for a NumpyPolicy where only the command update is tested: the config's action set."""

    def __init__(self, config):
        self.continuous, self.num_actions, self.metadata = (
            config.continuous,
            config.num_actions,
            {"preset": config.preset},
        )


def _as_python(value):
    if isinstance(value, str | bool | int | float):
        return value
    array = np.asarray(value)
    return float(array) if array.ndim == 0 else tuple(array.tolist())


def _controller(config) -> OnboardController:
    """A controller whose actuation is the config's (every Actuation field read from it)."""
    actuation = Actuation(
        **{f.name: _as_python(getattr(config, f.name)) for f in dataclasses.fields(Actuation)}
    )
    return OnboardController(_NoNetwork(config), actuation)


@pytest.mark.parametrize("name", list(COMMAND_CONFIGS))
def test_command_after_equals_env_step(name, env_command_updates):
    config, before, actions, expected = env_command_updates[name]
    controller = _controller(config)
    got = np.stack([controller.command_after(c, a) for c, a in zip(before, actions, strict=True)])
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)
    ticks = np.stack([controller.command_ticks(c, a) for c, a in zip(before, actions, strict=True)])
    assert ticks.shape == (len(before), config.ticks_per_step, 8)
    np.testing.assert_array_equal(ticks[:, -1], expected)
    # Meaningful: most steps move the command, and the clip to the preset's limits bites in some.
    moved = np.any(expected != np.clip(before, *controller.actuation.limits()), axis=1)
    assert moved.mean() > 0.5
    increments = config.ticks_per_step if config.increment_per_tick else 1
    unclipped = before + increments * np.stack([controller.command_delta(a) for a in actions])
    assert np.any(np.abs(unclipped - expected) > 1e-3)


@pytest.mark.parametrize("preset", PRESETS)
def test_per_tick_and_once_per_step_updates_differ(preset, env_command_updates):
    # The env's two modes give different commands for the same start and action, so a controller
    # that ignored increment_per_tick would fail one of the tests above.
    _, before, actions, after_once = env_command_updates[f"{preset}-once"]
    per_tick = _controller(make_config(preset))
    got = np.stack([per_tick.command_after(c, a) for c, a in zip(before, actions, strict=True)])
    assert np.mean(np.any(got != after_once, axis=1)) > 0.3


# ----- actuator model == dynamics.advance_actuators -----


def test_actuator_model_equals_dynamics():
    params = BlimpParams()
    model = ActuatorModel()
    for name, value in model._asdict().items():
        assert math.isclose(value, float(getattr(params, name)), rel_tol=1e-6), name
    rng = np.random.default_rng(3)
    actuators = rng.uniform(-1.0, 1.0, (200, 8)).astype(np.float32)
    commands = rng.uniform(-1.3, 1.3, (200, 8)).astype(np.float32)
    advance = jax.jit(jax.vmap(lambda a, c: dynamics.advance_actuators(params, a, c, 0.1)))
    expected = np.asarray(advance(jnp.asarray(actuators), jnp.asarray(commands)))
    got = np.stack([model.advance(a, c, 0.1) for a, c in zip(actuators, commands, strict=True)])
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-6)
    # Meaningful: the motors lag (m0 moves less than its command asks), the rate limit bites on fins.
    assert np.all(
        np.abs(expected[:, 0] - actuators[:, 0])
        < np.abs(np.clip(commands[:, 0], -1, 1) - actuators[:, 0]) + 1e-7
    )
    assert np.any(np.abs(expected[:, 4:] - np.clip(commands[:, 4:], -1, 1)) > 0.1)


# ----- (3) the controller with a policy file == the JAX network on the env's observation -----


@pytest.fixture(scope="module", params=PRESETS)
def qrdqn_policy(request, tmp_path_factory):
    preset = request.param
    config = make_config(preset)
    network = QuantileNetwork(config.num_actions, NUM_QUANTILES)
    params = jax.jit(network.init)(jax.random.PRNGKey(PRESETS.index(preset)), jnp.zeros((1, env.OBS_SIZE)))
    path = tmp_path_factory.mktemp("policy") / f"{preset}.npz"
    export_policy(path, params, preset, NUM_QUANTILES, {"w_track": 0.95})
    return config, network, params, path


def test_controller_step_matches_jax_network(qrdqn_policy, jax_observe):
    config, network, params, path = qrdqn_policy
    controller = OnboardController.from_npz(path)
    assert controller.actuation == Actuation.for_preset(config.preset)
    assert len(controller.action_names) == config.num_actions
    low, high = (np.asarray(b) for b in env.command_limits(config))
    rng = np.random.default_rng(11)
    blimp, target = random_states(rng, 300, low, high)
    # fewer clipped
    blimp = blimp.replace(position_ned=blimp.position_ned * 0.2, velocity_body=blimp.velocity_body * 0.3)
    expected = np.asarray(greedy_action(jax.jit(network.apply)(params, jax_observe(blimp, target))))
    assert len(np.unique(expected)) >= 3  # the random network does not answer one action everywhere
    velocity = velocity_ned(blimp)
    # within the limits (at them too): a command held so far beyond its range is a fault (test_failsafe.py)
    commands = np.clip(_random_commands(rng, 300, low, high), low, high)
    for i in range(300):
        decision = controller.step(
            blimp.position_ned[i],
            velocity[i],
            blimp.quaternion[i],
            commands[i],
            target[i],
            actuators=blimp.actuators[i],
        )
        assert decision.action == expected[i], i
        np.testing.assert_array_equal(decision.command, controller.command_after(commands[i], expected[i]))
        np.testing.assert_array_equal(decision.tick_commands[-1], decision.command)


def test_from_npz_takes_recorded_increments_and_overrides(tmp_path, qrdqn_policy):
    config, network, params, _ = qrdqn_policy
    path = export_policy(tmp_path / "p.npz", params, config.preset, NUM_QUANTILES, {"thrust_increment": 0.02})
    controller = OnboardController.from_npz(path, ticks_per_step=2)
    assert controller.actuation.thrust_increment == 0.02 and controller.actuation.ticks_per_step == 2
    thrust_up = controller.command_after(controller.idle_command(), ACTION_NAMES.index("THRUST+"))
    np.testing.assert_allclose(thrust_up[:2], 0.04, atol=1e-7)
    with pytest.raises(ValueError, match="unknown Actuation"):
        OnboardController.from_npz(path, thrust_incremnt=0.02)


# ----- (4) importing the onboard loop leaves JAX out -----

_NO_JAX_SCRIPT = textwrap.dedent(
    """
    import sys

    import blimpjax.onboard.loop
    from blimpjax.onboard.loop import OnboardController

    HEAVY = {"jax", "jaxlib", "flax", "optax", "orbax", "brax", "chex", "mujoco"}
    controller = OnboardController.from_npz(sys.argv[1])
    decision = controller.step([0, 0, -50], [1, 0, 0], [1, 0, 0, 0], controller.idle_command(), [80, 30, -70])
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in HEAVY)
    assert not loaded, loaded
    print("ACTION", decision.action, " ".join(f"{c:.6f}" for c in decision.command))
    """
)


def test_onboard_imports_no_jax(tmp_path, qrdqn_policy):
    _, _, _, path = qrdqn_policy
    script = tmp_path / "no_jax.py"
    script.write_text(_NO_JAX_SCRIPT)
    result = subprocess.run(
        [sys.executable, str(script), str(path)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout + result.stderr
    line = [line for line in result.stdout.splitlines() if line.startswith("ACTION")]
    assert len(line) == 1, result.stdout
    controller = OnboardController.from_npz(path)
    expected = controller.step([0, 0, -50], [1, 0, 0], [1, 0, 0, 0], controller.idle_command(), [80, 30, -70])
    values = line[0].split()[1:]
    assert int(values[0]) == expected.action
    np.testing.assert_allclose([float(v) for v in values[1:]], expected.command, atol=1e-6)
