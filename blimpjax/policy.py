"""Run an exported policy with numpy alone (no JAX, no Flax): for a blimp's onboard computer.

    from blimpjax.policy import NumpyPolicy
    policy = NumpyPolicy.load("checkpoints/paper-qrdqn/policy.npz")
    action = policy.act(observation)        # one observation (10,) -> int; a batch (n, 10) -> (n,)

`policy.npz` holds the quantile network's weights and the metadata needed to run it: the
observation layout and scales, the action names and the preset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1


class NumpyPolicy:
    """Greedy QR-DQN policy: argmax over actions of the mean of the predicted quantiles."""

    def __init__(self, weights: dict[str, np.ndarray], metadata: dict):
        self.weights = {k: np.asarray(v, np.float32) for k, v in weights.items()}
        self.metadata = metadata
        self.num_actions = int(metadata["num_actions"])
        self.num_quantiles = int(metadata["num_quantiles"])
        self.obs_size = int(metadata["obs_size"])

    @classmethod
    def load(cls, path: str | Path) -> NumpyPolicy:
        with np.load(path, allow_pickle=False) as data:
            metadata = json.loads(str(data["metadata"]))
            weights = {k: data[k] for k in data.files if k != "metadata"}
        if metadata.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: policy format {metadata.get('format_version')} is not {FORMAT_VERSION}")
        return cls(weights, metadata)

    def quantiles(self, obs: np.ndarray) -> np.ndarray:
        """obs (..., 10) -> quantiles (..., num_actions, num_quantiles), float32 like the JAX network."""
        return quantile_forward(self.weights, np.asarray(obs, np.float32), self.metadata, np)

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """Greedy action for one observation (returns an int) or a batch (returns an int array)."""
        obs = np.asarray(obs, np.float32)
        if obs.ndim == 0 or obs.shape[-1] != self.obs_size:
            raise ValueError(f"observation must have {self.obs_size} values in its last axis, got shape {obs.shape}")
        action = np.argmax(self.quantiles(obs).mean(-1), axis=-1)
        return int(action) if obs.ndim == 1 else action


def quantile_forward(weights: dict, x, metadata: dict, xp):
    """The quantile network on observations `x` (..., 10), written once for any array module.

    `xp` is `numpy` here, on the onboard computer, and `jax.numpy` in
    `blimpjax.controllers.PolicyController`, which flies the same weights vectorised under `jit`.
    """
    w = weights
    x = xp.maximum(x @ w["dense_0/kernel"] + w["dense_0/bias"], 0.0)
    x = x @ w["dense_1/kernel"] + w["dense_1/bias"]
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    x = (x - mean) / xp.sqrt(var + xp.float32(metadata["layer_norm_epsilon"]))
    x = xp.maximum(x * w["layer_norm/scale"] + w["layer_norm/bias"], 0.0)
    x = x @ w["dense_2/kernel"] + w["dense_2/bias"]
    return x.reshape(*x.shape[:-1], int(metadata["num_actions"]), int(metadata["num_quantiles"]))
