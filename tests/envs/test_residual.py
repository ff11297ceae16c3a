"""Residual actions (`EnvConfig.residual` "pid"): the agent's increments move a correction, and every tick
sends the teacher-gain PID's command plus that correction.

The same in the env's step, the one rollout, the policy file and the numpy onboard loop; the teacher
of a residual env steers the correction to zero; `--teacher-decay`'s schedule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from blimpjax.control.controllers import ActionController, PIDController, PIDState, load_controller
from blimpjax.control.teacher import TEACHER_GAINS, residual_teacher_action
from blimpjax.envs.blimp import BlimpEnv, action_table
from blimpjax.envs.config import PRESETS, make_config
from blimpjax.envs.rollout import rollout
from blimpjax.onboard.loop import OnboardController, actuation_record
from blimpjax.physics.frames import rotation_matrix
from train.common.policy_file import export_policy
from train.qrdqn import explore
from train.qrdqn.networks import QuantileNetwork

STEPS = 30


def configs(preset: str, **overrides):
    """(residual, plain) configs of a preset without turbulence (the gusts' draws would still match)."""
    calm = {"turbulence_range_mps": (0.0, 0.0)} | overrides
    return make_config(preset, residual="pid", **calm), make_config(preset, **calm)


@struct.dataclass
class Reference:
    """The residual command written out by hand as a plain env's tick controller: the PID's command plus a
    correction that moves by `delta` each tick within +-limit."""

    delta: jax.Array
    pid: PIDController = struct.field(pytree_node=False, default=None)
    limit: float = struct.field(pytree_node=False, default=0.25)

    def tick(self, carry, blimp, target_ned, command):
        pid_state, correction = carry
        correction = jnp.clip(correction + self.delta, -self.limit, self.limit)
        pid_state, pid_command = self.pid.tick(pid_state, blimp, target_ned, command)
        return (pid_state, correction), pid_command + correction


def random_actions(preset: str, seed: int) -> np.ndarray:
    """IDLE for 5 steps (no correction: the PID alone), then runs of a few steps of one action, so that
    the correction reaches its bound on some channels."""
    n = make_config(preset).num_actions
    runs = np.repeat(np.random.default_rng(seed).integers(0, n, STEPS // 3), 3)
    return np.concatenate([np.zeros(5), runs]).astype(np.int32)


@pytest.mark.parametrize("preset", PRESETS)
def test_residual_command_is_the_pids_plus_the_correction(preset):
    """The residual env's step against the PID plus a hand-made correction flown by a plain env: equal
    commands, corrections and flights, from the first steps without correction on."""
    residual_config, plain_config = configs(preset)
    residual, plain = BlimpEnv(residual_config), BlimpEnv(plain_config)
    key = jax.random.PRNGKey(4)
    r_state, p_state = residual.reset(key), plain.reset(key)
    table = action_table(plain_config)
    pid = PIDController(make_config(preset), TEACHER_GAINS)
    r_step = jax.jit(residual.step)
    p_step = jax.jit(lambda s, c, d: plain.step_with(s, Reference(d, pid), c))
    carry = (PIDState(*[jnp.float32(0.0)] * 4), jnp.zeros(8))
    reached_bound = False
    for action in random_actions(preset, 1):
        r_state = r_step(r_state, jnp.int32(action))
        p_state, carry = p_step(p_state, carry, table[action])
        np.testing.assert_allclose(r_state.info["correction"], carry[1], atol=1e-6)
        np.testing.assert_allclose(r_state.info["command"], p_state.info["command"], atol=1e-5)
        np.testing.assert_allclose(
            r_state.pipeline_state.position_ned, p_state.pipeline_state.position_ned, atol=1e-4
        )
        reached_bound |= bool(jnp.any(jnp.abs(carry[1]) >= 0.25 - 1e-6))
        # the residual agent observes its correction where a plain one sees its actuators
        np.testing.assert_allclose(
            residual.observe(r_state.pipeline_state, r_state.info["target_ned"], carry[1])[:5],
            np.clip(np.asarray(carry[1])[[0, 2, 3, 4, 6]], -1, 1),
            atol=1e-6,
        )
    assert reached_bound  # the clip to the correction's bound was exercised
    assert float(jnp.max(jnp.abs(r_state.info["command"] - carry[1]))) > 0.05  # the PID did something


def test_rollout_flies_the_residual_env_as_its_step():
    residual_config, _ = configs("paper")
    env = BlimpEnv(residual_config)

    def act(obs):  # holds the thrust correction near +0.1, by its own (noisy) observation of it
        return jnp.where(obs[0] > 0.1, 2, 1).astype(jnp.int32)

    state = env.reset(jax.random.PRNGKey(1))
    final, _ = jax.jit(lambda s: rollout(env, ActionController(act, residual_config), s, STEPS))(state)
    step = jax.jit(env.step)
    actions = set()
    for _ in range(STEPS):
        actions.add(int(act(state.obs)))
        state = step(state, act(state.obs))
    assert len(actions) >= 2
    np.testing.assert_allclose(final.info["correction"], state.info["correction"], atol=1e-6)
    np.testing.assert_allclose(
        final.pipeline_state.position_ned, state.pipeline_state.position_ned, atol=1e-4
    )


# ----- the policy file and the numpy onboard loop -----


@pytest.fixture(scope="module", params=PRESETS)
def residual_policy(request, tmp_path_factory):
    """A random residual QR-DQN policy file of a preset, trained (as it were) with one tick per step and no
    noise, so that every tick of the env can be read back."""
    preset = request.param
    config = make_config(
        preset,
        residual="pid",
        correction_limit=0.3,
        ticks_per_step=1,
        obs_noise_std=0.0,
        action_noise_std=0.0,
        turbulence_range_mps=(0.0, 0.0),
    )
    network = QuantileNetwork(config.num_actions, 5)
    params = network.init(jax.random.PRNGKey(3), jnp.zeros((1, 10)))
    path = tmp_path_factory.mktemp("residual") / f"{preset}.npz"
    export_policy(path, params, preset, 5, {}, actuation=actuation_record(config))
    return config, path


def test_policy_file_records_the_residual(residual_policy):
    config, path = residual_policy
    controller = load_controller(str(path), noise=False)
    assert controller.config.residual == "pid"
    assert float(controller.config.correction_limit) == pytest.approx(0.3)
    onboard = OnboardController.from_npz(path)
    assert onboard.residual and onboard.actuation.correction_limit == pytest.approx(0.3)
    np.testing.assert_array_equal(onboard.idle_command(), np.zeros(8))
    with pytest.raises(ValueError, match="tick_command is for residual"):
        OnboardController.from_npz(path, residual="none").tick_command(
            np.zeros(8), [0, 0, -50], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [10, 0, -50]
        )


def test_numpy_onboard_loop_flies_the_residual_env(residual_policy):
    """Every step: the onboard loop's observation is the env's, its action moves the correction as the
    env's, and its tick command (numpy PID plus correction) is the command the env sent."""
    config, path = residual_policy
    env = BlimpEnv(config.replace(auto_reset=False))
    onboard = OnboardController.from_npz(path)
    onboard.reset()
    # a policy that moves the correction: thrust up to +0.1, then the rudders left to the bound (0.3); the
    # file's (random) network answers one action nearly everywhere, and its actions are test_onboard's
    onboard.policy.act = lambda obs: 1 if obs[0] < 0.1 else 5
    state = env.reset(jax.random.PRNGKey(5))
    step = jax.jit(env.step)
    correction = onboard.idle_command()
    actions = set()
    for _ in range(60):
        blimp, target = state.pipeline_state, np.asarray(state.info["target_ned"])
        velocity_ned = np.asarray(rotation_matrix(blimp.quaternion) @ blimp.velocity_body)
        decision = onboard.step(blimp.position_ned, velocity_ned, blimp.quaternion, correction, target)
        np.testing.assert_allclose(decision.observation, state.obs, atol=1e-5)
        actions.add(int(decision.action))
        state = step(state, jnp.int32(decision.action))
        correction = decision.command
        np.testing.assert_allclose(correction, state.info["correction"], atol=1e-6)
        command = onboard.tick_command(
            decision.tick_commands[0],
            blimp.position_ned,
            blimp.velocity_body,
            blimp.quaternion,
            blimp.angular_velocity_body,
            target,
        )
        np.testing.assert_allclose(command, state.info["command"], atol=2e-5)
    assert actions == {1, 5} and float(np.max(np.abs(correction))) == pytest.approx(0.3)


# ----- the teacher -----


def test_residual_teacher_steers_the_correction_to_zero():
    paper, full = make_config("paper"), make_config("full")
    zero = jnp.zeros(8)
    assert int(residual_teacher_action(paper, zero)) == 0  # IDLE: the PID alone
    # thrust 0.2 high (4 steps of 0.05) beats elevators 0.1 low (0.8 of a step of 0.125): THRUST-
    correction = zero.at[0].set(0.2).at[4].set(-0.1)
    assert int(residual_teacher_action(paper, correction)) == 2
    # elevators 0.3 low (2.4 steps) beat thrust 0.1 high (2 steps): NOSE_UP
    assert int(residual_teacher_action(paper, zero.at[0].set(0.1).at[4].set(-0.3))) == 3
    # rudder 0.2 right: NOSE_LEFT; the servo only on the full preset
    assert int(residual_teacher_action(paper, zero.at[6].set(-0.2))) == 5
    assert int(residual_teacher_action(paper, zero.at[3].set(0.5))) == 0
    assert int(residual_teacher_action(full, zero.at[3].set(0.5))) == 8  # SERVO-


class Algo:
    teacher_share, teacher_margin, total_steps = 0.5, 5.0, 1000

    def __init__(self, decay: float):
        self.teacher_decay = decay


def test_teacher_share_follows_its_schedule():
    algo = Algo(0.5)
    scales = [float(explore.teacher_scale(algo, jnp.int32(s))) for s in (0, 400, 500, 750, 900, 1000, 1200)]
    np.testing.assert_allclose(scales, [1.0, 1.0, 1.0, 0.5, 0.2, 0.0, 0.0], atol=1e-6)
    assert float(explore.teacher_scale(Algo(0.0), jnp.int32(1000))) == 1.0  # no decay: to the end
    # the teacher's envs at each scale: the first round(share * scale * envs)
    for scale, flown in ((1.0, 8), (0.5, 4), (0.2, 2), (0.0, 0)):
        envs = explore.teacher_envs(16, algo.teacher_share * jnp.float32(scale), jnp.int32(0), 16)
        np.testing.assert_array_equal(envs, np.arange(16) < flown)
    # the margin loss's rows fade with the share (both shares, and the weight, times the scale)
    rows = jnp.arange(16)[None, :].repeat(2, 0)
    algo.batch_size = 16
    taught = jax.jit(
        lambda s: jax.vmap(lambda _: explore.taught_rows(rows, algo, 16, 1, s), axis_name=explore.AXIS)(
            jnp.zeros(1)
        )
    )
    np.testing.assert_allclose(taught(jnp.float32(0.5))[0, 0], np.where(np.arange(16) < 4, 0.5, 0.0))
    np.testing.assert_allclose(taught(jnp.float32(0.0))[0, 0], np.zeros(16))


def test_teacher_envs_of_a_residual_env_fly_no_correction():
    residual_config, _ = configs("paper")
    env = BlimpEnv(residual_config)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), 4))
    state = state.replace(info={**state.info, "correction": state.info["correction"].at[:, 0].set(0.3)})
    action, _, own = explore.teach(
        residual_config, state, jnp.full(4, 1, jnp.int32), explore.init(4), 0.5, 4, jnp.int32(0)
    )
    np.testing.assert_array_equal(action, [2, 2, 1, 1])  # THRUST- toward no correction; the agent's own
    np.testing.assert_array_equal(own, [0, 0, 1, 1])


def test_gym_env_flies_the_residual():
    from blimpjax.integrations.gym import BlimpGymEnv

    gym_env = BlimpGymEnv(residual="pid", obs_noise_std=0.0)
    obs, _ = gym_env.reset(seed=0)
    np.testing.assert_array_equal(obs[:5], np.zeros(5))  # no correction yet
    for _ in range(3):  # THRUST+: 0.05 of thrust correction per step
        obs, *_ = gym_env.step(1)
    np.testing.assert_allclose(gym_env.state.info["correction"][:2], [0.15, 0.15], atol=1e-6)
    np.testing.assert_allclose(obs[0], 0.15, atol=1e-6)
    # the command sent is the PID's plus the correction: more than the correction alone
    assert float(gym_env.state.info["command"][0]) > 0.15


def test_eval_tools_fly_the_pid_a_residual_agent_corrects():
    from eval.score.tasks import make_controllers

    (pid,) = make_controllers(("teacher-pid",), noise=True)
    assert pid.gains == TEACHER_GAINS and pid.config.preset == "paper" and pid.name == "teacher-pid"
