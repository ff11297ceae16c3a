"""Export a trained policy to `policy.npz` for `blimpjax.NumpyPolicy`.

python -m train.export RUN_DIR --out policy.npz [--member K]     # a QR-DQN run, from its last checkpoint

`export_policy` writes a QR-DQN network (format 1), `export_ppo_policy` a brax PPO policy
(format 2); `train.ppo` calls the latter itself, at every evaluation and at the end.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import tyro

from blimpjax.policy import FORMAT_VERSION, PPO_FORMAT_VERSION

# Continuous action channels (env.continuous_basis): + = more thrust, nose up, nose left, servo up.
CONTINUOUS_ACTION_NAMES = ("THRUST", "NOSE_UP", "NOSE_LEFT", "SERVO")


def export_policy(path: Path, params, args, reward_config: dict | None = None) -> Path:
    """Write the network weights of one agent (a Flax params dict) and its metadata."""
    from blimpjax.config import EnvConfig
    from blimpjax.env import ACTION_NAMES, OBS_NAMES, OBS_SCALE, OBS_SIZE

    layers = params["params"]
    weights = {f"{layer}/{name}": np.asarray(value) for layer, leaves in layers.items() for name, value in leaves.items()}
    num_actions = EnvConfig(preset=args.preset).num_actions
    metadata = {
        "format_version": FORMAT_VERSION,
        "algorithm": "qrdqn",
        "preset": args.preset,
        "obs_size": OBS_SIZE,
        "obs_names": list(OBS_NAMES),
        "obs_scale": [float(s) for s in OBS_SCALE],
        "action_names": list(ACTION_NAMES[:num_actions]),
        "num_actions": num_actions,
        "num_quantiles": args.num_quantiles,
        "layer_norm_epsilon": 1e-5,
        "reward_config": reward_config or {},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, metadata=np.array(json.dumps(metadata)), **weights)
    return path


def export_ppo_policy(path: Path, params, args, reward_config: dict | None = None) -> Path:
    """Write a brax PPO policy: `params` is `ppo.train`'s `(normalizer, policy, value)` triple.

    `args` needs `preset`, `activation` and `normalize_observations` (train.ppo's Args). The
    value network is not exported; the policy MLP is, with the observation normaliser's mean
    and std (brax's `running_statistics.normalize` is `(obs - mean) / std`).
    """
    from blimpjax.config import make_config
    from blimpjax.env import OBS_NAMES, OBS_SCALE, OBS_SIZE

    normalizer, policy = params[0], params[1]
    layers = policy["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    if names != [f"hidden_{i}" for i in range(len(names))]:
        raise ValueError(f"unexpected policy layers {names}: expected brax's MLP hidden_0 .. hidden_L")
    weights = {f"policy/{layer}/{name}": np.asarray(v, np.float32) for layer in names for name, v in layers[layer].items()}
    if args.normalize_observations:
        weights["obs_mean"] = np.asarray(normalizer.mean, np.float32)
        weights["obs_std"] = np.asarray(normalizer.std, np.float32)
    action_size = make_config(args.preset, continuous=True).num_actions
    out_size = weights[f"policy/{names[-1]}/kernel"].shape[-1]
    if out_size != 2 * action_size:
        raise ValueError(f"the policy's last layer has {out_size} outputs; a tanh-normal over {action_size} actions needs 2x")
    metadata = {
        "format_version": PPO_FORMAT_VERSION,
        "algorithm": "ppo",
        "preset": args.preset,
        "continuous": True,
        "obs_size": OBS_SIZE,
        "obs_names": list(OBS_NAMES),
        "obs_scale": [float(s) for s in OBS_SCALE],
        "action_names": list(CONTINUOUS_ACTION_NAMES[:action_size]),
        "action_size": action_size,
        "action": "tanh of the Gaussian mean; per-tick rate of each channel, times env.continuous_basis",
        "distribution": "tanh_normal",
        "policy_layers": len(names),
        "hidden_sizes": [int(weights[f"policy/{n}/kernel"].shape[-1]) for n in names[:-1]],
        "activation": args.activation,
        "normalize_observations": bool(args.normalize_observations),
        "reward_config": reward_config or {},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, metadata=np.array(json.dumps(metadata)), **weights)
    return path


@dataclasses.dataclass
class ExportArgs:
    """Export the final (or latest checkpointed) policy of a training run to policy.npz."""

    run_dir: tyro.conf.Positional[Path]
    """The run directory written by train.qrdqn."""
    out: Path = Path("policy.npz")
    """Where to write the policy."""
    member: int = 0
    """Which agent of a sweep (row of results.json) to export."""


def main(argv: list[str] | None = None) -> int:
    import jax
    import orbax.checkpoint as ocp

    from train.qrdqn import _load_args, env_configs, make_train, sweep_grid

    cli = tyro.cli(ExportArgs, args=argv)
    config_path = cli.run_dir / "config.json"
    if not config_path.exists():
        print(f"error: {cli.run_dir} is not a training run (no config.json)", file=sys.stderr)
        return 2
    if json.loads(config_path.read_text()).get("algorithm") == "ppo":
        print(f"error: {cli.run_dir} is a train.ppo run: it writes its policy.npz itself, at every evaluation", file=sys.stderr)
        return 2
    args = _load_args(config_path, resume=cli.run_dir)
    manager = ocp.CheckpointManager((cli.run_dir / "orbax").resolve())
    step = manager.latest_step()
    if step is None:
        print(f"error: {cli.run_dir} has no checkpoint yet", file=sys.stderr)
        return 2
    grid = sweep_grid(args)
    members = len(grid) * args.num_seeds
    if not 0 <= cli.member < members:
        print(f"error: --member must be in [0, {members - 1}]", file=sys.stderr)
        return 2
    init, _, _ = make_train(args)
    configs = env_configs(args)
    stacked = jax.tree.map(lambda *x: jax.numpy.stack(x), *[c for c in configs for _ in range(args.num_seeds)])
    keys = jax.numpy.stack([jax.random.PRNGKey(0)] * members)
    abstract = jax.eval_shape(jax.vmap(init), stacked, keys)
    runner = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    params = jax.tree.map(lambda x: x[cli.member], runner.params)
    export_policy(cli.out, params, args, grid[cli.member // args.num_seeds])
    print(f"wrote {cli.out} (member {cli.member}, checkpoint {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
