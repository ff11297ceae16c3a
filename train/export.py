"""Export a trained policy to `policy.npz` for `blimpjax.NumpyPolicy`.

python -m train.export RUN_DIR --out policy.npz [--member K]     # a QR-DQN run, from its last checkpoint

The writers live with the reader in `blimpjax.policy` (`export_policy` for QR-DQN, format 1;
`export_ppo_policy` for brax PPO, format 2, which `train.ppo` calls itself at every evaluation).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp
import tyro

from blimpjax.policy import export_policy
from train import qrdqn, sweep
from train.sharding import stack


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
    cli = tyro.cli(ExportArgs, args=argv)
    config_path = cli.run_dir / "config.json"
    if not config_path.exists():
        print(f"error: {cli.run_dir} is not a training run (no config.json)", file=sys.stderr)
        return 2
    if json.loads(config_path.read_text()).get("algorithm") == "ppo":
        print(f"error: {cli.run_dir} is a train.ppo run: it writes its policy.npz itself, at every evaluation", file=sys.stderr)
        return 2
    args = qrdqn.load_args(cli.run_dir)
    manager = ocp.CheckpointManager((cli.run_dir / "orbax").resolve())
    step = manager.latest_step()
    if step is None:
        print(f"error: {cli.run_dir} has no checkpoint yet", file=sys.stderr)
        return 2
    configs = sweep.env_configs(args.env)
    members = [c for c in configs for _ in range(args.run.num_seeds)]
    if not 0 <= cli.member < len(members):
        print(f"error: --member must be in [0, {len(members) - 1}]", file=sys.stderr)
        return 2
    init, _, _ = qrdqn.make_train(args.algo, configs[0].num_actions)
    keys = jax.numpy.stack([jax.random.PRNGKey(0)] * len(members))
    abstract = jax.eval_shape(jax.vmap(init), stack(members), keys)
    runner = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    params = jax.tree.map(lambda x: x[cli.member], runner.params)
    config = members[cli.member]
    export_policy(cli.out, params, config.preset, args.algo.num_quantiles, sweep.point_values(config))
    print(f"wrote {cli.out} (member {cli.member}, checkpoint {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
