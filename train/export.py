"""Export a trained QR-DQN to `policy.npz` for `blimpjax.NumpyPolicy`.

python -m train.export RUN_DIR --out policy.npz [--member K]
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import tyro

from blimpjax.policy import FORMAT_VERSION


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
