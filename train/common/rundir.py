"""A training run's directory, `checkpoints/runs/NAME/`, for both trainers, and its config.json.

config.json      every flag of the run, flat (what --resume and train.common.export read back)
metrics.csv      one row per chunk and member (train.qrdqn) or per evaluation (train.ppo): train.common.logs
orbax/           checkpoints of the whole training state; only finite states are saved:
train.common.checkpoints policy.npz       the exported policy (policy-K.npz per member of a sweep)
results.json     the final evaluation
learning_curve.png
tensorboard/     TensorBoard event files: member-K/ scalars, and each member's HParams: train.common.logs

A name is one directory under the runs directory; an existing run is only continued (--resume) or
replaced (--overwrite), never mixed with a new one. The small files are written whole or not at
all (`blimpjax.onboard.files.atomic_write`). A config is a dataclass of dataclasses of flags; config.json
stores it flat, by flag name (`flat_fields`, `from_flat`).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from blimpjax.onboard.files import atomic_write
from train.common.launch import PLACEMENT_FIELDS, UsageError

RUNS_DIR = Path("checkpoints/runs")
# Flags of where a run is placed, not of the run: left out of its config.json (a resume names the run
# directory itself).
NOT_SAVED = ("runs_dir", "overwrite", *PLACEMENT_FIELDS)


def run_directory(name: str | None, prefix: str, runs_dir: Path = RUNS_DIR, overwrite: bool = False) -> Path:
    """The absolute directory of a new run (a name made from the time when none is given), created
    and checked writable. A name is one path component; an existing non-empty run directory is
    refused unless `overwrite`, which removes it first."""
    if name is not None and (name in ("", ".", "..") or Path(name).name != name or "\\" in name):
        raise UsageError(f"--name {name!r} must be a single directory name (the run goes under {runs_dir})")
    path = (runs_dir / (name or time.strftime(f"{prefix}-%Y%m%d-%H%M%S"))).resolve()
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        if not overwrite:
            raise UsageError(f"{path} exists: --resume {path} continues that run, --overwrite replaces it")
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    writable_dir(path, "run directory")
    return path


def writable_dir(path: Path, what: str, shown: Path | None = None) -> Path:
    """Create `path` (a directory) and check that a file can be written in it, before any work."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check-"):
            pass
    except OSError as error:
        raise UsageError(f"{what} {shown or path}: cannot write there ({error.strerror or error})") from None
    return path


def writable_file(path: Path, what: str) -> Path:
    """Check, before any work, that the file `path` can be written (its folder is created)."""
    if path.is_dir():
        raise UsageError(f"{what} {path} is a directory, not a file")
    writable_dir(path.parent, what, shown=path)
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
    nested = {
        f.name: f.default_factory for f in dataclasses.fields(cls) if isinstance(f.default_factory, type)
    }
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


def write_json(path: Path, data: Any, announce: bool = False) -> None:
    """`data` as JSON at `path`, whole or not at all; with `announce`, its folder made and a "wrote" line."""
    if announce:
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        f.write(json.dumps(data, indent=2, default=str) + "\n")
    if announce:
        print(f"wrote {path}")


def read_config(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "config.json").read_text())
