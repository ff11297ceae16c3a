"""Tests of the RL environment: observation, actions, reward, episodes, config validation, jit/vmap.

Compilation dominates the runtime, so every env and jitted function is built once per module
(`scope="module"` fixtures) and reused; batches stay at 64 envs or fewer.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.envs.blimp import (
    ACTION_NAMES,
    OBS_SCALE,
    OBS_SIZE,
    BlimpEnv,
    Increment,
    action_table,
    command_limits,
    idle_command,
    observe,
    reward_terms,
)
from blimpjax.envs.config import PAPER_SERVO, EnvConfig, full_config, make_config, paper_config
from blimpjax.physics.dynamics import rest_state

NOISE_OFF = dict(obs_noise_std=jnp.float32(0.0), action_noise_std=jnp.float32(0.0))
TICKS = 5  # EnvConfig().ticks_per_step
M0, M1, M2, SERVO, F0, F1, F2, F3 = range(8)


# Config-as-argument versions of reset/step: the noise levels, spawn altitude and ranges are
# pytree leaves of `EnvConfig`, so every config of one preset and episode length shares a single
# compilation (compiling a step costs several seconds on a small CPU).
@jax.jit
def _reset(config: EnvConfig, key: jax.Array):
    return BlimpEnv(config).reset(key)


@jax.jit
def _step(config: EnvConfig, state, action: jax.Array):
    return BlimpEnv(config).step(state, action)


def _batched(config: EnvConfig) -> SimpleNamespace:
    """An env with `jax.jit(jax.vmap(env.reset))` and `jax.jit(jax.vmap(env.step))`, as a trainer uses it."""
    env = BlimpEnv(config)
    return SimpleNamespace(
        env=env, config=config, vreset=jax.jit(jax.vmap(env.reset)), vstep=jax.jit(jax.vmap(env.step))
    )


BATCH = 64
PAPER_QUIET = paper_config(**NOISE_OFF)
FULL_SHORT = full_config(episode_steps=3, **NOISE_OFF)  # 3-step episodes, auto-reset on
# Spawned 1 m above the ground with half the lift: it touches the ground within a few steps.
CRASH = paper_config(
    spawn_altitude_range_m=jnp.array([1.0, 1.0]), buoyancy_range=jnp.array([0.5, 0.5]), **NOISE_OFF
)


@pytest.fixture(scope="module")
def paper_noisy():
    return _batched(paper_config())


@pytest.fixture(scope="module")
def full_noisy():
    return _batched(full_config())


@pytest.fixture(scope="module")
def paper_batch(paper_noisy):
    """A reset batch of 64 paper envs (one compilation of the batched reset, shared)."""
    return paper_noisy.vreset(jax.random.split(jax.random.PRNGKey(0), BATCH))


@pytest.fixture(scope="module")
def full_batch(full_noisy):
    return full_noisy.vreset(jax.random.split(jax.random.PRNGKey(1), BATCH))


@pytest.fixture(scope="module")
def short_rollouts():
    """Three THRUST+ steps in 3-step episodes, and the third step again without reaching the limit."""
    states = [_reset(FULL_SHORT, jax.random.PRNGKey(7))]
    for _ in range(3):
        states.append(_step(FULL_SHORT, states[-1], jnp.int32(1)))
    # The same third step (same key, same state) with the step counter rewound: no episode end,
    # so no reset: this is the state the episode ended on.
    rewound = states[2].replace(info={**states[2].info, "steps": jnp.int32(0)})
    not_ended = _step(FULL_SHORT, rewound, jnp.int32(1))
    return states, not_ended


# --------------------------------------------------------------------------------------------
# 1. Observation shape and range
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["paper", "full"])
def test_observation_has_ten_values_in_unit_box_at_reset_and_after_random_steps(
    preset, paper_noisy, full_noisy, paper_batch, full_batch
):
    c, s = (paper_noisy, paper_batch) if preset == "paper" else (full_noisy, full_batch)
    assert c.env.observation_size == OBS_SIZE == 10
    assert c.env.action_size == (7 if preset == "paper" else 9)
    n = BATCH
    key_act = jax.random.PRNGKey(2)
    chex.assert_shape(s.obs, (n, OBS_SIZE))
    chex.assert_tree_all_finite(s.obs)
    assert np.all(np.abs(s.obs) <= 1.0)
    seen_max = np.abs(np.asarray(s.obs)).max(axis=0)
    for k in jax.random.split(key_act, 25):
        actions = jax.random.randint(k, (n,), 0, c.config.num_actions)
        s = c.vstep(s, actions)
        obs = np.asarray(s.obs)
        chex.assert_shape(obs, (n, OBS_SIZE))
        chex.assert_tree_all_finite((obs, s.reward))
        assert np.all(obs >= -1.0) and np.all(obs <= 1.0)
        assert np.all(np.abs(np.asarray(s.reward)) <= 1.0)
        seen_max = np.maximum(seen_max, np.abs(obs).max(axis=0))
    # The observation is informative: planar distance and bearing vary over the batch.
    assert seen_max[5] > 0.1 and seen_max[6] > 0.1


def test_reset_observation_is_at_rest_with_idle_actuators(paper_batch):
    s = paper_batch
    obs = np.asarray(s.obs)
    idle = np.zeros(5, np.float32)
    idle[2] = PAPER_SERVO  # (m0, m2, servo, f0, f2): idle, the servo at the paper's fixed angle
    chex.assert_trees_all_equal(obs[:, :5], np.tile(idle, (BATCH, 1)))
    np.testing.assert_allclose(obs[:, 8:], 0.0, atol=1e-6)  # at rest
    chex.assert_trees_all_equal(
        s.info["command"], np.tile(np.asarray(idle_command(paper_config())), (BATCH, 1))
    )
    np.testing.assert_allclose(
        np.asarray(s.pipeline_state.position_ned), np.tile([0.0, 0.0, -100.0], (BATCH, 1))
    )


# --------------------------------------------------------------------------------------------
# 2. Discrete actions
# --------------------------------------------------------------------------------------------

# Expected per-tick change of each action, paper table (index -> increment).
_THRUST, _FIN, _SERVO = 0.01, 0.025, 0.025
EXPECTED_ROWS = {
    "IDLE": {},
    "THRUST+": {M0: _THRUST, M1: _THRUST},
    "THRUST-": {M0: -_THRUST, M1: -_THRUST},
    "NOSE_UP": {F0: _FIN, F1: _FIN},
    "NOSE_DOWN": {F0: -_FIN, F1: -_FIN},
    "NOSE_LEFT": {M2: _FIN, F2: _FIN, F3: _FIN},
    "NOSE_RIGHT": {M2: -_FIN, F2: -_FIN, F3: -_FIN},
    "SERVO+": {SERVO: _SERVO},
    "SERVO-": {SERVO: -_SERVO},
}


@pytest.mark.parametrize("preset", ["paper", "full"])
def test_action_table_matches_paper_table(preset):
    config = make_config(preset)
    table = np.asarray(action_table(config))
    n = 7 if preset == "paper" else 9
    chex.assert_shape(table, (n, 8))
    assert config.num_actions == n
    for a in range(n):
        expected = np.zeros(8)
        for index, value in EXPECTED_ROWS[ACTION_NAMES[a]].items():
            expected[index] = value
        np.testing.assert_allclose(table[a], expected, atol=1e-7, err_msg=ACTION_NAMES[a])


def test_command_limits_follow_preset():
    low, high = command_limits(paper_config())
    np.testing.assert_allclose(low, [0.0, 0.0, -1, PAPER_SERVO, -1, -1, -1, -1])
    np.testing.assert_allclose(high, [0.5, 0.5, 1, PAPER_SERVO, 1, 1, 1, 1])
    low, high = command_limits(full_config())
    np.testing.assert_allclose(low, -np.ones(8))
    np.testing.assert_allclose(high, np.ones(8))


@pytest.mark.parametrize("preset", ["paper", "full"])
def test_one_step_of_each_action_changes_exactly_its_actuators(preset):
    config = PAPER_QUIET if preset == "paper" else FULL_SHORT
    s0 = _reset(config, jax.random.PRNGKey(11))
    before = np.asarray(s0.info["command"])
    # zero; the paper's servo at its angle
    chex.assert_trees_all_equal(before, idle_command(config))
    chex.assert_trees_all_equal(s0.pipeline_state.actuators, before)
    for a in range(config.num_actions):
        name = ACTION_NAMES[a]
        expected = np.zeros(8)
        for index, per_tick in EXPECTED_ROWS[name].items():
            expected[index] = TICKS * per_tick
        if preset == "paper" and name == "THRUST-":
            expected[:] = 0.0  # thrust range [0, 0.5]: clipped at 0
        s1 = _step(config, s0, jnp.int32(a))
        change = np.asarray(s1.info["command"]) - before
        np.testing.assert_allclose(change, expected, atol=1e-6, err_msg=name)
        # Actuators not commanded stay exactly idle.
        untouched = expected == 0.0
        np.testing.assert_array_equal(
            np.asarray(s1.pipeline_state.actuators)[untouched], before[untouched], err_msg=name
        )
        # The actuator positions are fed back in the observation (m0, m2, servo, f0, f2).
        actuators = np.asarray(s1.pipeline_state.actuators)
        np.testing.assert_allclose(np.asarray(s1.obs)[:5], actuators[[M0, M2, SERVO, F0, F2]], atol=1e-6)


def test_paper_thrust_saturates_at_half():
    s = _reset(PAPER_QUIET, jax.random.PRNGKey(12))
    thrust_up = jnp.int32(ACTION_NAMES.index("THRUST+"))
    for i in range(11):
        s = _step(PAPER_QUIET, s, thrust_up)
        expected = min(0.05 * (i + 1), 0.5)
        np.testing.assert_allclose(np.asarray(s.info["command"])[[M0, M1]], [expected, expected], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.info["command"])[[M0, M1]], [0.5, 0.5], atol=1e-7)
    # Servo stays at the paper's fixed angle whatever the action.
    assert float(s.info["command"][SERVO]) == pytest.approx(PAPER_SERVO, abs=1e-7)


# --------------------------------------------------------------------------------------------
# 3. Reward
# --------------------------------------------------------------------------------------------


def _obs(planar=0.0, bearing=0.0, altitude=0.0):
    return jnp.zeros(OBS_SIZE).at[5].set(planar).at[6].set(bearing).at[7].set(altitude)


OBS_R = _obs(planar=-0.4, bearing=0.5, altitude=0.2)
COMMAND_R = jnp.array([0.3, 0.4, 0.0, 0.9, 0.9, 0.9, 0.9, 0.9])  # ||(m0, m1, m2)|| = 0.5


def test_reward_outside_radius_is_navigate_formula():
    terms = reward_terms(EnvConfig(), OBS_R, jnp.float32(20.0), COMMAND_R)
    navigate = -(0.1 * 0.2 + 0.7 * 0.4 + 0.2 * 0.5)  # -0.4
    hover = -(0.3 * 0.2 + 0.7 * 0.4)  # -0.34
    assert float(terms["reward_success"]) == 0.0
    assert float(terms["reward_navigate"]) == pytest.approx(navigate, abs=1e-6)
    assert float(terms["reward_hover"]) == pytest.approx(hover, abs=1e-6)
    assert float(terms["reward_track"]) == pytest.approx(navigate, abs=1e-6)
    assert float(terms["reward_act"]) == pytest.approx(-0.5, abs=1e-6)
    assert float(terms["reward"]) == pytest.approx(0.95 * navigate + 0.05 * -0.5, abs=1e-6)  # -0.405


@pytest.mark.parametrize("distance", [0.0, 5.0, 10.0])
def test_reward_inside_radius_is_success_plus_hover(distance):
    terms = reward_terms(EnvConfig(), OBS_R, jnp.float32(distance), COMMAND_R)
    hover = -(0.3 * 0.2 + 0.7 * 0.4)
    assert float(terms["reward_success"]) == 1.0
    assert float(terms["reward_track"]) == pytest.approx(hover, abs=1e-6)
    assert float(terms["reward"]) == pytest.approx(1.0 + 0.95 * hover - 0.05 * 0.5, abs=1e-6)  # 0.652


def test_reward_success_radius_is_a_config_field():
    config = EnvConfig(success_radius_m=jnp.float32(15.0))
    assert float(reward_terms(config, OBS_R, jnp.float32(14.9), COMMAND_R)["reward_success"]) == 1.0
    assert float(reward_terms(config, OBS_R, jnp.float32(15.1), COMMAND_R)["reward_success"]) == 0.0
    assert float(reward_terms(EnvConfig(), OBS_R, jnp.float32(10.01), COMMAND_R)["reward_success"]) == 0.0


def test_reward_act_is_minus_norm_of_motor_commands_only():
    command = jnp.array([0.6, 0.0, -0.8, 1.0, 1.0, -1.0, 1.0, -1.0])
    terms = reward_terms(EnvConfig(), _obs(), jnp.float32(50.0), command)
    assert float(terms["reward_act"]) == pytest.approx(-1.0, abs=1e-6)
    weighted = reward_terms(EnvConfig(action_weight=jnp.float32(2.0)), _obs(), jnp.float32(50.0), command)
    assert float(weighted["reward_act"]) == pytest.approx(-2.0, abs=1e-6)
    idle = reward_terms(EnvConfig(), _obs(), jnp.float32(50.0), jnp.zeros(8))
    assert float(idle["reward_act"]) == pytest.approx(0.0, abs=1e-5)
    assert float(idle["reward"]) == pytest.approx(0.0, abs=1e-5)


def test_reward_total_is_clipped_to_unit_interval_unless_switched_off():
    big_success = EnvConfig(w_success=jnp.float32(5.0))
    unclipped_inside = 5.0 + 0.95 * -0.34 - 0.05 * 0.5  # 4.652
    assert float(reward_terms(big_success, OBS_R, jnp.float32(1.0), COMMAND_R)["reward"]) == 1.0
    no_clip = big_success.replace(reward_clip=False)
    assert float(reward_terms(no_clip, OBS_R, jnp.float32(1.0), COMMAND_R)["reward"]) == pytest.approx(
        unclipped_inside, abs=1e-5
    )
    big_track = EnvConfig(w_track=jnp.float32(10.0))
    assert float(reward_terms(big_track, OBS_R, jnp.float32(50.0), COMMAND_R)["reward"]) == -1.0
    assert float(
        reward_terms(big_track.replace(reward_clip=False), OBS_R, jnp.float32(50.0), COMMAND_R)["reward"]
    ) == pytest.approx(10.0 * -0.4 - 0.05 * 0.5, abs=1e-5)


def test_crash_penalty_is_paid_once_after_the_clip():
    config = EnvConfig(w_track=jnp.float32(10.0), crash_penalty=jnp.float32(50.0))
    flying = reward_terms(config, OBS_R, jnp.float32(50.0), COMMAND_R)
    crashed = reward_terms(config, OBS_R, jnp.float32(50.0), COMMAND_R, crashed=jnp.bool_(True))
    assert float(flying["reward"]) == -1.0 and float(flying["reward_crash"]) == 0.0
    assert float(crashed["reward"]) == pytest.approx(-51.0) and float(crashed["reward_crash"]) == -1.0
    paper = reward_terms(EnvConfig(), OBS_R, jnp.float32(50.0), COMMAND_R, crashed=jnp.bool_(True))
    assert float(paper["reward"]) == float(
        reward_terms(EnvConfig(), OBS_R, jnp.float32(50.0), COMMAND_R)["reward"]
    )


def test_altitude_hold_term_is_paid_after_the_clip_and_peaks_at_the_target_altitude():
    # inside: clipped to 1
    config = EnvConfig(w_success=jnp.float32(5.0), w_altitude_hold=jnp.float32(0.5))
    on = reward_terms(config, OBS_R, jnp.float32(1.0), COMMAND_R, altitude_error_m=jnp.float32(0.0))
    off = reward_terms(config, OBS_R, jnp.float32(1.0), COMMAND_R, altitude_error_m=jnp.float32(-2.0))
    assert float(on["reward"]) == pytest.approx(1.5) and float(on["reward_altitude_hold"]) == pytest.approx(
        1.0
    )
    # one scale (2 m) low
    assert float(off["reward_altitude_hold"]) == pytest.approx(math.exp(-1.0), abs=1e-6)
    wide = config.replace(altitude_hold_scale_m=jnp.float32(4.0))
    assert float(
        reward_terms(wide, OBS_R, jnp.float32(1.0), COMMAND_R, altitude_error_m=jnp.float32(2.0))["reward"]
    ) == (pytest.approx(1.0 + 0.5 * math.exp(-0.25), abs=1e-6))
    # no error given: the observation's, 1 m
    observed = reward_terms(config, _obs(altitude=0.01), jnp.float32(1.0), COMMAND_R)
    assert float(observed["reward_altitude_hold"]) == pytest.approx(math.exp(-0.25), abs=1e-5)
    for reward in ("ours", "paper"):  # off unless asked
        plain = make_config(reward=reward)
        assert float(plain.w_altitude_hold) == 0.0
        assert float(
            reward_terms(plain, OBS_R, jnp.float32(20.0), COMMAND_R, altitude_error_m=jnp.float32(0.0))[
                "reward"
            ]
        ) == (float(reward_terms(plain, OBS_R, jnp.float32(20.0), COMMAND_R)["reward"]))


def test_altitude_hold_term_near_the_target_only_falls_with_the_planar_distance():
    config = EnvConfig(w_altitude_hold=jnp.float32(1.0), altitude_hold_planar_m=jnp.float32(20.0))
    hold = lambda planar_m, cfg=config: float(  # noqa: E731
        reward_terms(
            cfg,
            OBS_R,
            jnp.float32(50.0),
            COMMAND_R,
            altitude_error_m=jnp.float32(0.0),
            planar_distance_m=planar_m,
        )["reward_altitude_hold"]
    )
    assert hold(jnp.float32(0.0)) == pytest.approx(1.0)
    assert hold(jnp.float32(20.0)) == pytest.approx(math.exp(-1.0), abs=1e-6)  # one radius out
    assert hold(jnp.float32(40.0)) == pytest.approx(math.exp(-4.0), abs=1e-6)
    # radius 0: everywhere, as before
    assert hold(jnp.float32(40.0), EnvConfig(w_altitude_hold=jnp.float32(1.0))) == 1.0
    assert float(EnvConfig().altitude_hold_planar_m) == 0.0


def test_the_env_pays_the_altitude_hold_term_from_the_true_altitude_error():
    # about 1 m above the 100 m spawn
    near = dict(target_altitude_range_m=jnp.array([101.0, 101.0]), **NOISE_OFF)
    config, plain_config = paper_config(w_altitude_hold=jnp.float32(0.5), **near), paper_config(**near)
    s, plain = _reset(config, jax.random.PRNGKey(3)), _reset(plain_config, jax.random.PRNGKey(3))
    for _ in range(3):
        s, plain = _step(config, s, jnp.int32(1)), _step(plain_config, plain, jnp.int32(1))
    error_m = float(s.metrics["altitude_error_m"])
    true_error_m = float(-s.pipeline_state.position_ned[2] + s.info["target_ned"][2])
    assert error_m == pytest.approx(true_error_m, abs=1e-4)
    expected = math.exp(-((error_m / 2.0) ** 2))
    assert 0.2 < expected < 1.0  # a point on the slope, not 0 or the peak
    assert float(s.metrics["reward_altitude_hold"]) == pytest.approx(expected, abs=1e-5)
    assert float(s.reward) == pytest.approx(float(plain.reward) + 0.5 * expected, abs=1e-5)


def test_reward_weights_can_be_swept_with_vmap():
    weights = jnp.array([0.0, 0.5, 0.95])
    configs = jax.vmap(lambda w: EnvConfig(w_track=w))(weights)
    rewards = jax.vmap(lambda cfg: reward_terms(cfg, OBS_R, jnp.float32(20.0), COMMAND_R)["reward"])(configs)
    np.testing.assert_allclose(rewards, weights * -0.4 - 0.025, atol=1e-6)


# --------------------------------------------------------------------------------------------
# 4. Observation of hand-made states
# --------------------------------------------------------------------------------------------


def test_observe_target_due_east_with_yaw_north():
    blimp = rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0)
    obs = np.asarray(observe(blimp, jnp.array([0.0, 30.0, -50.0])))
    np.testing.assert_allclose(obs[:5], 0.0, atol=1e-7)
    assert obs[5] == pytest.approx(30.0 / (100.0 * math.sqrt(2.0)), abs=1e-6)
    assert obs[6] == pytest.approx(0.5, abs=1e-6)  # target to the right
    assert obs[7] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(obs[8:], 0.0, atol=1e-6)


def test_observe_target_below_is_positive_altitude_difference():
    blimp = rest_state(jnp.array([10.0, -20.0, -50.0]), 0.0)
    obs = np.asarray(observe(blimp, jnp.array([50.0, -20.0, -20.0])))  # 40 m north, 30 m lower
    assert obs[5] == pytest.approx(40.0 / (100.0 * math.sqrt(2.0)), abs=1e-6)
    assert obs[6] == pytest.approx(0.0, abs=1e-6)
    assert obs[7] == pytest.approx(0.3, abs=1e-6)
    above = np.asarray(observe(blimp, jnp.array([50.0, -20.0, -90.0])))
    assert above[7] == pytest.approx(-0.4, abs=1e-6)


def test_observe_bearing_is_relative_to_the_nose():
    facing_east = rest_state(jnp.array([0.0, 0.0, -50.0]), jnp.pi / 2)
    north = np.asarray(observe(facing_east, jnp.array([60.0, 0.0, -50.0])))
    assert north[6] == pytest.approx(-0.5, abs=1e-5)  # target to the left
    ahead = np.asarray(observe(facing_east, jnp.array([0.0, 60.0, -50.0])))
    assert ahead[6] == pytest.approx(0.0, abs=1e-5)
    behind_left = np.asarray(observe(facing_east, jnp.array([1.0, -60.0, -50.0])))
    assert behind_left[6] == pytest.approx(-1.0 + 1.0 / (60.0 * math.pi), abs=1e-3)


def test_observe_clips_far_targets_and_scales_speeds_and_actuators():
    actuators = jnp.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    blimp = rest_state(jnp.array([0.0, 0.0, -50.0]), jnp.pi / 2).replace(
        velocity_body=jnp.array([4.0, 0.0, 1.0]), actuators=actuators
    )
    obs = np.asarray(observe(blimp, jnp.array([1000.0, 1000.0, -400.0])))
    np.testing.assert_allclose(obs[:5], [0.1, 0.3, 0.4, 0.5, 0.7], atol=1e-7)  # m0, m2, servo, f0, f2
    assert obs[5] == 1.0  # 1414 m planar, clipped
    assert obs[7] == -1.0  # 350 m above, clipped
    assert obs[8] == pytest.approx(math.sqrt(17.0) / 8.0, abs=1e-5)  # |V| / 8
    assert obs[9] == pytest.approx(0.5, abs=1e-5)  # level, 1 m/s down (sinking) / 2
    np.testing.assert_allclose(
        np.asarray(OBS_SCALE, np.float64)[5:8], [100 * math.sqrt(2), math.pi, 100], rtol=1e-6
    )


# --------------------------------------------------------------------------------------------
# 5. Resets re-sample conditions
# --------------------------------------------------------------------------------------------


def test_full_preset_reset_draws_new_conditions_per_key():
    a = _reset(FULL_SHORT, jax.random.PRNGKey(1))
    b = _reset(FULL_SHORT, jax.random.PRNGKey(2))
    for name in ("buoyancy", "trim_mass", "temperature_offset", "turbulence", "motor_constant"):
        assert float(getattr(a.info["params"], name)) != float(getattr(b.info["params"], name)), name
    assert not np.allclose(a.info["params"].wind, b.info["params"].wind)
    assert not np.allclose(a.info["target_ned"], b.info["target_ned"])
    for s in (a, b):
        p = s.info["params"]
        assert 0.8 <= float(p.buoyancy) <= 1.05
        assert float(jnp.linalg.norm(p.wind[:2])) <= 5.0 + 1e-5 and float(p.wind[2]) == 0.0
        t = np.asarray(s.info["target_ned"])
        assert np.all(np.abs(t[:2]) <= 100.0) and 5.0 <= -t[2] <= 200.0


def test_paper_preset_randomises_target_but_not_conditions(paper_batch):
    s = paper_batch
    np.testing.assert_array_equal(np.asarray(s.info["params"].buoyancy), 1.0)
    np.testing.assert_array_equal(np.asarray(s.info["params"].wind), 0.0)
    targets = np.asarray(s.info["target_ned"])
    assert len({tuple(t) for t in targets.round(4)}) == BATCH  # all distinct


def test_spawn_altitude_is_fixed_on_the_paper_preset_and_drawn_on_the_full_one(paper_batch, full_batch):
    np.testing.assert_array_equal(np.asarray(paper_batch.pipeline_state.position_ned[:, 2]), -100.0)
    altitude = -np.asarray(full_batch.pipeline_state.position_ned[:, 2])
    assert altitude.min() >= 30.0 and altitude.max() <= 130.0 and altitude.std() > 15.0
    target_altitude = -np.asarray(full_batch.info["target_ned"][:, 2])
    assert target_altitude.min() >= 20.0 and target_altitude.max() <= 150.0


def test_auto_reset_draws_new_episode_and_keeps_final_observation(short_rollouts):
    auto, not_ended = short_rollouts
    for i in (1, 2):
        assert float(auto[i].done) == 0.0
    assert float(not_ended.done) == 0.0 and int(not_ended.info["steps"]) == 1
    before, after = auto[2], auto[3]
    assert float(after.done) == 1.0
    # New target and freshly drawn conditions.
    assert not np.allclose(after.info["target_ned"], before.info["target_ned"])
    assert float(after.info["params"].buoyancy) != float(before.info["params"].buoyancy)
    assert not np.allclose(after.info["params"].wind, before.info["params"].wind)
    # final_obs: the observation the episode ended on (= the same step without the episode end).
    # (rtol: numpy's default, 1e-7; chex's is 1e-6)
    chex.assert_trees_all_close(after.info["final_obs"], not_ended.obs, atol=1e-6, rtol=1e-7)
    chex.assert_trees_all_close(
        after.info["final_obs"],
        observe(not_ended.pipeline_state, before.info["target_ned"]),
        atol=1e-6,
        rtol=1e-7,
    )
    # obs: the new episode's first observation, at rest at a fresh spawn point, idle actuators.
    # The full preset draws the spawn altitude in [30, 130] m per episode.
    np.testing.assert_allclose(after.pipeline_state.position_ned[:2], 0.0, atol=1e-6)
    assert 30.0 <= -float(after.pipeline_state.position_ned[2]) <= 130.0
    assert float(after.pipeline_state.position_ned[2]) != float(auto[0].pipeline_state.position_ned[2])
    np.testing.assert_array_equal(np.asarray(after.pipeline_state.velocity_body), 0.0)
    chex.assert_trees_all_close(
        after.obs, observe(after.pipeline_state, after.info["target_ned"]), atol=1e-6, rtol=1e-7
    )
    np.testing.assert_array_equal(np.asarray(after.obs)[:5], 0.0)
    assert not np.allclose(after.obs, after.info["final_obs"])
    # Episode bookkeeping restarts; the metrics describe the episode that ended.
    assert int(after.info["steps"]) == 0
    np.testing.assert_array_equal(np.asarray(after.info["command"]), 0.0)
    assert float(after.info["episode_return"]) == 0.0
    expected_return = sum(float(s.reward) for s in auto[1:])
    assert float(after.metrics["episode_return"]) == pytest.approx(expected_return, abs=1e-5)
    assert float(after.metrics["episode_steps"]) == 3.0
    chex.assert_trees_all_close(not_ended.info["target_ned"], before.info["target_ned"], rtol=1e-7)


# --------------------------------------------------------------------------------------------
# 6. Truncation vs termination
# --------------------------------------------------------------------------------------------


def test_time_limit_truncates_without_crash(short_rollouts):
    auto, not_ended = short_rollouts
    for s in auto[1:3]:
        assert float(s.done) == 0.0 and float(s.info["truncation"]) == 0.0
        assert float(s.metrics["crashed"]) == 0.0
    last = auto[3]
    assert float(last.done) == 1.0
    assert float(last.info["truncation"]) == 1.0
    assert float(last.metrics["crashed"]) == 0.0
    # The metrics describe the ending state: altitude above the target (+) and 3-D distance to it.
    end_position = np.asarray(not_ended.pipeline_state.position_ned)
    target = np.asarray(not_ended.info["target_ned"])
    assert end_position[2] < -25.0  # far from the ground (the full preset spawns at 30-130 m)
    assert float(last.metrics["altitude_error_m"]) == pytest.approx(-end_position[2] + target[2], abs=1e-3)
    assert float(last.metrics["distance_m"]) == pytest.approx(
        float(np.linalg.norm(target - end_position)), abs=1e-3
    )


def test_touching_ground_terminates_without_truncation():
    s = _reset(CRASH, jax.random.PRNGKey(5))
    for _ in range(10):
        s = _step(CRASH, s, jnp.int32(0))
        if float(s.done):
            break
    assert float(s.done) == 1.0
    assert float(s.metrics["crashed"]) == 1.0
    assert float(s.info["truncation"]) == 0.0
    assert float(s.metrics["episode_steps"]) < 10.0
    # Auto-reset put the blimp back at the 1 m spawn point.
    np.testing.assert_allclose(s.pipeline_state.position_ned, [0.0, 0.0, -1.0], atol=1e-6)
    assert int(s.info["steps"]) == 0


def test_the_crash_step_pays_the_crash_penalty():
    penalised = CRASH.replace(crash_penalty=jnp.float32(50.0))
    plain, s = _reset(CRASH, jax.random.PRNGKey(5)), _reset(penalised, jax.random.PRNGKey(5))
    for _ in range(10):
        plain, s = _step(CRASH, plain, jnp.int32(0)), _step(penalised, s, jnp.int32(0))
        if float(s.done):
            break
    assert float(s.metrics["crashed"]) == 1.0 and float(s.metrics["reward_crash"]) == -1.0
    assert float(s.reward) == pytest.approx(float(plain.reward) - 50.0, abs=1e-4)
    assert -1.0 <= float(plain.reward) <= 1.0


def test_crash_on_the_last_step_is_a_termination():
    s = _reset(CRASH, jax.random.PRNGKey(5))
    s = _step(CRASH, s, jnp.int32(0))
    assert float(s.done) == 0.0 and float(s.pipeline_state.position_ned[2]) < 0.0
    limit = CRASH.episode_steps
    s = s.replace(info={**s.info, "steps": jnp.int32(limit - 1)})  # next step reaches the time limit
    for _ in range(10):
        s = _step(CRASH, s, jnp.int32(0))
        if float(s.done):
            break
        s = s.replace(info={**s.info, "steps": jnp.int32(limit - 1)})
    assert float(s.done) == 1.0
    assert float(s.metrics["crashed"]) == 1.0
    assert float(s.info["truncation"]) == 0.0
    assert float(s.metrics["episode_steps"]) == float(limit)


def test_ground_strike_during_a_step_terminates():
    s = _reset(PAPER_QUIET, jax.random.PRNGKey(6))
    # 0.2 m above the ground, sinking at 3 m/s: it reaches the ground in the first tick of the step.
    blimp = s.pipeline_state.replace(
        position_ned=jnp.array([0.0, 0.0, -0.2]), velocity_body=jnp.array([0.0, 0.0, 3.0])
    )
    s = _step(PAPER_QUIET, s.replace(pipeline_state=blimp), jnp.int32(0))
    assert float(s.metrics["crashed"]) == 1.0
    assert float(s.done) == 1.0
    assert float(s.info["truncation"]) == 0.0


# --------------------------------------------------------------------------------------------
# 7. Config validation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: EnvConfig(preset="nope"), "preset"),
        (lambda: EnvConfig(w_track=-1.0), "w_track"),
        (lambda: EnvConfig(obs_noise_std=jnp.float32(2.0)), "obs_noise_std"),
        (lambda: EnvConfig(success_radius_m=jnp.float32(float("nan"))), "success_radius_m"),
        (lambda: EnvConfig(episode_steps=0), "episode_steps"),
        (lambda: EnvConfig(dt=0.0), "dt"),
        (lambda: EnvConfig(spawn_altitude_range_m=jnp.array([0.5, 100.0])), "spawn_altitude_range_m"),
        (lambda: EnvConfig(buoyancy_range=jnp.array([1.0, 0.5])), "buoyancy_range"),
        (lambda: make_config("full", thrust_range=[0.5, -0.5]), "thrust_range"),
        (lambda: make_config("bogus"), "preset"),
        (lambda: EnvConfig().replace(w_act=jnp.float32(-0.1)), "w_act"),
    ],
)
def test_invalid_config_raises_value_error_naming_the_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_invalid_range_given_as_a_list_raises_value_error():
    with pytest.raises(ValueError, match="buoyancy_range"):
        EnvConfig(buoyancy_range=[5.0, 0.5])


def test_valid_overrides_are_accepted():
    config = make_config("full", w_track=0.5, buoyancy_range=[0.9, 0.9], episode_steps=10)
    assert config.preset == "full" and config.episode_steps == 10
    assert float(config.w_track) == 0.5
    np.testing.assert_allclose(config.buoyancy_range, [0.9, 0.9])


# --------------------------------------------------------------------------------------------
# 8. jit and vmap
# --------------------------------------------------------------------------------------------


def test_vmapped_step_matches_unbatched_step(paper_noisy, paper_batch):
    """jax.jit(jax.vmap(env.step)) on 64 envs gives, for one of them, what the unbatched step gives."""
    actions = jax.random.randint(jax.random.PRNGKey(9), (3, BATCH), 0, 7)
    batched = paper_batch
    index = 2
    single = _reset(paper_noisy.config, jax.random.split(jax.random.PRNGKey(0), BATCH)[index])
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[index], batched), single, atol=1e-5, rtol=1e-5)
    for a in actions:
        batched = paper_noisy.vstep(batched, a)
        single = _step(paper_noisy.config, single, a[index])
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[index], batched), single, atol=1e-5, rtol=1e-5)
    # Each env has its own random stream: the noisy observations differ across the batch.
    obs = np.asarray(batched.obs)
    assert not np.allclose(obs[0], obs[1])
    assert len({tuple(k) for k in np.asarray(batched.info["key"]).tolist()}) == BATCH


class _IncrementAsFeedback:
    """`Increment`'s tick, but not an `Increment`: `step_with` runs it through the per-tick loop."""

    def __init__(self, delta):
        self.delta = delta

    def tick(self, carry, blimp, target_ned, command):
        return carry, command + self.delta


