"""Exploration (train/qrdqn/explore.py): epsilon-greedy unchanged at repeat 1, ez-greedy's repeats and their
lengths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.qrdqn import explore

N, A = 4096, 7


def _keys(seed):
    k = jax.random.split(jax.random.PRNGKey(seed), 2)
    return k[0], k[1], jax.random.fold_in(k[1], 1)


def test_repeat_one_is_plain_epsilon_greedy():
    greedy = jnp.full((N,), 3, jnp.int32)
    k_explore, k_random, k_length = _keys(0)
    action, repeat = explore.choose(
        greedy, explore.init(N), 0.25, (k_explore, k_random, k_length), N, A, 1, 2.0
    )
    # The trainer's formula before ez-greedy existed: the same draws, the same actions.
    was = jnp.where(
        jax.random.uniform(k_explore, (N,)) < 0.25, jax.random.randint(k_random, (N,), 0, A), greedy
    )
    np.testing.assert_array_equal(action, was)
    assert int(jnp.sum(repeat.left)) == 0


def test_a_random_action_is_repeated_for_its_drawn_length_then_greedy_returns():
    greedy = jnp.full((N,), A, jnp.int32)  # an action no random draw gives, to tell them apart
    repeat = explore.init(N)
    first, repeat = explore.choose(greedy, repeat, 1.0, _keys(1), N, A, 8, 2.0)
    lengths = np.asarray(repeat.left) + 1
    assert np.all(np.asarray(first) < A) and lengths.min() == 1 and lengths.max() <= 8
    taken = [np.asarray(first)]
    for step in range(1, 9):  # epsilon 0 from now on: only the running repeats are random
        action, repeat = explore.choose(greedy, repeat, 0.0, _keys(100 + step), N, A, 8, 2.0)
        taken.append(np.asarray(action))
    taken = np.stack(taken)  # (9, N)
    for env in range(64):
        k = lengths[env]
        assert np.all(taken[:k, env] == taken[0, env]) and np.all(taken[k:, env] == A), (
            env,
            k,
            taken[:, env],
        )
    # zeta(2) on 1..8: P(n) = n^-2 / sum(m^-2); 4096 draws, 5 standard errors
    p = np.arange(1, 9) ** -2.0
    p /= p.sum()
    seen = np.bincount(lengths, minlength=9)[1:] / N
    assert np.all(np.abs(seen - p) < 5 * np.sqrt(p * (1 - p) / N)), (seen, p)


def test_a_repeat_ends_with_its_episode_and_a_running_one_is_not_restarted():
    greedy = jnp.zeros((N,), jnp.int32)
    _, repeat = explore.choose(greedy, explore.init(N), 1.0, _keys(2), N, A, 50, 2.0)
    done = (jnp.arange(N) % 2).astype(jnp.float32)
    after = explore.after_step(repeat, done)
    assert int(jnp.sum(after.left[1::2])) == 0
    np.testing.assert_array_equal(after.left[::2], repeat.left[::2])
    # Still repeating: epsilon 1 does not start a new action over a running one.
    going = np.asarray(after.left) > 0
    action, _ = explore.choose(greedy, after, 1.0, _keys(3), N, A, 50, 2.0)
    np.testing.assert_array_equal(np.asarray(action)[going], np.asarray(after.action)[going])


def test_the_teacher_flies_the_first_share_of_all_envs_on_every_device():
    # 8 envs over 2 devices of 4, share 0.25: global envs 0 and 1, both on device 0.
    np.testing.assert_array_equal(explore.teacher_envs(8, 0.25, jnp.int32(0), 4), [1, 1, 0, 0])
    np.testing.assert_array_equal(explore.teacher_envs(8, 0.25, jnp.int32(4), 4), [0, 0, 0, 0])
    np.testing.assert_array_equal(explore.teacher_envs(8, 0.0, jnp.int32(0), 4), [0, 0, 0, 0])


def test_the_teachers_action_moves_the_channel_furthest_from_the_pids_command():
    """From rest at idle, a target 80 m ahead and 50 m below: the PID wants thrust first (0.5 is
    10 thrust steps away), then the elevator at its stall (-0.49, 4 steps); once at its command it idles."""
    from blimpjax.control.controllers import PIDController
    from blimpjax.envs.blimp import idle_command
    from blimpjax.envs.config import make_config
    from blimpjax.physics import dynamics
    from blimpjax.physics.dynamics import F0, F1, M0, M1

    config = make_config("paper")
    pid = PIDController(config)
    target = jnp.array([80.0, 0.0, -50.0])
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -100.0]), 0.0).replace(actuators=idle_command(config))
    action, _ = explore.teacher_action(pid, pid.init(blimp), blimp, target)
    assert int(action) == 1  # THRUST+
    _, want = pid.tick(pid.init(blimp), blimp, target, blimp.actuators)
    full = blimp.actuators.at[jnp.array([M0, M1])].set(want[M0])
    action, _ = explore.teacher_action(pid, pid.init(blimp), blimp.replace(actuators=full), target)
    assert float(want[F0]) < -0.4 and int(action) == 4  # NOSE_DOWN
    there = full.at[jnp.array([F0, F1])].set(want[F0])
    action, _ = explore.teacher_action(pid, pid.init(blimp), blimp.replace(actuators=there), target)
    # IDLE: every channel within half a step of the PID's command (rudder: straight ahead)
    assert int(action) == 0


def test_in_the_trainer_the_teacher_acts_for_its_envs_and_its_episodes_stay_out_of_the_statistics():
    from train.common.sweep import env_configs
    from train.qrdqn.trainer import check_args, compile_train, make_args

    tiny = dict(
        num_envs=16, log_every=4, batch_size=32, buffer_size=256, learning_starts=0, total_steps=16 * 4 * 2
    )
    tiny |= dict(
        n_step=1, eval_episodes=0, gradient_steps=1, epsilon_start=1.0, epsilon_end=1.0, episode_steps=3
    )
    args = make_args(**tiny, teacher_share=0.5)
    check_args(args)
    init, update, _ = compile_train(args, jax.devices()[:1], donate=False)
    configs = env_configs(args.env)
    stacked = jax.tree.map(lambda x: jnp.stack([x]), configs[0])
    runner, summary = update(stacked, init(stacked, jnp.stack([jax.random.PRNGKey(0)])))
    filled = int(runner.buffer.size[0])
    assert filled == 4
    # (iterations, envs): every transition of the chunk
    actions = np.asarray(runner.buffer.data.action[0])[:filled]
    # Episodes of 3 steps from idle, targets mostly far: the PID's first wish is thrust, THRUST+.
    assert np.mean(actions[:, :8] == 1) > 0.8, actions[:, :8]
    assert np.mean(actions[:, 8:] == 1) < 0.4, actions[:, 8:]  # the agent's envs: epsilon 1, uniform
    # 4 iterations of 16 envs, staggered 3-step episodes: only the 8 agent envs' endings are counted.
    assert 0 < int(summary["episodes"][0]) <= 8 * 4 // 2 + 8


def test_the_large_margin_loss_is_zero_only_where_the_teachers_action_wins_by_the_margin():
    from train.qrdqn.losses import large_margin_loss

    q = jnp.array([[1.0, 2.0, 0.0], [3.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    action = jnp.array([1, 0, 0])
    # Row 0: a_E = 1 beats the others by 1.0 >= 0.8: 0. Row 1: by 3.0: 0. Row 2: max(0, 5.8, 0.8) - 0 = 5.8.
    assert float(large_margin_loss(q, action, jnp.ones(3))) == pytest.approx(5.8 / 3)
    # not a demonstration: no loss
    assert float(large_margin_loss(q, action, jnp.array([1.0, 1.0, 0.0]))) == 0.0
    # Row 0 with a_E = 1 winning by only 0.5: max(1 + 0.8, 1.5, 0 + 0.8) - 1.5 = 0.3.
    close = jnp.array([[1.0, 1.5, 0.0]])
    assert float(large_margin_loss(close, jnp.array([1]), jnp.ones(1))) == pytest.approx(0.3)
    grad = jax.grad(lambda v: large_margin_loss(v, jnp.array([1]), jnp.ones(1)))(close)
    # the best other action down, the teacher's up
    np.testing.assert_allclose(grad, [[1.0, -1.0, 0.0]])


def test_with_the_margin_loss_the_agent_takes_the_teachers_actions_on_the_teachers_states():
    """DQfD's margin on the rows of the teacher's envs: after a few hundred gradient steps the greedy
    action on the observations the teacher flew is the action it took there."""
    from train.common.sweep import env_configs
    from train.qrdqn.networks import greedy_action
    from train.qrdqn.trainer import check_args, compile_train, make_args

    tiny = dict(
        num_envs=16, log_every=10, batch_size=64, buffer_size=1024, learning_starts=0, total_steps=16 * 10 * 8
    )
    tiny |= dict(
        n_step=1, eval_episodes=0, gradient_steps=8, epsilon_start=1.0, epsilon_end=1.0, episode_steps=20
    )
    args = make_args(**tiny, teacher_share=0.5, teacher_margin=5.0, learning_rate=1e-3)
    check_args(args)
    init, update, network = compile_train(args, jax.devices()[:1], donate=False)
    stacked = jax.tree.map(lambda x: jnp.stack([x]), env_configs(args.env)[0])
    runner = init(stacked, jnp.stack([jax.random.PRNGKey(0)]))
    for _ in range(8):
        runner, summary = update(stacked, runner)
    filled = int(runner.buffer.size[0])
    # the teacher's envs are the first 8; each row what the network reads (with the default memory, a stack)
    obs = np.asarray(runner.buffer.data.obs[0])[:filled, :8]
    obs = obs.reshape(-1, obs.shape[-1])
    taught = np.asarray(runner.buffer.data.action[0])[:filled, :8].reshape(-1)
    params = jax.tree.map(lambda x: x[0], runner.params)
    greedy = np.asarray(greedy_action(network.apply(params, jnp.asarray(obs))))
    # 0.73 with the margin; 0.14 (about chance among 7 actions) with --teacher-margin 0.
    assert np.mean(greedy == taught) > 0.5, np.mean(greedy == taught)


def test_teacher_radius_keeps_the_margin_only_beyond_the_observed_distance():
    """--teacher-radius-m: 3-D distance from the scaled planar distance (141.42 m) and altitude
    difference (100 m), hand-computed; a memory's newest observation is its first ten values."""
    obs = np.zeros((4, 10 + 10 + 7), np.float32)  # a stack of two observations and one action
    obs[0, 5], obs[0, 7] = 20.0 / 141.42136, 10.0 / 100.0  # 22.4 m: beyond 20 m, within 25 m
    obs[1, 5], obs[1, 7] = 0.0, -0.3  # 30 m straight up
    obs[2, 5] = 1.0  # clipped planar distance: 141 m at least
    obs[3, 15], obs[3, 17] = 1.0, 1.0  # far only in the older observation: near now
    for radius, expected in ((20.0, [1, 1, 1, 0]), (25.0, [0, 1, 1, 0]), (35.0, [0, 0, 1, 0])):
        got = explore.beyond_radius(jnp.asarray(obs), radius)
        np.testing.assert_array_equal(np.asarray(got), expected, err_msg=str(radius))
    np.testing.assert_array_equal(np.asarray(explore.beyond_radius(jnp.asarray(obs), None)), [1, 1, 1, 1])


