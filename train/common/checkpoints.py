"""Orbax checkpoints of a run's whole training state (`RUN_DIR/orbax/`), and the restore of the newest
intact one: a damaged checkpoint is set aside with a one-line note, one that does not fit the run is a
UsageError naming the first array that differs.

A failed orbax restore leaves reads in flight that end in thousands of lines of tracebacks on
standard error, from Python and from C++ threads; the restore silences file descriptor 2 while it
runs and drops those late reports (`_quiet_fd2`, `_drop_orbax_leftovers`), so that only our note is seen.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from train.common.launch import UsageError


def manager(run_dir: Path) -> Any:
    """The run's orbax CheckpointManager (`RUN_DIR/orbax/`, the two newest kept)."""
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(run_dir / "orbax", options=ocp.CheckpointManagerOptions(max_to_keep=2))


def save(manager_: Any, step: int, state: Any) -> None:
    import orbax.checkpoint as ocp

    manager_.save(step, args=ocp.args.StandardSave(state))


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
    set_aside(directory / str(step), directory.parent / "orbax-damaged", step, error, say)
    manager.reload()


def set_aside(path: Path, damaged_dir: Path, step: int, error: Exception, say: Callable[[str], None]) -> None:
    """Move the damaged checkpoint `path` into `damaged_dir` (replacing an earlier one of its name) and
    say so in one line, with the first line of `error`."""
    aside = damaged_dir / path.name
    damaged_dir.mkdir(exist_ok=True)
    shutil.rmtree(aside, ignore_errors=True)
    shutil.move(str(path), aside)
    reason = (str(error).strip().splitlines() or [type(error).__name__])[0][:160]
    say(f"note: checkpoint {step} is damaged ({reason}); moved it to {aside} and took the one before")
