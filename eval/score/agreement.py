"""How often a policy takes the planner's action: its greedy action on the states of the planner's
demonstration flights (`train.qrdqn --demo-episodes`), near the target and beyond it.

    python -m eval.score.agreement --flights runs/demos/HASH.npz --radius-m 15 \
        runs/NAME/policy-0.npz checkpoints/main-qrdqn/policy.npz --json agreement.json

`--flights` is the cache file the trainer prints (`demonstrations: ... from PATH`): the planner's own
flights, or DAgger's (`--dagger-policy`), where the planner's label is compared. Each policy reads
each demonstrated state as it would in flight: the observation, or with memory (`obs_stack` > 1) the
stack of the flight's last observations and the planner's actions between them
(`train.qrdqn.demos.stacks`). The share of states where its greedy action is the planner's measures
the imitation gap: a planner decision that the policy's input cannot predict stays unmatched.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

from eval.score.tasks import cli_main
from train.common.launch import UsageError
from train.common.rundir import writable_file, write_json


@dataclasses.dataclass
class Args:
    """The share of the planner's demonstrated decisions each policy's greedy action matches."""

    policies: tyro.conf.Positional[tuple[Path, ...]]
    """QR-DQN policy.npz files."""
    flights: Path | None = None
    """The planner's demonstration flights, a cache file of `train.qrdqn --demo-episodes`."""
    radius_m: float = 15.0
    """Also report the states whose decision was taken within this distance of the target, and beyond."""
    json: Path | None = None
    """Write the shares here."""


def agreement(flights: dict[str, np.ndarray], policy, radius_m: float) -> dict[str, float]:
    """The share of the flights' decisions (alive steps) where `policy`'s greedy action is the planner's:
    over all of them, within `radius_m` of the target and beyond, and the states counted."""
    from train.qrdqn import demos

    alive, near = demos.decisions(flights), demos.decisions(flights, radius_m)
    stacks = np.asarray(demos.stacks(flights, policy.obs_stack, policy.num_actions)[0])
    greedy = policy.quantiles(stacks.reshape(-1, stacks.shape[-1])).mean(-1).argmax(-1)
    same = greedy.reshape(alive.shape) == demos.planner_actions(flights)
    share = lambda mask: float(same[mask].mean()) if mask.any() else float("nan")  # noqa: E731
    return {
        "all": share(alive),
        "within_radius": share(near),
        "beyond_radius": share(alive & ~near),
        "states": int(alive.sum()),
        "states_within_radius": int(near.sum()),
    }


def run(args: Args) -> int:
    from blimpjax.onboard.policy import NumpyPolicy

    if not args.policies:
        raise UsageError("give at least one policy.npz")
    if args.flights is None or not args.flights.is_file():
        raise UsageError(
            f"--flights: no demonstration flights at {args.flights} (the trainer prints their path)"
        )
    if not args.radius_m > 0:
        raise UsageError(f"--radius-m {args.radius_m}: must be > 0")
    if args.json is not None:
        writable_file(args.json, "--json")
    try:
        with np.load(args.flights) as data:
            flights = {k: data[k] for k in data.files}
    except (OSError, ValueError) as error:
        raise UsageError(f"--flights {args.flights}: not a demonstration cache ({error})") from None
    missing = {"alive", "action", "obs_before", "obs", "distance_m", "start_distance_m"} - set(flights)
    if missing:
        raise UsageError(
            f"--flights {args.flights}: not a demonstration cache (no {', '.join(sorted(missing))})"
        )
    rows = {}
    for path in args.policies:
        try:
            policy = NumpyPolicy.load(path)
        except (OSError, ValueError) as error:
            raise UsageError(str(error)) from None
        if policy.continuous or policy.num_actions <= int(flights["action"].max()):
            raise UsageError(f"{path}: not a QR-DQN policy in the demonstrations' actions")
        rows[str(path)] = agreement(flights, policy, args.radius_m)
        r = rows[str(path)]
        print(
            f"{path}: the planner's action on {r['all']:.1%} of {r['states']:,} states, "
            f"{r['within_radius']:.1%} within {args.radius_m:g} m, {r['beyond_radius']:.1%} beyond",
            flush=True,
        )
    if args.json is not None:
        write_json(args.json, {"flights": str(args.flights), "radius_m": args.radius_m, "policies": rows})
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli_main(Args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
