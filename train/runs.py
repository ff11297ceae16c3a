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
    """A dataclass whose fields are dataclasses, from one flat dict of leaf values (unknown names
    are skipped: a flag of an older version that no longer exists)."""
    parts = {f.name: f.default_factory for f in dataclasses.fields(cls)}  # type: ignore[misc]
    values: dict[str, dict[str, Any]] = {part: {} for part in parts}
    for name, value in flat.items():
        owner = next((p for p, c in parts.items() if name in {f.name for f in dataclasses.fields(c)}), None)
        if owner is not None:
            values[owner][name] = tuple(value) if isinstance(value, list) else value
    return cls(**{part: factory(**values[part]) for part, factory in parts.items()})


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
