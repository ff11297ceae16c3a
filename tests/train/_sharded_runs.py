"""Run by tests/train/test_sharding.py in a fresh process with 4 host CPU devices (XLA_FLAGS set there).

Trains the same tiny global configuration on 1 and on 4 devices and prints, as one JSON line,
how far apart the two runs are and how the 4-device state is laid out on the devices.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from train.common.launch import UsageError, select_devices
from train.common.sweep import env_configs
from train.qrdqn.trainer import compile_train, make_args

TINY = dict(
    num_envs=16,
    log_every=3,
    batch_size=32,
    buffer_size=256,
    learning_starts=0,
    total_steps=16 * 3 * 2,
    eval_episodes=0,
)
TINY |= dict(n_step=2, target_update_interval=32, gradient_steps=2, w_track=(0.5, 0.95))


def train(devices: list, chunks: int):
    args = make_args(**TINY)
    init, update, _ = compile_train(args, devices, donate=False)
    # two members: a w_track sweep
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *env_configs(args.env))
    runner = init(stacked, jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(0)]))
    summaries = []
    for _ in range(chunks):
        runner, summary = update(stacked, runner)
        summaries.append(jax.tree.map(np.asarray, summary))
    return runner, summaries


def max_difference(a, b) -> float:
    diffs = [
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(a, b, strict=True)
    ]
    return max(diffs, default=0.0)


def shard_shapes(array) -> list:
    return sorted((shard.device.id, list(shard.data.shape)) for shard in array.addressable_shards)


def main() -> None:
    devices = jax.devices()
    assert len(devices) == 4, devices
    one, one_summaries = train(devices[:1], 2)
    four, four_summaries = train(devices, 2)
    leaves = lambda tree: jax.tree.leaves(jax.tree.map(np.asarray, tree))  # noqa: E731
    report = {
        "env_state_max_diff": max_difference(leaves(one.env_state), leaves(four.env_state)),
        "buffer_max_diff": max_difference(leaves(one.buffer), leaves(four.buffer)),
        "params_max_diff": max_difference(leaves(one.params), leaves(four.params)),
        "target_params_max_diff": max_difference(leaves(one.target_params), leaves(four.target_params)),
        "opt_state_max_diff": max_difference(leaves(one.opt_state), leaves(four.opt_state)),
        "keys_equal": bool(np.array_equal(np.asarray(one.key), np.asarray(four.key))),
        "episodes": [
            [s["episodes"].tolist() for s in one_summaries],
            [s["episodes"].tolist() for s in four_summaries],
        ],
        "loss": [[s["loss"].tolist() for s in one_summaries], [s["loss"].tolist() for s in four_summaries]],
        "params_changed": max_difference(leaves(one.params), leaves(train(devices[:1], 0)[0].params)),
        "buffer_obs_shards": shard_shapes(four.buffer.data.obs),
        "env_obs_shards": shard_shapes(four.env_state.obs),
        "window_shards": shard_shapes(four.window.reward),
        "params_replicated": all(x.sharding.is_fully_replicated for x in jax.tree.leaves(four.params)),
        "params_shards": shard_shapes(jax.tree.leaves(four.params)[0]),
    }
    for flags in (dict(num_envs=18), dict(batch_size=30)):
        try:
            args = make_args(**(TINY | flags))
            select_devices(args.devices, {"num-envs": args.num_envs, "batch-size": args.batch_size})
        except UsageError as error:
            report.setdefault("errors", []).append(str(error))
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    sys.exit(main())
