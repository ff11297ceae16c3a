"""Run an exported policy with numpy alone (no JAX, no Flax): for a blimp's onboard computer.
The writers are the trainers' (`train.common.policy_file`).

    from blimpjax.onboard.policy import NumpyPolicy
    policy = NumpyPolicy.load("checkpoints/main-qrdqn/policy.npz")
    action = policy.act(observation)        # QR-DQN: one observation (10,) -> int; a batch (n, 10) -> (n,)
    # PPO (train.ppo): (10,) -> float32 (k,) rates in [-1, 1]; a batch (n, 10) -> (n, k)
    policy.reset()                          # at an episode's start: a policy with memory forgets the last one

A QR-DQN policy trained with `--obs-stack k` (k > 1) sees its last k observations and actions
(`blimpjax.onboard.memory`). Given one observation (10,) per step, `act` keeps that stack itself (call
`reset()` between episodes); given the whole stacked input (`input_size` values) it is stateless.

`policy.npz` holds the network's weights and the metadata needed to run it: the observation
layout and scales, the action names, the preset and the algorithm. Two formats, one per
algorithm, so that a reader that knows only QR-DQN refuses a PPO file instead of misreading it:

- format 1, QR-DQN (`train.qrdqn`): the quantile network `dense_0`, `dense_1`, `layer_norm`,
  `dense_2`; the greedy action is the argmax over actions of the mean quantile. Files written
  before PPO existed (no "algorithm" key, e.g. `checkpoints/main-qrdqn/`) are this format.
  "obs_stack" (k, 1 when absent) and "input_size" say what the network reads (`blimpjax.onboard.memory`).
  With "core": "gru" (`train.qrdqn --core gru`) a GRU of "gru_size" units (`gru/input_kernel`,
  `gru/input_bias`, `gru/hidden_kernel`, `gru/hidden_bias`, gates r, z, n side by side) reads the
  stack as a sequence, oldest first, from a zero state, in place of `dense_0`; "core" absent is "mlp".
- format 2, PPO (`train.ppo`, "algorithm": "ppo"): brax's observation normaliser `obs_mean`,
  `obs_std` (when the run normalised observations) and the policy MLP `policy/hidden_i/kernel`,
  `policy/hidden_i/bias`. The MLP gives the mean and the (pre-softplus) scale of a Gaussian per
  action channel, squashed by tanh (brax's `NormalTanhDistribution`); the deterministic action
  is tanh of the mean, as brax's `make_inference_fn(deterministic=True)` gives.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from blimpjax.onboard import memory
from blimpjax.onboard.contract import FORMATS, policy_problem

# ---------------------------------------------------------------------------------------------
# Reader (numpy only)
# ---------------------------------------------------------------------------------------------


class NumpyPolicy:
    """An exported policy: greedy QR-DQN (discrete actions) or deterministic PPO (continuous rates).

    `algorithm` is "qrdqn" or "ppo"; `continuous` says whether `act` answers an int action index
    or a float32 vector of `num_actions` rates in [-1, 1] (the env's `continuous=True` actions).
    """

    def __init__(self, weights: dict[str, np.ndarray], metadata: dict):
        # the file's contract: algorithm, core, obs stack and every array checked here
        problem = policy_problem(weights, metadata)
        if problem is not None:
            raise ValueError(problem)
        self.weights = {k: np.asarray(v, np.float32) for k, v in weights.items()}
        self.metadata = metadata
        self.algorithm = metadata.get("algorithm", "qrdqn")
        self.continuous = self.algorithm == "ppo"
        self.obs_size = int(metadata["obs_size"])
        if self.continuous:
            self.num_actions = int(metadata["action_size"])  # continuous channels
            self.num_quantiles = 0
        else:
            self.num_actions = int(metadata["num_actions"])
            self.num_quantiles = int(metadata["num_quantiles"])
        # k: observations (and k - 1 actions) the network reads
        self.obs_stack = int(metadata.get("obs_stack", 1))
        self.core = metadata.get("core", "mlp")
        self.input_size = memory.input_size(
            self.obs_stack, 0 if self.continuous else self.num_actions, self.obs_size
        )
        # the memory of the episode so far, when fed one observation per step
        self._stack: np.ndarray | None = None
        self._last_action: np.ndarray | None = None

    @classmethod
    def load(cls, path: str | Path) -> NumpyPolicy:
        """The policy in `path`, checked (`policy_problem`); a file that is not one is a ValueError of one
        line naming the file and its first problem."""
        try:
            with np.load(path, allow_pickle=False) as data:
                if "metadata" not in data.files:
                    raise ValueError("no metadata")
                metadata = json.loads(str(data["metadata"]))
                weights = {k: data[k] for k in data.files if k != "metadata"}
        except FileNotFoundError:
            raise ValueError(f"{path}: no such file") from None
        except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as error:
            reason = str(error) or type(error).__name__
            raise ValueError(f"{path}: not a readable policy file ({reason})") from None
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: the metadata is not a JSON object")
        version = metadata.get("format_version")
        if version not in FORMATS:
            raise ValueError(
                f"{path}: policy format {version} is not one this reader knows ({sorted(FORMATS)})"
            )
        algorithm = metadata.get("algorithm", "qrdqn")
        if algorithm != FORMATS[version]:
            raise ValueError(
                f"{path}: policy format {version} holds {FORMATS[version]!r} policies, not {algorithm!r}"
            )
        try:
            return cls(weights, metadata)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None

    def quantiles(self, obs: np.ndarray) -> np.ndarray:
        """QR-DQN: input (..., input_size) -> quantiles (..., num_actions, num_quantiles), float32 like the
        JAX
        network; the input is the observation (10 values) itself unless the policy has memory (`obs_stack` >
        1)."""
        if self.continuous:
            raise ValueError("a PPO policy has no quantiles; use act()")
        return quantile_forward(self.weights, np.asarray(obs, np.float32), self.metadata, np)

    def reset(self) -> None:
        """Forget the episode so far: the next one-observation `act` starts a fresh memory."""
        self._stack, self._last_action = None, None

    def act(self, obs: np.ndarray) -> int | np.ndarray:
        """QR-DQN: greedy action, an int (one observation) or int array (a batch).

        PPO: the deterministic action tanh(mean), float32 (k,) for one observation, (..., k) for a batch.

        With memory (`obs_stack` > 1), `obs` is either this step's observation (10 values; the
        policy adds it to its memory of the episode, `reset()` between episodes) or a whole stacked
        input (`input_size` values, stateless).
        """
        obs = np.asarray(obs, np.float32)
        remembering = self.obs_stack > 1 and obs.ndim > 0 and obs.shape[-1] == self.obs_size
        if obs.ndim == 0 or (obs.shape[-1] != self.input_size and not remembering):
            wanted = f"{self.obs_size} values" + (
                "" if self.obs_stack == 1 else f" (or the {self.input_size} of a stacked input)"
            )
            raise ValueError(f"observation must have {wanted} in its last axis, got shape {obs.shape}")
        if self.continuous:
            return ppo_forward(self.weights, obs, self.metadata, np).astype(np.float32)
        if remembering:
            k, n = self.obs_stack, self.num_actions
            fresh = self._stack is None or self._stack.shape[:-1] != obs.shape[:-1]
            obs = (
                memory.start(obs, k, n, np)
                if fresh
                else memory.push(self._stack, obs, self._last_action, k, n, np)
            )
            self._stack = obs
        action = np.argmax(self.quantiles(obs).mean(-1), axis=-1)
        if remembering:
            self._last_action = action
        return int(action) if obs.ndim == 1 else action


def quantile_forward(weights: dict, x, metadata: dict, xp):
    """The quantile network on inputs `x` (..., input_size: the observation, or its stack with memory), for
    any array module.

    `xp` is `numpy` here, on the onboard computer, and `jax.numpy` in
    `blimpjax.control.controllers.PolicyController`, which flies the same weights vectorised under `jit`.
    """
    w = weights
    if metadata.get("core", "mlp") == "gru":
        steps = memory.sequence(
            x, int(metadata["obs_stack"]), int(metadata["num_actions"]), xp, int(metadata["obs_size"])
        )
        x = gru_forward(w, steps, xp)
    else:
        x = xp.maximum(x @ w["dense_0/kernel"] + w["dense_0/bias"], 0.0)
    x = x @ w["dense_1/kernel"] + w["dense_1/bias"]
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    x = (x - mean) / xp.sqrt(var + xp.float32(metadata["layer_norm_epsilon"]))
    x = xp.maximum(x * w["layer_norm/scale"] + w["layer_norm/bias"], 0.0)
    x = x @ w["dense_2/kernel"] + w["dense_2/bias"]
    return x.reshape(*x.shape[:-1], int(metadata["num_actions"]), int(metadata["num_quantiles"]))


def _sigmoid(x, xp):
    """1 / (1 + e^-x), written through tanh: no overflow for large |x|, and the same in numpy and JAX."""
    return 0.5 + 0.5 * xp.tanh(0.5 * x)


def gru_forward(weights: dict, steps, xp, prefix: str = "gru"):
    """A GRU over `steps` (..., k, inputs), oldest first, from a zero state: the last state (..., units).

    Gates r, z and the candidate n side by side in one kernel each (PyTorch's convention, with the
    reset gate on the hidden projection and its bias): r = sig(x Wr + h Ur + br), z = sig(x Wz + h Uz + bz),
    n = tanh(x Wn + bn + r * (h Un + cn)), h' = (1 - z) * n + z * h. `train.qrdqn.networks.GRUCore` calls
    this with its own parameters, so the trainer, the JAX controller and numpy compute the same.
    """
    kernel_x, bias_x = weights[f"{prefix}/input_kernel"], weights[f"{prefix}/input_bias"]
    kernel_h, bias_h = weights[f"{prefix}/hidden_kernel"], weights[f"{prefix}/hidden_bias"]
    units = kernel_h.shape[0]
    projected = steps @ kernel_x + bias_x  # (..., k, 3 units): every step's input at once
    h = xp.zeros(steps.shape[:-2] + (units,), projected.dtype)
    for t in range(steps.shape[-2]):  # k is small and static: unrolled
        x, hh = projected[..., t, :], h @ kernel_h + bias_h
        r = _sigmoid(x[..., :units] + hh[..., :units], xp)
        z = _sigmoid(x[..., units : 2 * units] + hh[..., units : 2 * units], xp)
        n = xp.tanh(x[..., 2 * units :] + r * hh[..., 2 * units :])
        h = (1.0 - z) * n + z * h
    return h


def _activation(name: str, x, xp):
    if name in ("swish", "silu"):  # x * sigmoid(x)
        return x * _sigmoid(x, xp)
    if name == "relu":
        return xp.maximum(x, 0.0)
    if name == "tanh":
        return xp.tanh(x)
    raise ValueError(f"unknown activation {name!r} in the policy file")


def ppo_forward(weights: dict, x, metadata: dict, xp):
    """The PPO policy's deterministic action tanh(mean) on observations `x` (..., 10), for any array module.

    brax's policy network: `(x - obs_mean) / obs_std` when the run normalised observations, then
    Dense layers `policy/hidden_0 .. hidden_{L-1}` with the activation between them (not after
    the last), whose output is `[mean (k), scale (k)]`; the mode of the tanh-squashed Gaussian is
    tanh(mean). `xp` is `numpy` (NumpyPolicy) or `jax.numpy` (PolicyController).
    """
    w = weights
    if metadata.get("normalize_observations", False):
        x = (x - w["obs_mean"]) / w["obs_std"]
    layers = int(metadata["policy_layers"])
    for i in range(layers):
        x = x @ w[f"policy/hidden_{i}/kernel"] + w[f"policy/hidden_{i}/bias"]
        if i < layers - 1:
            x = _activation(metadata["activation"], x, xp)
    k = int(metadata["action_size"])
    return xp.tanh(x[..., :k])
