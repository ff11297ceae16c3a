"""The on-device replay buffer and the n-step transition, against hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.qrdqn import replay

GAMMA = 0.9


def window(rewards, dones, crashes):
    """A window of n one-step transitions for 1 env: obs = step index, next_obs = index + 1."""
    n = len(rewards)
    obs = jnp.arange(n, dtype=jnp.float32)[:, None, None] * jnp.ones((n, 1, 2))
    return (
        replay.Transition(
            obs=obs,
            action=jnp.arange(n, dtype=jnp.int32)[:, None],
            reward=jnp.asarray(rewards, jnp.float32)[:, None],
            next_obs=obs + 1.0,
            discount=GAMMA * (1.0 - jnp.asarray(crashes, jnp.float32))[:, None],
        ),
        jnp.asarray(dones, jnp.float32)[:, None],
    )


def test_n_step_without_episode_end():
    w, done = window([1.0, 2.0, 4.0], [0, 0, 0], [0, 0, 0])
    t = replay.n_step(w, done, GAMMA)
    assert float(t.reward[0]) == pytest.approx(1.0 + GAMMA * 2.0 + GAMMA**2 * 4.0)
    assert float(t.discount[0]) == pytest.approx(GAMMA**3)
    np.testing.assert_allclose(t.next_obs[0], [3.0, 3.0])  # the observation 3 steps on
    np.testing.assert_allclose(t.obs[0], [0.0, 0.0])
    assert int(t.action[0]) == 0


def test_n_step_stops_at_truncation_and_bootstraps_from_its_final_obs():
    # step 1 truncated; step 2 is a new episode
    w, done = window([1.0, 2.0, 4.0], [0, 1, 0], [0, 0, 0])
    t = replay.n_step(w, done, GAMMA)
    assert float(t.reward[0]) == pytest.approx(1.0 + GAMMA * 2.0)
    assert float(t.discount[0]) == pytest.approx(GAMMA**2)
    np.testing.assert_allclose(t.next_obs[0], [2.0, 2.0])


def test_n_step_stops_at_a_crash_without_bootstrap():
    w, done = window([1.0, -1.0, 4.0], [1, 0, 0], [1, 0, 0])
    t = replay.n_step(w, done, GAMMA)
    assert float(t.reward[0]) == pytest.approx(1.0)
    assert float(t.discount[0]) == 0.0


def test_one_step_window_is_the_one_step_transition():
    w, done = window([3.0], [0], [0])
    t = replay.n_step(w, done, GAMMA)
    assert float(t.reward[0]) == 3.0 and float(t.discount[0]) == pytest.approx(GAMMA)


def _batch(value: float, num_envs: int = 3) -> replay.Transition:
    return replay.Transition(
        obs=jnp.full((num_envs, 2), value),
        action=jnp.zeros(num_envs, jnp.int32),
        reward=jnp.full(num_envs, value),
        next_obs=jnp.zeros((num_envs, 2)),
        discount=jnp.ones(num_envs),
    )


def test_add_wraps_and_invalid_rows_are_not_counted():
    buffer = replay.init(2, 3, 2)  # 2 slots of 3 envs
    buffer = replay.add(buffer, _batch(1.0), valid=False)
    assert int(buffer.size) == 0 and int(buffer.position) == 0
    for value in (2.0, 3.0, 4.0):
        buffer = replay.add(buffer, _batch(value))
    assert int(buffer.size) == 2 and int(buffer.position) == 1
    np.testing.assert_allclose(buffer.data.reward, [[4.0] * 3, [3.0] * 3])
    sample = replay.sample(buffer, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(sample.reward).tolist()) == {3.0, 4.0}


def test_sample_reads_only_filled_slots():
    buffer = replay.add(replay.init(4, 3, 2), _batch(7.0))
    sample = replay.sample(buffer, jax.random.PRNGKey(1), 128)
    assert set(np.asarray(sample.reward).tolist()) == {7.0}


def test_sharded_samples_sum_to_the_whole_sample():
    """Each device's sample of its own envs, summed over devices, is the one-device sample."""
    buffer = replay.init(3, 8, 2)
    for t in range(3):
        rows = replay.Transition(
            obs=jnp.arange(16.0).reshape(8, 2) + 100 * t,
            action=jnp.arange(8, dtype=jnp.int32) + 10 * t,
            reward=jnp.arange(8.0) + 10 * t,
            next_obs=-jnp.arange(16.0).reshape(8, 2),
            discount=jnp.full(8, 0.5 + t),
        )
        buffer = replay.add(buffer, rows)
    key = jax.random.PRNGKey(3)
    whole = replay.sample(buffer, key, 50)

    def shard(d):  # device d of 4 holds envs 2d, 2d + 1
        return buffer.replace(data=jax.tree.map(lambda x: x[:, 2 * d : 2 * d + 2], buffer.data))

    shards = [replay.sample(shard(d), key, 50, num_envs=8, env_offset=2 * d) for d in range(4)]
    for name in ("obs", "action", "reward", "next_obs", "discount"):
        np.testing.assert_array_equal(sum(getattr(s, name) for s in shards), getattr(whole, name))
    assert len(set(np.asarray(whole.reward).tolist())) > 10  # rows from every slot and env
