"""Exploration (train/explore.py): epsilon-greedy unchanged at repeat 1, ez-greedy's repeats and their lengths."""

import jax
import jax.numpy as jnp
import numpy as np

from train import explore

N, A = 4096, 7


def _keys(seed):
    k = jax.random.split(jax.random.PRNGKey(seed), 2)
    return k[0], k[1], jax.random.fold_in(k[1], 1)


def test_repeat_one_is_plain_epsilon_greedy():
    greedy = jnp.full((N,), 3, jnp.int32)
    k_explore, k_random, k_length = _keys(0)
    action, repeat = explore.choose(greedy, explore.init(N), 0.25, (k_explore, k_random, k_length), N, A, 1, 2.0)
    # The trainer's formula before ez-greedy existed: the same draws, the same actions.
    was = jnp.where(jax.random.uniform(k_explore, (N,)) < 0.25, jax.random.randint(k_random, (N,), 0, A), greedy)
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
        assert np.all(taken[:k, env] == taken[0, env]) and np.all(taken[k:, env] == A), (env, k, taken[:, env])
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