def test_the_teachers_envs_fly_the_gains_asked_for():
    """`--teacher-gains`: the teacher's envs take `teacher_action` of a PID with those gains, and the named
    sets choose differently somewhere (swift flies 4 m/s and turns faster than teacher; sphere aims above a
    low target while far from it, where swift aims at it)."""
    from blimpjax.control.controllers import PIDController
    from blimpjax.envs.blimp import BlimpEnv
    from blimpjax.envs.config import make_config
    from blimpjax.envs.pid import TEACHER_GAIN_SETS
    from blimpjax.physics.dynamics import F0, F1
    from blimpjax.physics.frames import euler_from_quat
    from blimpjax.physics.params import FLAP_STALL_COMMAND

    config = make_config("paper")
    env = BlimpEnv(config)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(4), 64))
    blimp = state.pipeline_state
    # mid-flight: at 3.5 m/s ahead, the targets where they were drawn
    cruising = state.replace(
        pipeline_state=blimp.replace(velocity_body=jnp.tile(jnp.array([3.5, 0.0, 0.0]), (64, 1)))
    )
    # ... and with the elevators full down, 4 m above a low target (20 m above the ground)
    # 20-80 m ahead: swift pitches on down, sphere (aiming above it) eases the elevators
    yaw = jax.vmap(euler_from_quat)(blimp.quaternion)[2]
    ahead_m = jnp.linspace(20.0, 80.0, 64)
    target_ned = jnp.stack([ahead_m * jnp.cos(yaw), ahead_m * jnp.sin(yaw), jnp.full(64, -20.0)], axis=1)
    actuators = blimp.actuators.at[:, :2].set(0.45).at[:, F0 : F1 + 1].set(-FLAP_STALL_COMMAND)
    descending = cruising.replace(
        pipeline_state=cruising.pipeline_state.replace(
            position_ned=blimp.position_ned.at[:, 2].set(-24.0), actuators=actuators
        ),
        info=state.info | {"target_ned": target_ned},
    )
    agent = jnp.zeros(64, jnp.int32)
    chosen = {}
    for where, state in (("cruising", cruising), ("descending", descending)):
        for name, gains in TEACHER_GAIN_SETS.items():
            action, _, own = explore.teach(
                config, state, agent, explore.init(64), 1.0, 64, jnp.int32(0), gains=gains
            )
            pid = PIDController(config, gains)
            want, _ = jax.vmap(lambda p, b, t, pid=pid: explore.teacher_action(pid, p, b, t))(
                explore.init(64).teacher, state.pipeline_state, state.info["target_ned"]
            )
            np.testing.assert_array_equal(action, want)
            np.testing.assert_array_equal(own, np.zeros(64))
            chosen[where, name] = np.asarray(action)
    assert (chosen["cruising", "teacher"] != chosen["cruising", "swift"]).any()
    assert (chosen["descending", "swift"] != chosen["descending", "sphere"]).any()
