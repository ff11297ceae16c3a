"""What a `policy.npz` must hold to fly (numpy only): the metadata's own consistency, and every array its
metadata implies, of the shape it implies, float and finite, and no other. `NumpyPolicy` checks it on
every load, so every reader (the numpy onboard loop, the JAX controllers, every `eval` tool,
`train.common.export`'s round trip) refuses a damaged file with one line naming its first problem."""

from __future__ import annotations

import numpy as np

from blimpjax.onboard import memory

# QR-DQN; unchanged since the first export, so old files and old readers keep working
FORMAT_VERSION = 1
PPO_FORMAT_VERSION = 2
# format version -> the algorithm it holds
FORMATS = {FORMAT_VERSION: "qrdqn", PPO_FORMAT_VERSION: "ppo"}
# what reads a QR-DQN network's input first: dense_0 and a ReLU, or a GRU over the stack
CORES = ("mlp", "gru")

PRESET_ACTIONS = {"paper": 7, "full": 9}  # discrete actions (QR-DQN) per preset
PRESET_CHANNELS = {"paper": 3, "full": 4}  # continuous channels (PPO) per preset


def _shape(weights: dict, name: str) -> tuple[int, ...] | None:
    return tuple(np.shape(weights[name])) if name in weights else None


def implied_shapes(weights: dict, metadata: dict) -> dict[str, tuple[int, ...]]:
    """Every array the metadata implies, with its shape. The hidden widths, which the metadata does not
    record, are read from the arrays that define them (`layer_norm/scale` for QR-DQN, each PPO layer's
    bias); every other array must agree with them."""
    obs_size = int(metadata["obs_size"])
    if metadata.get("algorithm", "qrdqn") == "ppo":
        shapes: dict[str, tuple[int, ...]] = {}
        if metadata.get("normalize_observations", False):
            shapes |= {"obs_mean": (obs_size,), "obs_std": (obs_size,)}
        layers, width = int(metadata["policy_layers"]), obs_size
        for i in range(layers):
            last = i == layers - 1
            bias = _shape(weights, f"policy/hidden_{i}/bias")
            out = 2 * int(metadata["action_size"]) if last else (bias[0] if bias and len(bias) == 1 else -1)
            shapes |= {f"policy/hidden_{i}/kernel": (width, out), f"policy/hidden_{i}/bias": (out,)}
            width = out
        return shapes
    actions, quantiles = int(metadata["num_actions"]), int(metadata["num_quantiles"])
    scale = _shape(weights, "layer_norm/scale")
    hidden = scale[0] if scale and len(scale) == 1 else -1
    shapes = {}
    if metadata.get("core", "mlp") == "gru":
        units = int(metadata["gru_size"])
        shapes |= {
            "gru/input_kernel": (obs_size + actions, 3 * units),
            "gru/input_bias": (3 * units,),
            "gru/hidden_kernel": (units, 3 * units),
            "gru/hidden_bias": (3 * units,),
        }
        reads = units
    else:
        stack = int(metadata.get("obs_stack", 1))
        shapes |= {
            "dense_0/kernel": (memory.input_size(stack, actions, obs_size), hidden),
            "dense_0/bias": (hidden,),
        }
        reads = hidden
    return shapes | {
        "dense_1/kernel": (reads, hidden),
        "dense_1/bias": (hidden,),
        "layer_norm/scale": (hidden,),
        "layer_norm/bias": (hidden,),
        "dense_2/kernel": (hidden, actions * quantiles),
        "dense_2/bias": (actions * quantiles,),
    }


def _metadata_problem(metadata: dict) -> str | None:
    """The first inconsistency of the metadata on its own, or None."""
    from blimpjax.onboard.layout import OBS_SIZE

    algorithm = metadata.get("algorithm", "qrdqn")
    if algorithm not in FORMATS.values():
        return f"unknown policy algorithm {algorithm!r}: this reader knows {sorted(FORMATS.values())}"
    preset = metadata.get("preset", "paper")
    if preset not in PRESET_ACTIONS:
        return f"unknown preset {preset!r}: this reader knows {sorted(PRESET_ACTIONS)}"
    needed = ["obs_size"] + (
        ["action_size", "policy_layers"]
        if algorithm == "ppo"
        else ["num_actions", "num_quantiles", "layer_norm_epsilon"]
    )
    for name in needed:
        if name not in metadata:
            return f"the metadata has no {name!r}"
    if metadata["obs_size"] != OBS_SIZE:
        return f"obs_size is {metadata['obs_size']}; the env's observation has {OBS_SIZE} values"
    if algorithm == "ppo":
        if metadata["action_size"] != PRESET_CHANNELS[preset]:
            channels = PRESET_CHANNELS[preset]
            return f"action_size is {metadata['action_size']}; the {preset} preset has {channels} channels"
        if not (isinstance(metadata["policy_layers"], int) and metadata["policy_layers"] >= 1):
            return f"policy_layers is {metadata['policy_layers']!r}, not a positive integer"
        if metadata.get("obs_stack", 1) != 1:
            return f"obs_stack is {metadata['obs_stack']!r}; a PPO policy reads one observation"
        return None
    if metadata["num_actions"] != PRESET_ACTIONS[preset]:
        actions = PRESET_ACTIONS[preset]
        return f"num_actions is {metadata['num_actions']}; the {preset} preset has {actions} actions"
    for name in ("num_quantiles", "obs_stack") + (("gru_size",) if metadata.get("core") == "gru" else ()):
        value = metadata.get(name, 1)
        if not (isinstance(value, int) and value >= 1):
            return f"{name} is {value!r}, not a positive integer"
    if metadata.get("core", "mlp") not in CORES:
        return f"unknown network core {metadata['core']!r}: this reader knows {CORES}"
    epsilon = metadata["layer_norm_epsilon"]
    if not (isinstance(epsilon, int | float) and epsilon > 0):
        return f"layer_norm_epsilon is {epsilon!r}, not a positive number"
    return None


def policy_problem(weights: dict, metadata: dict) -> str | None:
    """The first reason `weights` and `metadata` are not a policy that can fly, or None: the metadata's
    own consistency (algorithm, preset, action count, obs stack, core), every implied array present
    with its implied shape and no other, float arrays, all finite."""
    problem = _metadata_problem(metadata)
    if problem is not None:
        return problem
    shapes = implied_shapes(weights, metadata)
    for name, shape in shapes.items():
        if name not in weights:
            return f"{name} is missing"
        have = tuple(np.shape(weights[name]))
        if have != shape:
            return f"{name} is {have}, the metadata implies {tuple(-1 if d < 0 else d for d in shape)}"
    for name in sorted(set(weights) - set(shapes)):
        return f"{name} is not an array this policy uses"
    for name in shapes:
        array = np.asarray(weights[name])
        if not np.issubdtype(array.dtype, np.floating):
            return f"{name} is {array.dtype}, not a float array"
        if not np.all(np.isfinite(array)):
            return f"{name} has {int(np.size(array) - np.isfinite(array).sum())} non-finite values"
    return None
