"""Process start-up for the trainers, before any device is touched: flag checks, the CPU device
count, jax.distributed and the devices to train on. One `UsageError` for every bad command-line
value: the entry points print it as one `error:` line and exit with status 2.

JAX creates its backends at the first operation, not at import, so importing jax and the library
at the top of a module is fine; `force_host_devices` must only run before that first operation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import jax

T = TypeVar("T")


class UsageError(ValueError):
    """A bad command-line value: printed as one line, exit status 2."""


class RunError(RuntimeError):
    """A run that cannot go on (it diverged, or its checkpoints are unusable): one line, exit status 1."""


def parse(cls: type[T], argv: Sequence[str] | None) -> T:
    """`tyro.cli(cls, args=argv)`, with tyro's multi-line error box turned into one UsageError line
    (--help still prints the whole help and exits 0)."""
    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv)
    except SystemExit as exit_:
        if exit_.code in (0, None):
            sys.stderr.write(err.getvalue())
            raise
        raise UsageError(_first_section(err.getvalue()) + " (see --help)") from None


def _first_section(text: str) -> str:
    """The message of a tyro error box: its first section below the title, and the first flag it
    suggests ("Perhaps you meant")."""
    lines = [line.strip(" \t│╭╮╰╯") for line in text.splitlines()]
    rules = [i for i, line in enumerate(lines) if line and set(line) <= set("-─")] + [len(lines)]
    start = rules[0] + 1 if rules[0] == 1 else 1  # a title line, then either a rule or the message
    end = next(i for i in rules if i >= start)
    message = " ".join(line for line in lines[start:end] if line) or "invalid command line"
    if "Perhaps you meant:" in lines:
        suggestion = lines[lines.index("Perhaps you meant:") + 1].split()
        message += f"; perhaps you meant {suggestion[0]}" if suggestion else ""
    return message


def check_flags(args: Any, names: Iterable[str], ok: Callable[[Any], bool], requirement: str) -> None:
    """A UsageError "--flag-name must be <requirement>, got <value>" for the first flag `ok` rejects."""
    for name in names:
        if not ok(getattr(args, name)):
            raise UsageError(f"--{name.replace('_', '-')} must be {requirement}, got {getattr(args, name)}")


@dataclasses.dataclass
class Placement:
    """Devices and hosts (not saved with the run: a resumed run may use other devices)."""

    devices: int = 0
    """Devices per process to shard envs, replay buffer and batch over (0: all JAX sees; on CPU >1 makes host
    devices)."""
    coordinator_address: str | None = None
    """Multi-host: HOST:PORT of process 0 (default: $JAX_COORDINATOR_ADDRESS); starts jax.distributed."""
    num_processes: int | None = None
    """Multi-host: number of processes (default: $JAX_NUM_PROCESSES, or detected on SLURM / Open MPI)."""
    process_id: int | None = None
    """Multi-host: this process's index (default: $JAX_PROCESS_ID, or detected on SLURM / Open MPI)."""
    distributed: bool = False
    """Start jax.distributed even without the flags above (cluster auto-detection: SLURM, Open MPI, TPU)."""


PLACEMENT_FIELDS = tuple(f.name for f in dataclasses.fields(Placement))


def start(placement: Placement) -> None:
    """Before anything touches a device: --devices N > 1 host devices on CPU, and jax.distributed if asked.

    On CPU the default is one device: XLA then runs the small matrix products of the gradient
    steps on every core, which at the default replay ratio beats sharding (docs/performance.md).
    """
    force_host_devices(placement.devices)
    p = placement
    start_distributed(p.coordinator_address, p.num_processes, p.process_id, p.distributed)


def force_host_devices(count: int) -> None:
    """Ask XLA for `count` (> 1) host CPU devices; only before JAX's first operation, and not over
    a count the caller's XLA_FLAGS already set."""
    if count <= 1 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", count)
    # backends already up (a caller in the same process ran JAX first): keep theirs
    except RuntimeError:
        pass


def start_distributed(
    coordinator: str | None, num_processes: int | None, process_id: int | None, force: bool
) -> None:
    """jax.distributed.initialize when a coordinator is given (flag or $JAX_COORDINATOR_ADDRESS) or
    `force`."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if coordinator is None and not force:
        return
    num_processes = num_processes if num_processes is not None else int_env("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else int_env("JAX_PROCESS_ID")
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )
    except (ValueError, RuntimeError) as error:
        raise UsageError(f"jax.distributed.initialize failed: {str(error).splitlines()[0]}") from error


def select_devices(count: int, divisible: dict[str, int]) -> list:
    """`count` devices of each process's own (all of them for 0); every value of `divisible`
    (flag name -> value) must divide by the number of devices."""
    devices = []
    for process in range(jax.process_count()):
        local = jax.local_devices(process_index=process)
        if count > len(local):
            hint = "on CPU, `--devices N` makes N host devices when it is given at start-up"
            raise UsageError(
                f"--devices {count}: process {process} has only {len(local)} {local[0].platform} "
                f"device(s) ({hint})"
            )
        devices += local[: count or None]
    for name, value in divisible.items():
        if value % len(devices):
            raise UsageError(f"--{name} {value} must divide by the number of devices, {len(devices)}")
    return devices


def int_env(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError as error:
        raise UsageError(f"${name} must be an integer, got {value!r}") from error


def run_cli(body: Callable[[], Any]) -> int:
    """Run an entry point's body; a UsageError becomes one `error:` line and exit status 2, a
    RunError one `error:` line and exit status 1."""
    try:
        body()
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except RunError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0
