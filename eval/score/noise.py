"""How a task's result moves with the observation noise: hover altitude error, far-start undershoot.

    python -m eval.score.noise --controller checkpoints/robust-qrdqn/policy.npz \
        --obs-noise 0 0.01 0.02 0.03 0.05
    python -m eval.score.noise --controller pid A/policy.npz --task far --seeds 0 1 2 \
        --json far.json --plot far.png

Each controller flies the task (`eval.score.tasks`, nominal conditions) once per observation-noise std
(scaled units, the trainer's `--obs-noise`; the actuator noise stays the preset's 5 %) and noise
seed. The paper's text injects 5 % on observations and actions, our default; the code it published
has none on the observations in its first commit and 0.02 today. The figure plots the task's
headline number against the std, one point per seed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np

from eval.score.tasks import (
    TASKS,
    Condition,
    PlannerFlags,
    cli_main,
    fly_task,
    make_controllers,
    planner_settings,
    task_metrics,
)
from train.common.launch import UsageError
from train.common.rundir import writable_file, write_json

# The number each task's figure shows, and the goal band drawn behind it (agents issue).
HEADLINE = {
    "hover": ("mean_altitude_error_m", "hover: mean signed altitude error (m)", (-1.0, 1.0)),
    "far": ("max_altitude_undershoot_m", "far start: largest altitude undershoot (m)", (0.0, 5.0)),
}


@dataclasses.dataclass
class Args(PlannerFlags):
    """Fly controllers through a task at several observation-noise levels and seeds."""

    controller: tuple[str, ...] = ("pid",)
    """pid, pid-full, teacher, teacher-pid(-full), planner, planner-full or policy.npz files (see
    eval.score.tasks)."""
    task: Literal["hover", "far"] = "hover"
    """hover at (0, 0, 50) for 600 s, or the far start (0, 0, 100) -> (50, 50, 70)."""
    obs_noise: tuple[float, ...] = (0.0, 0.01, 0.02, 0.03, 0.05)
    """Observation noise stds in scaled units (0.05: the paper's text and the task's; train.qrdqn trains at
    0.02; docs/environment.md#noise-settings)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Noise seeds flown at each level."""
    json: Path | None = None
    """Write every flight's metrics here."""
    plot: Path | None = None
    """Write the figure here (PNG)."""


def run(args: Args) -> list[dict]:
    if not args.obs_noise or not args.seeds:
        raise UsageError("give at least one --obs-noise value and one --seeds value")
    for path, flag in ((args.json, "--json"), (args.plot, "--plot")):
        if path is not None:
            writable_file(path, flag)
    task = TASKS[args.task]
    key = HEADLINE[args.task][0]
    settings = planner_settings(args)
    rows = []
    for std in args.obs_noise:
        for controller in make_controllers(args.controller, True, obs_noise=std, planner=settings):
            for seed in args.seeds:
                metrics = task_metrics(task, fly_task(controller, task, [Condition()], seed=seed)[0])
                rows.append({"controller": controller.name, "obs_noise_std": std, "seed": seed, **metrics})
                value = metrics.get(key)
                shown = "-" if value is None else f"{value:+.2f}"
                print(f"{controller.name:>16}  obs noise {std:.3f}  seed {seed}  {key} {shown}", flush=True)
    print_summary(rows, key)
    if args.json is not None:
        write_json(args.json, rows)
        print(f"wrote {args.json}")
    if args.plot is not None:
        noise_figure(rows, args.task, args.plot)
        print(f"wrote {args.plot}")
    return rows


def summary(rows: list[dict], key: str) -> list[dict]:
    """Per controller and noise level: the mean, min and max of `key` over the seeds."""
    out = []
    for name in dict.fromkeys(r["controller"] for r in rows):
        for std in dict.fromkeys(r["obs_noise_std"] for r in rows):
            values = [
                r[key]
                for r in rows
                if r["controller"] == name and r["obs_noise_std"] == std and r[key] is not None
            ]
            if values:
                out.append(
                    {
                        "controller": name,
                        "obs_noise_std": std,
                        "mean": float(np.mean(values)),
                        "min": float(np.min(values)),
                        "max": float(np.max(values)),
                        "seeds": len(values),
                    }
                )
    return out


def print_summary(rows: list[dict], key: str) -> None:
    print(f"\n{key} over the seeds (mean [min, max]):")
    for s in summary(rows, key):
        print(
            f"  {s['controller']:>16}  obs noise {s['obs_noise_std']:.3f}: {s['mean']:+.2f} "
            f"[{s['min']:+.2f}, {s['max']:+.2f}]"
        )


def noise_figure(rows: list[dict], task_name: str, path: Path) -> None:
    from eval.view import figures

    plt = figures.plt
    key, label, (low, high) = HEADLINE[task_name]
    names = list(dict.fromkeys(r["controller"] for r in rows))
    colour = figures.colours(names)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.axhspan(low, high, color="0.9", label=f"goal [{low:g}, {high:g}] m")
    for name in names:
        points = [
            (r["obs_noise_std"], r[key]) for r in rows if r["controller"] == name and r[key] is not None
        ]
        if points:
            x, y = np.asarray(points).T
            ax.scatter(x, y, s=14, color=colour[name], alpha=0.6)
        means = [s for s in summary(rows, key) if s["controller"] == name]
        ax.plot(
            [s["obs_noise_std"] for s in means], [s["mean"] for s in means], color=colour[name], label=name
        )
    ax.axvline(0.02, color="0.5", lw=0.8, ls=":")
    ax.axvline(0.05, color="0.5", lw=0.8, ls="--")
    ax.set_xlabel("observation noise std (scaled; dotted: the paper's code today, dashed: its text)")
    ax.set_ylabel(label)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    return cli_main(Args, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
