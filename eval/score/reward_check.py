"""Does a reward rank controllers as the task does? Every controller flies the same episodes once; each
reward's return is then computed from the recorded flights, beside the task's own measures.

    python -m eval.score.reward_check                                   # every named reward
    python -m eval.score.reward_check --rewards ours task --episodes 200 --json out.json
    python -m eval.score.reward_check --rewards task --set w_time_to_go=0.5 crash_penalty=20

The controllers (default: the planner, the main job's teacher `teacher-sphere`, the earlier `teacher-swift`
and `teacher`, the PID, the lazy PID, which flies to the target's planar position at its own altitude, and
the shipped main job's agent) fly the paper preset under the task's noise on `--episodes` episodes from
`PRNGKey(10_000 + --seed)`, the trainers' evaluation episodes. A reward is `blimpjax.envs.blimp.reward_terms`
itself, applied to every recorded step (`blimpjax.envs.reward_replay`), so a controller's return under the
reward it flew equals the env's own.

**The rule.** A controller with both a higher success rate and a higher held rate than another must
have the higher return; and the planner must rank above the teacher, the teacher above the lazy PID.
The return ranked is the discounted one, `sum_t gamma^t r_t` from the episode's start at the
learner's `--gamma`: what the learner maximises, and the return under which potential shaping
(`--w-time-to-go`) leaves every ranking unchanged. The undiscounted sum is printed beside it.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from blimpjax.envs import reward_replay
from blimpjax.envs.blimp import BlimpEnv, held_window_steps
from blimpjax.envs.config import REWARDS, EnvConfig, make_config
from blimpjax.envs.reward_replay import record_start, record_step
from blimpjax.envs.rollout import rollout
from eval.progress import progress
from eval.score.tasks import PlannerFlags, make_controllers, planner_settings
from train.common.evaluate import episode_starts
from train.common.launch import UsageError, parse, run_cli
from train.common.rundir import writable_file, write_json

DEFAULT_CONTROLLERS = (
    "planner",
    "teacher-sphere",
    "teacher-swift",
    "teacher",
    "pid",
    "lazy-pid",
    "checkpoints/main-qrdqn/policy.npz",
)
# the order the task asks for, at least: planner > teacher > lazy (teacher-sphere, the main job's teacher, is
# held to the pairwise rule like every controller)
REQUIRED_ORDER = ("planner", "teacher", "lazy-pid")


@dataclasses.dataclass
class Args(PlannerFlags):
    """Each named reward's return of every controller on the same episodes, beside success and held."""

    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    """Controller names (eval.score.success's) or policy.npz files, all on the paper preset's episodes."""
    rewards: tuple[str, ...] = tuple(REWARDS)
    """Named rewards (blimpjax.envs.config.REWARDS) to rank the controllers by."""
    set: tuple[str, ...] = ()
    """FIELD=VALUE reward fields (e.g. w_time_to_go=0.5) applied to every reward of --rewards."""
    episodes: int = 200
    """Episodes per controller (the same for all)."""
    seed: int = 0
    """Episodes from PRNGKey(10000 + seed), the trainers' evaluation's."""
    gamma: float = 0.995
    """The learner's discount: the ranked return's and the shaping's (shaping_gamma)."""
    json: Path | None = None
    """Write the table and each reward's verdict here."""


def fly(controller: Any, config: EnvConfig, key: jax.Array, episodes: int) -> dict:
    """The recorded flights (episodes, steps) of `controller` on the evaluation's episodes
    (`blimpjax.envs.reward_replay.record_step`), and their starts' distance and time to go."""
    from train.common.evaluate import as_controller

    env = BlimpEnv(config.replace(auto_reset=False))
    controller = as_controller(controller, env.config)

    def run(key):
        start = episode_starts(env, key, episodes)
        fly_one = lambda s: rollout(env, controller, s, config.episode_steps, record_step)[1]  # noqa: E731
        samples = jax.vmap(fly_one)(start)
        return samples | jax.vmap(lambda s: record_start(s, config.success_radius_m))(start)

    return jax.tree.map(np.asarray, jax.jit(run)(key))


def step_rewards(config: EnvConfig, flight: dict) -> np.ndarray:
    """(episodes, steps): every step's reward under `config`, from the recorded flights."""
    return np.asarray(jax.jit(reward_replay.step_rewards)(config, flight))


def returns(config: EnvConfig, flight: dict, gamma: float) -> dict[str, float]:
    """The mean discounted (at `gamma`, from the episode's start) and undiscounted return under `config`."""
    rewards = step_rewards(config, flight)
    discount = gamma ** np.arange(rewards.shape[1])
    return {
        "return_discounted": float(np.mean(rewards @ discount)),
        "return_sum": float(np.mean(rewards.sum(1))),
    }


