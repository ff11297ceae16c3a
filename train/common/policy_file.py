"""Write a trained policy to `policy.npz`, the file the onboard reader (`blimpjax.onboard.policy.NumpyPolicy`)
loads: `export_policy` for QR-DQN (format 1), `export_ppo_policy` for brax PPO (format 2). The formats are
described in `blimpjax.onboard.policy` and checked by `blimpjax.onboard.contract`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from flax import traverse_util

from blimpjax.envs.blimp import ACTION_NAMES, OBS_SIZE
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.onboard import memory
from blimpjax.onboard.actuation import CONTINUOUS_ACTION_NAMES
from blimpjax.onboard.contract import CORES, FORMAT_VERSION, PPO_FORMAT_VERSION
from blimpjax.onboard.files import atomic_write
from blimpjax.onboard.layout import OBS_NAMES, OBS_SCALE


def export_policy(
    path: Path,
    params: dict,
    preset: str,
    num_quantiles: int,
    reward_config: dict | None = None,
    obs_stack: int = 1,
    core: str = "mlp",
    actuation: dict | None = None,
) -> Path:
    """Write a QR-DQN network (format 1): the weights of one agent (a Flax params dict) and its metadata;
    `obs_stack` is the k of its input (`blimpjax.onboard.memory`), `core` "mlp" or "gru" what reads it first,
    `actuation` the training env's (`blimpjax.onboard.loop.actuation_record`)."""
    if core not in CORES:
        raise ValueError(f"core must be one of {CORES}, got {core!r}")
    flat = traverse_util.flatten_dict(dict(params["params"]), sep="/")
    weights = {name: np.asarray(value) for name, value in flat.items()}
    num_actions = EnvConfig(preset=preset).num_actions
    metadata = {
        "format_version": FORMAT_VERSION,
        "algorithm": "qrdqn",
        "preset": preset,
        "action_names": list(ACTION_NAMES[:num_actions]),
        "num_actions": num_actions,
        "num_quantiles": num_quantiles,
        "layer_norm_epsilon": 1e-5,
        "obs_stack": int(obs_stack),
        "input_size": memory.input_size(int(obs_stack), num_actions, OBS_SIZE),
    }
    if core == "gru":
        if "gru/input_kernel" not in weights:
            raise ValueError("core 'gru': the network has no GRU (gru/input_kernel)")
        metadata |= {"core": "gru", "gru_size": int(weights["gru/hidden_kernel"].shape[0])}
        reads, wanted = weights["gru/input_kernel"].shape[0], OBS_SIZE + num_actions
        if reads != wanted:
            raise ValueError(
                f"the GRU reads {reads} inputs per step; an observation and an action make {wanted}"
            )
    elif "dense_0/kernel" not in weights or weights["dense_0/kernel"].shape[0] != metadata["input_size"]:
        reads = weights["dense_0/kernel"].shape[0] if "dense_0/kernel" in weights else "no dense_0"
        raise ValueError(
            f"the network reads {reads} inputs; obs_stack {obs_stack} makes {metadata['input_size']}"
        )
    return write_policy_file(path, metadata, weights, reward_config, actuation)


def export_ppo_policy(
    path: Path,
    params: tuple,
    preset: str,
    activation: str,
    normalize_observations: bool,
    reward_config: dict | None = None,
    actuation: dict | None = None,
) -> Path:
    """Write a brax PPO policy (format 2): `params` is `ppo.train`'s `(normalizer, policy, value)` triple.

    `activation` is the MLP's ("swish", "relu" or "tanh"). The value network is not exported;
    the policy MLP is, with the observation normaliser's mean and std (brax's
    `running_statistics.normalize` is `(obs - mean) / std`).
    """
    normalizer, policy = params[0], params[1]
    layers = policy["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    if names != [f"hidden_{i}" for i in range(len(names))]:
        raise ValueError(f"unexpected policy layers {names}: expected brax's MLP hidden_0 .. hidden_L")
    weights = {
        f"policy/{layer}/{name}": np.asarray(v, np.float32)
        for layer in names
        for name, v in layers[layer].items()
    }
    if normalize_observations:
        weights["obs_mean"] = np.asarray(normalizer.mean, np.float32)
        weights["obs_std"] = np.asarray(normalizer.std, np.float32)
    action_size = make_config(preset, continuous=True).num_actions
    out_size = weights[f"policy/{names[-1]}/kernel"].shape[-1]
    if out_size != 2 * action_size:
        raise ValueError(
            f"the policy's last layer has {out_size} outputs; a tanh-normal over {action_size} "
            f"actions needs 2x"
        )
    metadata = {
        "format_version": PPO_FORMAT_VERSION,
        "algorithm": "ppo",
        "preset": preset,
        "continuous": True,
        "action_names": list(CONTINUOUS_ACTION_NAMES[:action_size]),
        "action_size": action_size,
        "action": "tanh of the Gaussian mean; per-tick rate of each channel, times env.continuous_basis",
        "distribution": "tanh_normal",
        "policy_layers": len(names),
        "hidden_sizes": [int(weights[f"policy/{n}/kernel"].shape[-1]) for n in names[:-1]],
        "activation": activation,
        "normalize_observations": bool(normalize_observations),
    }
    return write_policy_file(path, metadata, weights, reward_config, actuation)


def write_policy_file(
    path: Path, metadata: dict, weights: dict, reward_config: dict | None, actuation: dict | None = None
) -> Path:
    """policy.npz: the weights, and the metadata with the env's observation layout, the reward and the
    actuation trained on."""
    layout = {"obs_size": OBS_SIZE, "obs_names": list(OBS_NAMES), "obs_scale": [float(s) for s in OBS_SCALE]}
    metadata = {**metadata, **layout, "reward_config": reward_config or {}}
    if actuation is not None:
        metadata["actuation"] = actuation
    with atomic_write(path, "wb") as f:  # a run killed mid-export leaves the previous policy whole
        np.savez(f, metadata=np.array(json.dumps(metadata)), **weights)
    return path
