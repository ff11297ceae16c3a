"""Episodes that start on their target (`EnvConfig.on_target_share`): the share, the rest unchanged, and
evaluations that fly the task's episodes whatever a policy trained with."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import make_config
from train.common.evaluate import episode_starts, task_episodes

EPISODES = 2000


def _episodes(share: float):
    env = BlimpEnv(make_config("paper", reward="task", on_target_share=share))
    keys = jax.random.split(jax.random.PRNGKey(3), EPISODES)
    blimp, params, target_ned = jax.jit(jax.vmap(env.sample_episode))(keys)
    return np.asarray(blimp.position_ned), np.asarray(params.buoyancy), np.asarray(target_ned)


@pytest.fixture(scope="module")
def drawn():
    return {share: _episodes(share) for share in (0.0, 0.3, 1.0)}


def test_share_one_starts_every_episode_on_its_target(drawn):
    spawn, _, target = drawn[1.0]
    np.testing.assert_array_equal(target, spawn)
    np.testing.assert_allclose(spawn[:, 2], -100.0)  # the paper's spawn at 100 m


def test_share_zero_starts_none_on_its_target(drawn):
    spawn, _, target = drawn[0.0]
    assert np.all(np.linalg.norm(target - spawn, axis=1) > 0.0)


def test_a_share_moves_that_share_of_targets_and_leaves_the_rest_as_they_were(drawn):
    spawn0, buoyancy0, target0 = drawn[0.0]
    spawn, buoyancy, target = drawn[0.3]
    np.testing.assert_array_equal(spawn, spawn0)  # the episode's other draws are its own
    np.testing.assert_array_equal(buoyancy, buoyancy0)
    moved = np.any(target != target0, axis=1)
    np.testing.assert_array_equal(target[moved], spawn[moved])
    np.testing.assert_array_equal(target[~moved], target0[~moved])
    # binomial(2000, 0.3): std 20.5 episodes; 4.5 sigma either side
    assert abs(moved.sum() - 0.3 * EPISODES) < 92, moved.sum()


def test_the_evaluations_fly_the_tasks_episodes_whatever_the_training_share():
    config = make_config("paper", reward="task", on_target_share=1.0)
    evaluation = task_episodes(config)
    assert float(evaluation.on_target_share) == 0.0 and not evaluation.auto_reset
    starts = jax.jit(lambda env: episode_starts(env, jax.random.PRNGKey(0), 64), static_argnums=0)
    task = starts(BlimpEnv(make_config("paper", reward="task")))
    flown = starts(BlimpEnv(evaluation))
    np.testing.assert_array_equal(flown.info["target_ned"], task.info["target_ned"])
    assert float(jnp.min(jnp.linalg.norm(flown.info["target_ned"][:, :2], axis=1))) > 0.0
    # a stacked config (one row per sweep member) keeps its shape
    stacked = jax.tree.map(lambda x: jnp.stack([x, x]), config)
    assert task_episodes(stacked).on_target_share.shape == (2,)
