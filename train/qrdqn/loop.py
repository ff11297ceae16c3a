"""The host loop of a chunked training run: one compiled chunk after another, a progress line, a
metrics.csv row and TensorBoard scalars per member and chunk, checkpoints, and the divergence guard.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from train.common import checkpoints, logs
from train.common.launch import RunError

# What a chunk's summary sums over its iterations (the agent's own episodes that ended in it); every
# other statistic of the summary is a mean over the iterations, and `finite` the divergence guard.
CHUNK_SUMS = ("episodes", "return_sum", "reached_sum", "held_sum", "crashes")


def training_statistics(summary: dict[str, Any]) -> dict[str, Any]:
    """The chunk's `logs.TRAINING_COLUMNS`, per member, from its summary (rates per ended episode)."""
    import numpy as np

    episodes = np.maximum(summary["episodes"], 1)
    return {
        "episodes": summary["episodes"],
        "success_rate": summary["reached_sum"] / episodes,
        "held_rate": summary["held_sum"] / episodes,
        "return_mean": summary["return_sum"] / episodes,
        "crashes": summary["crashes"],
        "loss": summary["loss"],
        "epsilon": summary["epsilon"],
    }


def train_chunks(
    run_dir: Path,
    runner: Any,
    chunk: Any,
    members: list[tuple[int, int]],
    seed: int,
    chunk_steps: int,
    total_steps: int,
    checkpoint_every: int,
    resume: bool,
    where: str,
    evaluate: Callable[[Any], dict[str, Any]] | None = None,
    num_evals: int = 0,
) -> tuple[Any, float]:
    """The host loop of a chunked run: `runner, summary = chunk(runner)` until `total_steps`, a
    progress line and one metrics.csv row per member and chunk, an orbax checkpoint every
    `checkpoint_every` chunks and at the end; on `resume`, from the last checkpoint.

    `members` are (grid point, seed offset) pairs; `summary` holds per member the chunk's
    `episodes`, `reached_sum`, `held_sum`, `return_sum`, `crashes`, `loss`, `epsilon` and `finite`
    (a chunk whose loss or parameters are not finite stops the run: a RunError). Every process of a
    multi-host run calls it (orbax saves from all of them); process 0 alone logs. Returns the
    last state and the `time.perf_counter()` at which the loop began.

    `evaluate(runner)`, `num_evals` times (`train.common.evaluate.eval_chunks`), is the greedy evaluation of
    --num-evals: per member its `success_rate` and `held_rate`, logged in metrics.csv's greedy columns
    and TensorBoard's `greedy/`; its seconds are counted apart (`eval_s`) from the training's.
    """
    import jax
    import numpy as np

    from train.common.evaluate import eval_chunks
    from train.common.sharding import to_host

    lead = jax.process_index() == 0
    say = print if lead else (lambda *a, **k: None)
    manager = checkpoints.manager(run_dir)
    num_chunks, first = total_steps // chunk_steps, 0
    if resume:
        first, runner = checkpoints.restore_intact(manager, runner, lambda line: say(line, flush=True))
        say(
            f"resumed {run_dir} at chunk {first} / {num_chunks}"
            if first
            else f"no intact checkpoint in {run_dir}: from the start"
        )
    csv_path = run_dir / "metrics.csv" if lead else Path(os.devnull)
    log = logs.MetricsLog(csv_path, logs.CSV_HEADER, chunk_column=3, resume_from=first)
    purge_step = (first + 1) * chunk_steps if resume else None
    board = logs.Board(run_dir, purge_step=purge_step, enabled=lead)
    where += f" on {jax.process_count()} processes" if jax.process_count() > 1 else ""
    say(f"training {len(members)} agent(s) x {where}, {total_steps:,} env steps each -> {run_dir}")
    eval_at = set(eval_chunks(num_evals, num_chunks)) if evaluate and lead else set()
    # a sweep's progress: the steps of each member, the rate of all of them together
    each, every = (" each", f" (all {len(members)})") if len(members) > 1 else ("", "")
    t0, eval_s = time.perf_counter(), 0.0
    for c in range(first, num_chunks):
        tc = time.perf_counter()
        runner, summary = chunk(runner)
        summary = to_host(summary)
        wall, rate = time.perf_counter() - t0, chunk_steps * len(members) / (time.perf_counter() - tc)
        env_steps = (c + 1) * chunk_steps
        stats = training_statistics(summary)
        greedy = None
        if c + 1 in eval_at:
            te = time.perf_counter()
            greedy = to_host(evaluate(runner))
            eval_s += time.perf_counter() - te
            wall = time.perf_counter() - t0
        rows = []
        for i, (g, s) in enumerate(members):
            values = {name: column[i] for name, column in stats.items()}
            mine = None if greedy is None else {k: float(v[i]) for k, v in greedy.items()}
            rows.append(
                [i, g, seed + s, c + 1, env_steps, f"{wall:.1f}", f"{rate:.0f}", *logs.csv_cells(values)]
                + logs.greedy_cells(mine, eval_s)
            )
            board.scalars(i, env_steps, values | {"env_steps_per_s": rate})
            if mine is not None:
                board.scalars(i, env_steps, mine, group="greedy")
        log.write(rows)
        shown = "" if greedy is None else f"  greedy {np.mean(greedy['success_rate']):.2f}"
        if "demo_weight" in summary:  # --demo-advisor-alpha
            shown += f"  demo weight {np.mean(summary['demo_weight']):.2f}"
        say(
            f"[{env_steps / total_steps:6.1%}] {env_steps:>12,} steps{each}  {rate:>9,.0f} steps/s{every}  "
            f"success {stats['success_rate'].mean():.2f}  held {stats['held_rate'].mean():.2f}  "
            f"return {stats['return_mean'].mean():8.2f}  eps {summary['epsilon'].mean():.2f}  "
            f"loss {summary['loss'].mean():.4f}  {wall:6.0f} s{shown}",
            flush=True,
        )
        if "finite" in summary and not np.all(summary["finite"]):
            manager.wait_until_finished()
            board.close()
            bad = np.flatnonzero(~summary["finite"])
            raise RunError(diverged_message(run_dir, c + 1, bad, manager.latest_step()))
        if (c + 1) % checkpoint_every == 0 or c + 1 == num_chunks:
            checkpoints.save(manager, c + 1, runner)
    board.close()
    manager.wait_until_finished()
    return runner, t0


def diverged_message(run_dir: Path, chunk: int, members: Any, last_good: int | None) -> str:
    """The one line a diverged run stops with: which chunk and members, and the last good checkpoint."""
    good = (
        f"checkpoint {last_good} in {run_dir / 'orbax'} holds the last finite state"
        if last_good
        else "no checkpoint was saved yet"
    )
    return (
        f"training diverged in chunk {chunk}: non-finite loss or parameters in member(s) "
        f"{', '.join(str(int(m)) for m in members)}; {good} (resuming repeats the same steps: start "
        "a new run with a smaller --learning-rate or --max-grad-norm); no policy.npz or results.json "
        "was written"
    )
