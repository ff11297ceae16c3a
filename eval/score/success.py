"""Greedy success and held rate of exported policies on fresh random-target episodes: the trainer's
own final evaluation (results.json), for any policy.npz, e.g. a shipped agent.

    python -m eval.score.success checkpoints/main-qrdqn/policy.npz checkpoints/paper-qrdqn/policy.npz \
        --json out.json
    python -m eval.score.success pid teacher   # the PID, and the PID in the agent's actions
    python -m eval.score.success teacher --target-altitude-range-m 5 25 --episode-steps 600   # other episodes
    python -m eval.score.success planner --episodes 200 --planner-samples 256   # the ceiling: the planner

Each policy flies its own preset with the reward settings stored in its file, under the task's
noise (5 %, as the trainer's own evaluation does, whatever the policy trained with; `--obs-noise`
sets the observation noise's std for all) on `--episodes` episodes drawn
from `PRNGKey(10_000 + --seed)`, the trainer's key, so a run's results.json is reproduced.
Success: within the success radius at any step of the 200 s; held: the share of the last 60 s
inside it (docs/environment.md, "Episodes").
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Literal

import jax
import tyro

from blimpjax.control.controllers import OwnAltitude, PIDController, load_controller, with_noise
from blimpjax.control.names import (
    CONTROLLER_NAMES,
    LAZY_PRESETS,
    PID_PRESETS,
    PLANNER_PRESETS,
    TEACHER_PID_PRESETS,
    TEACHERS,
)
from blimpjax.control.teacher import TEACHER_GAINS
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.envs.pid import TEACHER_GAIN_SETS
from blimpjax.onboard.loop import ACTUATION_FIELDS
from eval.progress import progress
from eval.score.tasks import PlannerFlags, make_planner, planner_settings
from train.common import sweep
from train.common.evaluate import evaluate_policy, print_bands, result_row
from train.common.launch import UsageError, parse, run_cli
from train.common.rundir import writable_file, write_json
from train.qrdqn import explore


@dataclasses.dataclass
class Args(PlannerFlags):
    """Greedy success and held rate of policies on fresh random-target episodes (the trainer's evaluation)."""

    policy: tyro.conf.Positional[tuple[Path, ...]]
    """policy.npz files (train.qrdqn or train.ppo); `pid` / `pid-full`: the PID controller on the paper /
    full preset; `teacher`: the PID in the paper preset's 7 actions, one per 0.5 s step (train.qrdqn
    --teacher-share); `teacher-pid` / `teacher-pid-full`: that PID with its continuous commands, what a
    residual agent corrects; `planner` / `planner-full`: the privileged, noise-free planner in the paper /
    full preset's actions (blimpjax.control.planner; a ceiling, not a controller for the blimp); `lazy-pid`:
    the PID at the blimp's own altitude (the reward check's lazy controller). The same
    names as eval.score.tasks: a bare name flies the paper preset, `-full` the full one."""
    episodes: int = 1000
    """Fresh random-target episodes per policy."""
    seed: int = 0
    """The trainer's --seed: episodes are drawn from PRNGKey(10000 + seed), as in its results.json."""
    json: Path | None = None
    """Write one row per policy here."""
    noise: bool = True
    """Observation and actuator noise, the task's 5 % for every policy (whatever it trained with; the
    trainer's final evaluation flies it); --no-noise for none (docs/environment.md#noise-settings)."""
    backend: Literal["jax", "numpy"] = "jax"
    """Run policy files in JAX, or through blimpjax.NumpyPolicy on the host (the exported, numpy-only code
    the onboard computer runs; slower)."""
    target_altitude_range_m: tuple[float, float] | None = None
    """Draw the targets' altitude from this range (m) instead of each preset's."""
    target_xy_range_m: tuple[float, float] | None = None
    """Draw the targets' x and y from this range (m) instead of each preset's."""
    episode_steps: int | None = None
    """Policy steps per episode (0.5 s each) instead of 400 (200 s)."""
    obs_noise: float | None = None
    """Observation noise std (scaled units) instead of the task's 0.05 (the trainer's --eval-obs-noise;
    docs/environment.md#noise-settings)."""
    rerun: Path | None = None
    """Write the first --rerun-episodes episodes of every policy here as a Rerun recording (.rrd; the viz
    extra), one entity tree per policy and episode: open it with `rerun FILE`."""
    rerun_episodes: int = 3
    """Episodes per policy in the --rerun recording (the first of the evaluation's episodes)."""


def record_episodes(
    act, config: EnvConfig, key: jax.Array, episodes: int, first: int, obs_stack: int
) -> list[dict]:
    """The first `first` of the evaluation's `episodes` episodes, flown again with every step's samples
    (`eval.view.recording.flight_samples`): one dict of numpy arrays per episode, with `time_s`."""
    import numpy as np

    from blimpjax.envs.blimp import BlimpEnv
    from blimpjax.envs.rollout import rollout
    from eval.view.recording import flight_samples
    from train.common.evaluate import as_controller, episode_starts, task_episodes

    env = BlimpEnv(task_episodes(config))
    controller = as_controller(act, env.config, obs_stack)
    steps = config.episode_steps

    def fly(key):
        start = episode_starts(env, key, episodes, first)
        record = lambda state, extra, alive: flight_samples(state)  # noqa: E731
        return jax.vmap(lambda s: rollout(env, controller, s, steps, record)[1])(start)

    samples = jax.tree.map(np.asarray, jax.jit(fly)(key))
    time_s = (np.arange(steps) + 1) * config.ticks_per_step * config.dt
    return [{"time_s": time_s, **{k: v[i] for k, v in samples.items()}} for i in range(first)]


def episode_overrides(args: Args) -> dict:
    """The EnvConfig fields the episode flags set (validated when a config is built from them)."""
    names = ("target_altitude_range_m", "target_xy_range_m", "episode_steps")
    overrides = {name: getattr(args, name) for name in names if getattr(args, name) is not None}
    if args.obs_noise is not None:
        overrides["obs_noise_std"] = args.obs_noise
    return overrides


def with_overrides(config: EnvConfig, overrides: dict) -> EnvConfig:
    """`config` with the episode flags' fields; a bad value is a UsageError naming the field."""
    try:
        return config.replace(**overrides)
    except ValueError as error:
        raise UsageError(str(error)) from None


def resolve(spec: str, args: Args, overrides: dict, settings: Any) -> tuple[EnvConfig, Any, int]:
    """What `spec` (a controller name or a policy file) flies: its config (the episode flags' fields
    and the noise setting applied), its action function and its memory depth (`obs_stack`)."""
    obs_stack = 1
    if spec in PLANNER_PRESETS:
        config = with_overrides(make_config(PLANNER_PRESETS[spec]), overrides)
        act = make_planner(spec, config, settings)
    elif spec in PID_PRESETS:
        config = make_config(PID_PRESETS[spec])
        act = PIDController(config)
    elif spec in TEACHER_PID_PRESETS:  # what a residual agent corrects
        config = make_config(TEACHER_PID_PRESETS[spec])
        act = PIDController(config, TEACHER_GAINS)
    elif spec in LAZY_PRESETS:  # the PID at the blimp's own altitude
        config = make_config(LAZY_PRESETS[spec])
        act = OwnAltitude(PIDController(config), spec)
    elif spec in TEACHERS:
        config = make_config("paper")
        act = explore.TeacherController(config, TEACHER_GAIN_SETS[TEACHERS[spec]])
    else:
        try:
            controller = load_controller(spec, backend=args.backend, noise=True)
        except ValueError as error:
            raise UsageError(str(error)) from None
        saved = controller.policy.metadata.get("reward_config", {})
        # old spellings ("eps") included
        stored = sweep.from_saved(saved, sweep.env_flags(sweep=False))
        # the task's, as the trainer's evaluation flies (--eval-obs-noise)
        stored.pop("obs_noise_std", None)
        # the scheme and actuation it was trained with, as load_controller read them from the file
        stored |= {name: getattr(controller.config, name) for name in ("integrator", *ACTUATION_FIELDS)}
        config = make_config(controller.config.preset, continuous=controller.config.continuous, **stored)
        act, obs_stack = controller.policy_action, controller.obs_stack
    return with_noise(with_overrides(config, overrides), args.noise), act, obs_stack


def run(args: Args) -> list[dict]:
    if not args.policy:
        raise UsageError(f"give at least one policy: a policy.npz or one of {', '.join(CONTROLLER_NAMES)}")
    if not args.noise and args.obs_noise is not None:
        raise UsageError("--obs-noise sets the noise's std: it cannot go with --no-noise")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.json is not None:
        writable_file(args.json, "--json")
    if args.rerun is not None:
        from eval.view.recording import check_recording_path

        if not 1 <= args.rerun_episodes <= args.episodes:
            raise UsageError(
                f"--rerun-episodes must be in [1, --episodes = {args.episodes}], got {args.rerun_episodes}"
            )
        check_recording_path(args.rerun)
    overrides = episode_overrides(args)
    with_overrides(make_config("paper"), overrides)  # a bad value fails before any policy flies
    settings = planner_settings(args)
    rows, flights = [], {}
    for path in progress(args.policy, "policies"):
        config, act, obs_stack = resolve(str(path), args, overrides, settings)
        if str(path) in PLANNER_PRESETS:
            print(
                f"{path}: {settings.samples} sequences of {settings.horizon} steps every "
                f"{settings.every} steps, {args.episodes} episodes ...",
                flush=True,
            )
        started = time.perf_counter()
        metrics = jax.jit(
            lambda k, a=act, cfg=config, m=obs_stack: evaluate_policy(a, cfg, k, args.episodes, obs_stack=m)
        )(jax.random.PRNGKey(10_000 + args.seed))
        metrics = jax.block_until_ready(metrics)
        wall_s = time.perf_counter() - started
        row = {
            "policy": str(path),
            "preset": config.preset,
            **overrides,
            "obs_noise_std": float(config.obs_noise_std),
        }
        if not args.noise:
            row["noise"] = False
        if args.backend != "jax":
            row["backend"] = args.backend
        if str(path) in PLANNER_PRESETS:
            row["planner"] = dataclasses.asdict(settings)
        row |= result_row(metrics)
        row["wall_s"] = round(wall_s, 1)  # compilation included
        print(
            f"{path}: success {row['success_rate']:.1%}  held {row['held_rate']:.1%}  return "
            f"{row['return_mean']:.2f}  "
            f"|alt err| {row['altitude_error_m']:.1f} m  crashes {row['crash_rate']:.1%}",
            flush=True,
        )
        print_bands(None, row, reach_times=True)
        held = "  ".join(f"{k} m {v:.0%}" for k, v in row["held_by_target_altitude"].items())
        decisions = args.episodes * config.episode_steps / wall_s
        print(f"held by target altitude: {held}\n{wall_s:.1f} s, {decisions:,.0f} decisions/s", flush=True)
        rows.append(row)
        if args.rerun is not None:
            key = jax.random.PRNGKey(10_000 + args.seed)
            episodes = record_episodes(act, config, key, args.episodes, args.rerun_episodes, obs_stack)
            name = policy_name(path)
            if any(k.startswith(f"{name}-episode-") for k in flights):  # two files in folders of one name
                name = f"{name}-{len(rows) - 1}"
            flights |= {f"{name}-episode-{i}": episode for i, episode in enumerate(episodes)}
    if args.json is not None:
        write_json(args.json, rows)
        print(f"wrote {args.json}")
    if args.rerun is not None:
        from eval.view.recording import write_recording

        write_recording(args.rerun, flights, success_radius_m=float(config.success_radius_m))
        print(f"wrote {args.rerun} ({len(flights)} episodes; open it with: rerun {args.rerun})")
    return rows


def policy_name(path: Path) -> str:
    """A policy's name in a recording: `pid`, `planner`, ... or a policy file's folder (`main-qrdqn`)."""
    if path.suffix != ".npz":
        return str(path)
    return path.parent.name or path.stem


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: run(parse(Args, argv)))


if __name__ == "__main__":
    sys.exit(main())
