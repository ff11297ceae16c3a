"""Export a trained policy to `policy.npz` for `blimpjax.NumpyPolicy`.

python -m train.common.export RUN_DIR --out policy.npz [--member K]   # a QR-DQN run's last checkpoint

The writers are `train.common.policy_file` (`export_policy` for QR-DQN, format 1; `export_ppo_policy`
for brax PPO, format 2, which `train.ppo` calls itself at every evaluation); the reader is
`blimpjax.onboard.policy.NumpyPolicy`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp
import tyro

from blimpjax.onboard.loop import actuation_record
from blimpjax.onboard.policy import NumpyPolicy
from train.common import checkpoints, rundir, sweep
from train.common.launch import RunError, UsageError, parse, run_cli
from train.common.policy_file import export_policy
from train.common.sharding import stack
from train.qrdqn import explore
from train.qrdqn import trainer as qrdqn


@dataclasses.dataclass
class ExportArgs:
    """Export the final (or latest checkpointed) policy of a training run to policy.npz."""

    run_dir: tyro.conf.Positional[Path]
    """The run directory written by train.qrdqn."""
    out: Path = Path("policy.npz")
    """Where to write the policy."""
    member: int = 0
    """Which agent of a sweep (row K of results.json, the run's policy-K.npz) to export: members are
    config-major, K = grid point x --num-seeds + seed index, and the grid varies its first swept field
    (in EnvConfig's order) slowest (docs/training.md#sweeps)."""


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: export(parse(ExportArgs, argv)))


def export(cli: ExportArgs) -> None:
    config_path = cli.run_dir / "config.json"
    if not config_path.exists():
        raise UsageError(f"{cli.run_dir} is not a training run (no config.json)")
    if json.loads(config_path.read_text()).get("algorithm") == "ppo":
        raise UsageError(
            f"{cli.run_dir} is a train.ppo run: it writes its policy.npz itself, at every evaluation"
        )
    args = qrdqn.load_args(cli.run_dir)
    configs = sweep.env_configs(args.env)
    members = [c for c in configs for _ in range(args.run.num_seeds)]
    if not 0 <= cli.member < len(members):
        raise UsageError(f"--member must be in [0, {len(members) - 1}]")
    rundir.writable_file(cli.out, "--out")
    orbax_dir = (cli.run_dir / "orbax").resolve()
    manager = ocp.CheckpointManager(orbax_dir) if orbax_dir.is_dir() else None
    if manager is None or manager.latest_step() is None:
        raise UsageError(f"{cli.run_dir} has no checkpoint yet")
    init, _, _ = qrdqn.make_train(
        explore.with_teacher_share(args.algo, args.env.preset), configs[0].num_actions
    )
    keys = jax.numpy.stack([jax.random.PRNGKey(0)] * len(members))
    abstract = jax.eval_shape(jax.vmap(init), stack(members), keys)
    step, runner = checkpoints.restore_intact(manager, abstract, print)
    if step == 0:
        raise RunError(f"{cli.run_dir}: no intact checkpoint (the damaged ones are in orbax-damaged/)")
    # as train.qrdqn exports: the averaged weights
    params = jax.tree.map(lambda x: x[cli.member], runner.target_params)
    config = members[cli.member]
    algo = args.algo
    export_policy(
        cli.out,
        params,
        config.preset,
        algo.num_quantiles,
        sweep.point_values(config),
        algo.obs_stack,
        algo.core,
        actuation_record(config),
    )
    try:  # the round trip: the file reads back as a policy that can fly
        NumpyPolicy.load(cli.out)
    except ValueError as error:
        raise RunError(str(error)) from None
    print(f"wrote {cli.out} (member {cli.member}, checkpoint {step})")


if __name__ == "__main__":
    sys.exit(main())