def task_measures(config: EnvConfig, flight: dict) -> dict[str, float]:
    """The task's success (inside the sphere at any step) and held (the share of the last 60 s inside)."""
    inside = flight["inside"] * flight["alive"]
    hold = held_window_steps(config)
    return {
        "success_rate": float(np.mean(inside.max(1))),
        "held_rate": float(np.mean(inside[:, -hold:].sum(1) / hold)),
        "crash_rate": float(np.mean((flight["crashed"] * flight["alive"]).max(1))),
    }


def violations(rows: list[dict], column: str) -> list[str]:
    """Where a reward's ranking (by `column`) disagrees with the task's: every pair where one controller
    has both the higher success and the higher held but not the higher return, and the required order."""
    found, pairs = [], set()
    for a in rows:
        for b in rows:
            better = a["success_rate"] > b["success_rate"] and a["held_rate"] > b["held_rate"]
            if better and not a[column] > b[column]:
                pairs.add((a["controller"], b["controller"]))
                found.append(
                    f"{a['controller']} beats {b['controller']} at the task but returns "
                    f"{a[column]:.1f} <= {b[column]:.1f}"
                )
    by_name = {row["controller"]: row for row in rows}
    order = [name for name in REQUIRED_ORDER if name in by_name]
    for high, low in zip(order, order[1:], strict=False):
        a, b = by_name[high][column], by_name[low][column]
        if not a > b and (high, low) not in pairs:
            found.append(f"{high} must return more than {low}: {a:.1f} <= {b:.1f}")
    return found


def reward_configs(args: Args) -> dict[str, EnvConfig]:
    """Each named reward, with the --set fields and the shaping at --gamma; a bad name or value is a
    UsageError."""
    fields = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or name not in EnvConfig.__dataclass_fields__:
            raise UsageError(
                f"--set {item!r}: give FIELD=VALUE with an EnvConfig reward field (w_time_to_go=0.5)"
            )
        try:
            fields[name] = float(value)
        except ValueError:
            raise UsageError(f"--set {item!r}: {value!r} is not a number") from None
    configs = {}
    for name in args.rewards:
        if name not in REWARDS:
            raise UsageError(f"--rewards {name!r}: choose from {', '.join(REWARDS)}")
        try:
            configs[name] = make_config("paper", reward=name, shaping_gamma=args.gamma, **fields)
        except ValueError as error:
            raise UsageError(str(error)) from None
    return configs


def run(args: Args) -> dict:
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 < args.gamma <= 1.0:
        raise UsageError(f"--gamma must be in (0, 1], got {args.gamma}")
    if not args.rewards:
        raise UsageError(f"give at least one of --rewards {', '.join(REWARDS)}")
    if args.json is not None:
        writable_file(args.json, "--json")
    configs = reward_configs(args)
    controllers = make_controllers(tuple(args.controllers), noise=True, planner=planner_settings(args))
    key = jax.random.PRNGKey(10_000 + args.seed)
    flights = {}
    for controller in progress(controllers, "controllers"):
        flights[controller.name] = fly(controller, controller.config, key, args.episodes)
    result = {"episodes": args.episodes, "gamma": args.gamma, "set": list(args.set), "rewards": {}}
    for name, config in configs.items():
        rows = []
        for controller in controllers:
            flight = flights[controller.name]
            rows.append(
                {
                    "controller": controller.name,
                    **task_measures(config, flight),
                    **returns(config, flight, args.gamma),
                }
            )
        found = violations(rows, "return_discounted")
        result["rewards"][name] = {"rows": rows, "passes": not found, "violations": found}
        print_table(name, rows, found)
    if args.json is not None:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    return result


def print_table(name: str, rows: list[dict], found: list[str]) -> None:
    print(f"\nreward {name}: {'PASSES' if not found else 'FAILS'} the task's ranking")
    print(f"  {'controller':<24} {'success':>8} {'held':>7} {'return (disc.)':>15} {'return (sum)':>13}")
    for row in sorted(rows, key=lambda r: -r["return_discounted"]):
        print(
            f"  {row['controller']:<24} {row['success_rate']:>8.1%} {row['held_rate']:>7.1%} "
            f"{row['return_discounted']:>15.1f} {row['return_sum']:>13.1f}"
        )
    for line in found:
        print(f"  - {line}")


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: run(parse(Args, argv)))


if __name__ == "__main__":
    sys.exit(main())
