"""Peer libraries run `BlimpGymEnv` unchanged: Stable-Baselines3's env checker and sb3-contrib's QR-DQN.

Skipped where sb3-contrib is not installed (`pip install -e ".[peers]"`, with torch pinned to a
CPU build).
"""

import numpy as np
import pytest

sb3_contrib = pytest.importorskip("sb3_contrib")

from stable_baselines3.common.env_checker import check_env as sb3_check_env  # noqa: E402

from blimpjax.integrations.gym import BlimpGymEnv  # noqa: E402


def test_sb3_env_checker_accepts_the_env():
    sb3_check_env(BlimpGymEnv(), warn=True)


def test_sb3_qrdqn_learns_on_the_env_unchanged():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch 32: one thread is fastest, and never waits on a busy core
    try:
        _learn_and_predict()
    finally:
        torch.set_num_threads(threads)


def _learn_and_predict():
    env = BlimpGymEnv()
    model = sb3_contrib.QRDQN(
        "MlpPolicy",
        env,
        learning_starts=100,
        buffer_size=2_000,
        batch_size=32,
        train_freq=4,
        target_update_interval=100,
        policy_kwargs=dict(net_arch=[64, 64], n_quantiles=13),
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=500)
    assert model.num_timesteps == 500 and model._n_updates == (500 - 100) // 4
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    _, reward, terminated, truncated, _ = env.step(int(action))
    assert np.isfinite(reward) and not terminated and not truncated
