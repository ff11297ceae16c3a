"""A training run's directory, `checkpoints/runs/NAME/`, for both trainers.

config.json      every flag of the run, flat (what --resume and train.export read back)
metrics.csv      one row per chunk and member (train.qrdqn) or per evaluation (train.ppo)
orbax/           checkpoints of the whole training state (train.qrdqn)
policy.npz       the exported policy (policy-K.npz per member of a sweep)
results.json     the final evaluation
learning_curve.png
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

RUNS_DIR = Path("checkpoints/runs")


def run_directory(name: str | None, prefix: str, runs_dir: Path = RUNS_DIR) -> Path:
    """The absolute directory of a new run (a name made from the time when none is given), created."""
    path = (runs_dir / (name or time.strftime(f"{prefix}-%Y%m%d-%H%M%S"))).resolve()
    path.mkdir(parents=True, exist_ok=True)
    return path


def flat_fields(config: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """A config made of nested dataclasses as one flat dict of its leaf fields (their names are the flags)."""
    out: dict[str, Any] = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out |= flat_fields(value, skip)
        elif field.name not in skip:
            out[field.name] = value
    return out


def from_flat(cls: type, flat: dict[str, Any]) -> Any:
    """A dataclass whose fields are values or dataclasses of values, from one flat dict of leaf
    values (unknown names are skipped: a flag of an older version that no longer exists)."""
    nested = {f.name: f.default_factory for f in dataclasses.fields(cls) if isinstance(f.default_factory, type)}
    nested = {name: part for name, part in nested.items() if dataclasses.is_dataclass(part)}
    own = {f.name for f in dataclasses.fields(cls)} - set(nested)
    values: dict[str, dict[str, Any]] = {part: {} for part in nested}
    top: dict[str, Any] = {}
    for name, value in flat.items():
        value = tuple(value) if isinstance(value, list) else value
        owner = next((p for p, c in nested.items() if name in {f.name for f in dataclasses.fields(c)}), None)
        if owner is not None:
            values[owner][name] = value
        elif name in own:
            top[name] = value
    return cls(**top, **{part: factory(**values[part]) for part, factory in nested.items()})


def flat_getattr(self: Any, name: str) -> Any:
    """`__getattr__` for a dataclass of dataclasses: a leaf field by its flat name (as its flag)."""
    for part in dataclasses.fields(self):
        inner = self.__dict__.get(part.name)
        if dataclasses.is_dataclass(inner) and name in {f.name for f in dataclasses.fields(inner)}:
            return getattr(inner, name)
    raise AttributeError(name)


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")


def read_config(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "config.json").read_text())


class MetricsLog:
    """metrics.csv: a header, then rows; on resume, the rows after the restored chunk are dropped."""

    def __init__(self, path: Path, header: str, chunk_column: int | None = None, resume_from: int = 0):
        self.path = path
        if resume_from > 0 and path.exists() and chunk_column is not None:
            head, *rows = path.read_text().splitlines(keepends=True)
            path.write_text(head + "".join(r for r in rows if int(r.split(",")[chunk_column]) <= resume_from))
        else:
            path.write_text(header.rstrip("\n") + "\n")

    def write(self, rows: list[list[Any]]) -> None:
        with self.path.open("a") as log:
            for row in rows:
                log.write(",".join(str(c) for c in row) + "\n")


CSV_HEADER = "member,config,seed,chunk,env_steps,wall_s,steps_per_s,episodes,success_rate,return_mean,crashes,loss,epsilon"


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
) -> tuple[Any, float]:
    """The host loop of a chunked run: `runner, summary = chunk(runner)` until `total_steps`, a
    progress line and one metrics.csv row per member and chunk, an orbax checkpoint every
    `checkpoint_every` chunks and at the end; on `resume`, from the last checkpoint.

    `members` are (grid point, seed offset) pairs; `summary` holds per member the chunk's
    `episodes`, `reached_sum`, `return_sum`, `crashes`, `loss` and `epsilon`. Every process of a
    multi-host run calls it (orbax saves from all of them); process 0 alone logs. Returns the
    last state and the `time.perf_counter()` at which the loop began.
    """
    import jax
    import numpy as np
    import orbax.checkpoint as ocp

    from train.sharding import to_host

    lead = jax.process_index() == 0
    say = print if lead else (lambda *a, **k: None)
    manager = ocp.CheckpointManager(run_dir / "orbax", options=ocp.CheckpointManagerOptions(max_to_keep=2))
    num_chunks, first = total_steps // chunk_steps, 0
    if resume and manager.latest_step() is not None:
        first = manager.latest_step()
        runner = manager.restore(first, args=ocp.args.StandardRestore(runner))
        say(f"resumed {run_dir} at chunk {first} / {num_chunks}")
    log = MetricsLog(run_dir / "metrics.csv" if lead else Path(os.devnull), CSV_HEADER, chunk_column=3, resume_from=first)
    where += f" on {jax.process_count()} processes" if jax.process_count() > 1 else ""
    say(f"training {len(members)} agent(s) x {where}, {total_steps:,} env steps each -> {run_dir}")
    t0 = time.perf_counter()
    for c in range(first, num_chunks):
        tc = time.perf_counter()
        runner, summary = chunk(runner)
        summary = to_host(summary)
        wall, rate = time.perf_counter() - t0, chunk_steps * len(members) / (time.perf_counter() - tc)
        env_steps = (c + 1) * chunk_steps
        episodes = np.maximum(summary["episodes"], 1)
        success, ret = summary["reached_sum"] / episodes, summary["return_sum"] / episodes
        log.write(
            [i, g, seed + s, c + 1, env_steps, f"{wall:.1f}", f"{rate:.0f}", int(summary["episodes"][i]), f"{success[i]:.4f}"]
            + [f"{ret[i]:.3f}", int(summary["crashes"][i]), f"{summary['loss'][i]:.5f}", f"{summary['epsilon'][i]:.3f}"]
            for i, (g, s) in enumerate(members)
        )
        say(
            f"[{env_steps / total_steps:6.1%}] {env_steps:>12,} steps  {rate:>9,.0f} steps/s  "
            f"success {success.mean():.2f}  return {ret.mean():8.2f}  eps {summary['epsilon'].mean():.2f}  "
            f"loss {summary['loss'].mean():.4f}  {wall:6.0f} s",
            flush=True,
        )
        if (c + 1) % checkpoint_every == 0 or c + 1 == num_chunks:
            manager.save(c + 1, args=ocp.args.StandardSave(runner))
    manager.wait_until_finished()
    return runner, t0