def test_open_loop_ticks_match_the_per_tick_loop_on_a_batch_with_ground_strikes():
    """`step` runs an action's ticks in one `dynamics.advance` (components first once per step);
    the generic per-tick loop of `step_with` must give the same states, rewards and episode ends,
    for noisy envs, for crashes inside a step and across auto-resets."""
    config = CRASH.replace(obs_noise_std=jnp.float32(0.05), action_noise_std=jnp.float32(0.05))
    env = BlimpEnv(config)
    delta_of = jax.vmap(lambda a: action_table(config)[a])

    @jax.jit
    def both(states, actions):
        deltas = delta_of(actions)
        fast = jax.vmap(lambda s, d: env.step_with(s, Increment(d), ())[0])(states, deltas)
        slow = jax.vmap(lambda s, d: env.step_with(s, _IncrementAsFeedback(d), ())[0])(states, deltas)
        return fast, slow

    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 16))
    crashes = 0.0
    for i in range(12):
        actions = jax.random.randint(jax.random.PRNGKey(100 + i), (16,), 0, env.action_size)
        fast, slow = both(states, actions)
        chex.assert_trees_all_close(fast, slow, atol=1e-4, rtol=1e-5)
        chex.assert_trees_all_equal(fast.done, slow.done)
        crashes += float(jnp.sum(fast.metrics["crashed"]))
        states = fast
    assert crashes >= 8  # the half-lift blimps spawned at 1 m strike the ground within the run
