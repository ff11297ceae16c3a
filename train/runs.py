"""A training run's directory, `checkpoints/runs/NAME/`, for both trainers.

config.json      every flag of the run, flat (what --resume and train.export read back)
metrics.csv      one row per chunk and member (train.qrdqn) or per evaluation (train.ppo)
orbax/           checkpoints of the whole training state (train.qrdqn); only finite states are saved
policy.npz       the exported policy (policy-K.npz per member of a sweep)
results.json     the final evaluation
learning_curve.png
tensorboard/     TensorBoard event files: member-K/ scalars per chunk, and each member's HParams

A name is one directory under the runs directory; an existing run is only continued (--resume) or
replaced (--overwrite), never mixed with a new one. The small files are written whole or not at
all (`blimpjax.files.atomic_write`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from blimpjax.files import atomic_write
from train.launch import PLACEMENT_FIELDS, RunError, UsageError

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


def write_json(path: Path, data: Any) -> None:
    with atomic_write(path) as f:
        f.write(json.dumps(data, indent=2, default=str) + "\n")


def read_config(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "config.json").read_text())


class MetricsLog:
    """metrics.csv: a header, then rows; on resume, the rows after the restored chunk are dropped."""

    def __init__(self, path: Path, header: str, chunk_column: int | None = None, resume_from: int = 0):
        self.path = path
        if resume_from > 0 and path.exists() and chunk_column is not None:
            head, *rows = path.read_text().splitlines(keepends=True)
            text = head + "".join(r for r in rows if int(r.split(",")[chunk_column]) <= resume_from)
        else:
            text = header.rstrip("\n") + "\n"
        with atomic_write(path) as f:
            f.write(text)

    def write(self, rows: list[list[Any]]) -> None:
        """Append whole rows in one write (a kill leaves at most the last chunk's rows out, never half a
        row)."""
        with self.path.open("a") as log:
            log.write("".join(",".join(str(c) for c in row) + "\n" for row in rows))
            log.flush()


CSV_HEADER = (
    "member,config,seed,chunk,env_steps,wall_s,steps_per_s,episodes,success_rate,held_rate,return_mean,"
    "crashes,loss,epsilon"
)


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
    `episodes`, `reached_sum`, `held_sum`, `return_sum`, `crashes`, `loss`, `epsilon` and `finite`
    (a chunk whose loss or parameters are not finite stops the run: a RunError). Every process of a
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
    if resume:
        first, runner = restore_intact(manager, runner, lambda line: say(line, flush=True))
        say(
            f"resumed {run_dir} at chunk {first} / {num_chunks}"
            if first
            else f"no intact checkpoint in {run_dir}: from the start"
        )
    log = MetricsLog(
        run_dir / "metrics.csv" if lead else Path(os.devnull), CSV_HEADER, chunk_column=3, resume_from=first
    )
    board = Board(
        run_dir, len(members), purge_step=(first + 1) * chunk_steps if resume else None, enabled=lead
    )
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
        held = summary["held_sum"] / episodes
        log.write(
            [
                i,
                g,
                seed + s,
                c + 1,
                env_steps,
                f"{wall:.1f}",
                f"{rate:.0f}",
                int(summary["episodes"][i]),
                f"{success[i]:.4f}",
            ]
            + [f"{held[i]:.4f}", f"{ret[i]:.3f}", int(summary["crashes"][i]), f"{summary['loss'][i]:.5f}"]
            + [f"{summary['epsilon'][i]:.3f}"]
            for i, (g, s) in enumerate(members)
        )
        for i in range(len(members)):
            values = {
                "success_rate": success[i],
                "held_rate": held[i],
                "return_mean": ret[i],
                "episodes": summary["episodes"][i],
            }
            values |= {
                "crashes": summary["crashes"][i],
                "loss": summary["loss"][i],
                "epsilon": summary["epsilon"][i],
            }
            board.scalars(i, env_steps, values | {"env_steps_per_s": rate})
        say(
            f"[{env_steps / total_steps:6.1%}] {env_steps:>12,} steps  {rate:>9,.0f} steps/s  "
            f"success {success.mean():.2f}  held {held.mean():.2f}  return {ret.mean():8.2f}  "
            f"eps {summary['epsilon'].mean():.2f}  loss {summary['loss'].mean():.4f}  {wall:6.0f} s",
            flush=True,
        )
        if "finite" in summary and not np.all(summary["finite"]):
            manager.wait_until_finished()
            board.close()
            raise RunError(
                diverged_message(run_dir, c + 1, np.flatnonzero(~summary["finite"]), manager.latest_step())
            )
        if (c + 1) % checkpoint_every == 0 or c + 1 == num_chunks:
            manager.save(c + 1, args=ocp.args.StandardSave(runner))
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
        f"a new run "
        f"with a smaller --learning-rate or --max-grad-norm); no policy.npz or results.json was written"
    )


# ----- resume -----


def given_flags(argv: Sequence[str], names: Sequence[str], aliases: dict[str, str]) -> set[str]:
    """The field names of the flags a command line names (`--x-y V`, `--x-y=V`, `--no-x-y`, an old alias)."""
    by_alias = {old: new for new, old in aliases.items()}
    given = set()
    for token in argv:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=")[0].replace("-", "_")
        name = by_alias.get(name, name)
        if name not in names and name.startswith("no_") and name[3:] in names:
            name = name[3:]
        given.add(name)
    return given


def resumed_flags(
    saved: dict[str, Any], asked: dict[str, Any], given: set[str], changeable: Sequence[str]
) -> dict[str, Any]:
    """The flat config a resumed run continues with: the saved one, with the `changeable` flags the
    command line gives. A given flag that would change anything else is refused by name."""
    for name in sorted(given & set(asked) - set(changeable)):
        if name not in saved:
            raise UsageError(
                f"--{name.replace('_', '-')} cannot be given with --resume (the run's directory is "
                f"the one resumed)"
            )
        if asked[name] != saved[name]:
            allowed = ", ".join(f"--{c.replace('_', '-')}" for c in changeable)
            raise UsageError(
                f"--{name.replace('_', '-')} cannot change on --resume (the run has {saved.get(name)}, given "
                f"{asked[name]}); only {allowed} can: start a new run (--name) to change it"
            )
    changes = {name: asked[name] for name in changeable if name in given}
    if "total_steps" in changes and changes["total_steps"] < saved["total_steps"]:
        raise UsageError(
            f"--total-steps on --resume extends a run: {changes['total_steps']} < its {saved['total_steps']}"
        )
    return saved | changes


def restore_intact(manager: Any, target: Any, say: Callable[[str], None]) -> tuple[int, Any]:
    """The newest checkpoint that restores, as (step, state); (0, target) when there is none.

    A damaged checkpoint (a file cut short, a missing piece) is moved aside to `orbax-damaged/`
    with a one-line note, and the one before it is tried; a checkpoint whose arrays have other
    shapes than `target` (another network or env size) is a UsageError naming the first one."""
    import orbax.checkpoint as ocp

    wanted = _shapes(target)
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            shapes = _stored_shapes(manager, step)
        except Exception as error:  # noqa: BLE001  (any unreadable metadata is damage)
            _set_aside(manager, step, error, say)
            continue
        if set(shapes) != set(wanted):
            extra = sorted(set(shapes) ^ set(wanted))[0]
            side = "the checkpoint" if extra in shapes else "this run's state"
            raise UsageError(
                f"checkpoint {step} does not fit this run: {extra} is only in {side} (written by "
                f"another version of the code?)"
            )
        for path, shape in wanted.items():
            if shapes[path] != shape:
                raise UsageError(
                    f"checkpoint {step} does not fit this run's settings: {path} is {shapes[path]} there and "
                    f"{shape} here (another network or env size?)"
                )
        try:
            with _quiet_fd2() as settle:
                try:
                    return step, manager.restore(step, args=ocp.args.StandardRestore(target))
                except Exception:
                    settle()
                    raise
        except Exception as error:  # noqa: BLE001
            _set_aside(manager, step, error, say)
    return 0, target


def _drop_orbax_leftovers() -> None:
    """From now on, drop the reports of a failed restore's abandoned reads ("Exception ignored" for
    garbage-collected coroutines or callbacks onto orbax's closed event loop, and asyncio's logged
    "exception was never retrieved"); pass the rest on."""
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        text = f"{unraisable.object!r} {unraisable.exc_value!r}"
        if any(
            mark in text for mark in ("_read_array", "orbax", "Event loop is closed", "reading array index")
        ):
            return
        previous(unraisable)

    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_abandoned_read)


def _abandoned_read(record: logging.LogRecord) -> bool:
    """False (drop it) for asyncio's "exception was never retrieved" or "Task was destroyed but it is
    pending" report of a failed restore's abandoned read, logged whenever its future is
    garbage-collected; True for every other record."""
    text = record.getMessage() + (repr(record.exc_info[1]) if record.exc_info else "")
    marks = ("_read_array", "orbax", "OCDBT", "reading array index", "TensorStore")
    abandoned = ("never retrieved", "destroyed but it is pending")
    return not (any(kind in text for kind in abandoned) and any(mark in text for mark in marks))


@contextlib.contextmanager
def _quiet_fd2() -> Any:
    """Standard error (the file descriptor: C++ threads write there too) to /dev/null. A restore that
    fails leaves orbax's other reads in flight; they end in thousands of lines of "Event loop is
    closed" tracebacks. `settle()` waits for them, still silenced, so that only our note is seen."""
    import gc

    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    os.close(null)

    def settle() -> None:
        _drop_orbax_leftovers()
        for _ in range(5):
            time.sleep(0.1)
            gc.collect()

    try:
        yield settle
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def _stored_shapes(manager: Any, step: int) -> dict[str, tuple]:
    """Leaf path -> shape of a checkpoint's arrays, from its metadata (raises when that is unreadable)."""
    import orbax.checkpoint as ocp

    # orbax warns that the item folder has no step metadata of its own: it never does
    with _quiet_absl():
        metadata = ocp.StandardCheckpointer().metadata(Path(manager.directory) / str(step) / "default")
    return _shapes(getattr(metadata, "item_metadata", metadata))


