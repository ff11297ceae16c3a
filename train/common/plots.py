"""The learning curve of a run: success rate (and held rate, dashed) against env steps and against wall time.

    python -m train.common.plots checkpoints/runs/NAME            # writes NAME/learning_curve.png

Reads the run's `metrics.csv` (train.qrdqn: one row per member and chunk, the success rate over
the training episodes that ended in the chunk, exploration included, and on the chunks of
`--num-evals` the greedy policy on fresh episodes, drawn as the solid line with the training episodes
faint beside it, against the training's own time; train.ppo: one row per brax evaluation, the
deterministic policy on fresh episodes) and, where the run has finished, marks each member's final
evaluation from `results.json`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from train.common import logs, sweep


def plot_learning_curve(run_dir: Path, out: Path | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    rows = logs.read_rows(run_dir)
    if not rows:
        raise ValueError(f"{run_dir / 'metrics.csv'} has no rows yet")
    members = sorted({int(r["member"]) for r in rows})
    algorithm, config = "qrdqn", {}
    if (run_dir / "config.json").exists():
        config = json.loads((run_dir / "config.json").read_text())
        algorithm = config.get("algorithm", "qrdqn")
    sweep = sweep_labels(config)
    labels = {"ppo": ("PPO", "deterministic policy, fresh episodes", "final evaluation")}
    title, curve, final_label = labels.get(algorithm, ("QR-DQN", "training episodes", "greedy evaluation"))
    greedy_run = any(r.get("greedy_success_rate") for r in rows)  # train.qrdqn --num-evals
    if greedy_run:
        curve = f"greedy, {config.get('curve_episodes', 'fresh')} fresh episodes"
        final_label = f"final evaluation, {config.get('eval_episodes', '')} episodes"
    results = {}
    if (run_dir / "results.json").exists():
        results = {m["member"]: m for m in json.loads((run_dir / "results.json").read_text())["members"]}

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for m in members:
        mine = [r for r in rows if int(r["member"]) == m]
        grid_point = int(mine[0].get("config", -1))  # PPO logs have no sweep grid
        point = sweep[grid_point] if 0 <= grid_point < len(sweep) else ""
        label = f"member {m}: {point}seed {mine[0]['seed']}" if len(members) > 1 else curve
        greedy = [r for r in mine if r.get("greedy_success_rate")]
        if greedy:
            (line,) = plot_curve(axes, greedy, "greedy_success_rate", "o-", 1.4, label, ms=3)
            held = "held (last 60 s)" if m == members[0] else None
            plot_curve(axes, greedy, "greedy_held_rate", "--", 1.0, held, line)
            label = "training episodes (exploring)" if m == members[0] else None
            plot_curve(axes, mine, "success_rate", "-", 0.8, label, line, alpha=0.35)
        else:
            (line,) = plot_curve(axes, mine, "success_rate", "-", 1.2, label)
            # runs before the held metric have none
            if all(r.get("held_rate") not in (None, "") for r in mine):
                held = "held (last 60 s)" if m == members[0] else None
                plot_curve(axes, mine, "held_rate", "--", 1.0, held, line)
        if m in results and "success_rate" in results[m]:
            final = 100 * results[m]["success_rate"]
            label = final_label if m == members[0] else None
            axes[0].plot(int(mine[-1]["env_steps"]) / 1e6, final, "s", color=line.get_color(), label=label)
            axes[1].plot(training_minutes(mine[-1]), final, "s", color=line.get_color())
    axes[0].set_xlabel("env steps (millions, per agent)")
    axes[1].set_xlabel("training wall time (min, evaluations excluded)" if greedy_run else "wall time (min)")
    axes[0].set_ylabel("episodes reaching the target (%); dashed: held")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_ylim(0, 100)
    axes[0].legend(loc="center right", fontsize=8)
    fig.suptitle(f"{title} learning curve: {run_dir.name}")
    fig.tight_layout()
    out = Path(out) if out is not None else run_dir / "learning_curve.png"
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def training_minutes(row: dict[str, str]) -> float:
    """A metrics.csv row's wall time in minutes, less its evaluations' time where the log counts it."""
    return (float(row["wall_s"]) - float(row.get("eval_s") or 0.0)) / 60


def plot_curve(axes, rows, column, style, width, label, like=None, **kwargs):
    """One metrics.csv column (a rate) in %, against env steps on `axes[0]` and training minutes on
    `axes[1]`, in `like`'s colour where given; returns the first axis's lines."""
    color = {} if like is None else {"color": like.get_color()}
    values = [100 * float(r[column]) for r in rows]
    steps, minutes = [int(r["env_steps"]) / 1e6 for r in rows], [training_minutes(r) for r in rows]
    lines = axes[0].plot(steps, values, style, lw=width, label=label, **color, **kwargs)
    axes[1].plot(minutes, values, style, lw=width, color=lines[0].get_color(), **kwargs)
    return lines


def sweep_labels(config: dict) -> list[str]:
    """Per grid point of a train.qrdqn sweep, the values of the flags that vary ("navigate_z 1, hover_z 3,
    ")."""
    if config.get("algorithm", "qrdqn") != "qrdqn" or not config:
        return []
    flags_type = sweep.env_flags(sweep=True)
    flags = flags_type(**sweep.from_saved(config, flags_type))
    return sweep.labels(sweep.sweep_grid(flags))  # the trainer's own grid order


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    usage = "usage: python -m train.common.plots RUN_DIR [OUT.png]   (writes RUN_DIR/learning_curve.png)"
    if argv in (["-h"], ["--help"]):
        print(usage)
        return 0
    if len(argv) not in (1, 2) or argv[0].startswith("-"):
        print(usage, file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    if not (run_dir / "metrics.csv").exists():
        print(
            f"error: {run_dir}: no metrics.csv (is it a run directory under checkpoints/runs/?)",
            file=sys.stderr,
        )
        return 2
    try:
        out = plot_learning_curve(run_dir, argv[1] if len(argv) == 2 else None)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
