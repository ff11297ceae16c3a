"""The on-device replay buffer and the n-step transition, against hand-computed cases."""

import jax.numpy as jnp
import numpy as np
import pytest

from train import replay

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
    w, done = window([1.0, 2.0, 4.0], [0, 1, 0], [0, 0, 0])  # step 1 truncated; step 2 is a new episode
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


def test_add_wraps_and_invalid_rows_are_not_counted():
    buffer = replay.init(5, 2)
    batch = lambda v: replay.Transition(  # noqa: E731
        obs=jnp.full((3, 2), v),
        action=jnp.zeros(3, jnp.int32),
        reward=jnp.full(3, v),
        next_obs=jnp.zeros((3, 2)),
        discount=jnp.ones(3),
    )
    buffer = replay.add(buffer, batch(1.0), valid=False)
    assert int(buffer.size) == 0 and int(buffer.position) == 0
    buffer = replay.add(buffer, batch(2.0))
    buffer = replay.add(buffer, batch(3.0))
    assert int(buffer.size) == 5 and int(buffer.position) == 1
    np.testing.assert_allclose(buffer.data.reward, [3.0, 2.0, 2.0, 3.0, 3.0])
    sample = replay.sample(buffer, __import__("jax").random.PRNGKey(0), 64)
    assert set(np.asarray(sample.reward).tolist()) <= {2.0, 3.0}