def _shapes(tree: Any) -> dict[str, tuple]:
    """Leaf path ("params/dense_0/kernel") -> shape, for a state or a checkpoint's metadata alike."""
    import jax

    def name(entry: Any) -> str:
        return str(next(getattr(entry, a) for a in ("name", "key", "idx") if hasattr(entry, a)))

    leaves = jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))
    return {
        "/".join(name(e) for e in path): tuple(leaf.shape) for path, leaf in leaves if hasattr(leaf, "shape")
    }


@contextlib.contextmanager
def _quiet_absl() -> Any:
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _set_aside(manager: Any, step: int, error: Exception, say: Callable[[str], None]) -> None:
    directory = Path(manager.directory)
    aside = directory.parent / "orbax-damaged" / str(step)
    aside.parent.mkdir(exist_ok=True)
    shutil.rmtree(aside, ignore_errors=True)
    shutil.move(str(directory / str(step)), aside)
    manager.reload()
    reason = (str(error).strip().splitlines() or [type(error).__name__])[0][:160]
    say(f"note: checkpoint {step} is damaged ({reason}); moved it to {aside} and took the one before")


# ----- TensorBoard -----


class Board:
    """TensorBoard event files of a run: `tensorboard/member-K/` per agent (scalars per chunk or
    evaluation, and at the end its HParams entry: sweep values, seed and final metrics).
    `purge_step` (a resumed run) drops the events an interrupted run logged after its checkpoint."""

    def __init__(self, run_dir: Path, members: int, purge_step: int | None = None, enabled: bool = True):
        self.root, self.members, self.purge_step = run_dir / "tensorboard", members, purge_step
        self.writers: dict[int, Any] = {}
        self.enabled = enabled
        # a NaN loss is reported by the guard
        logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)

    def _writer(self, member: int) -> Any:
        if member not in self.writers:
            from tensorboardX import SummaryWriter

            # tensorboardX names event files by the second: a resume within the same second as its run
            # would overwrite the run's file. A nanosecond suffix keeps both, in the order written.
            logdir, suffix = str(self.root / f"member-{member}"), f".{time.time_ns()}"
            self.writers[member] = SummaryWriter(logdir, purge_step=self.purge_step, filename_suffix=suffix)
        return self.writers[member]

    def scalars(self, member: int, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        writer = self._writer(member)
        for name, value in values.items():
            writer.add_scalar(f"train/{name}", float(value), step)
        writer.flush()

    def hparams(self, member: int, hparams: dict[str, Any], metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        numbers = {f"hparam/{k}": float(v) for k, v in metrics.items() if isinstance(v, int | float)}
        self._writer(member).add_hparams(dict(hparams), numbers, name=".")
        self._writer(member).flush()

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()
        self.writers.clear()


def write_hparams(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    """One TensorBoard HParams entry per member of a finished run (its sweep values, seed, final metrics)."""
    board = Board(run_dir, len(rows))
    for row in rows:
        board.hparams(
            row["member"],
            {**row["config"], "seed": row["seed"]},
            {k: v for k, v in row.items() if k not in ("member", "config", "seed")},
        )
    board.close()
