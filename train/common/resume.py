"""What a resumed run continues with: its saved config.json, with the few flags that may change on
--resume (both trainers). Any other flag given with --resume is refused by name, so that a resumed run is the
run it continues.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from train.common.launch import PLACEMENT_FIELDS, UsageError
from train.common.rundir import flat_fields, read_config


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


def resumed_config(
    run_dir: Path,
    argv: Sequence[str],
    asked: Any,
    changeable: Sequence[str],
    aliases: dict[str, str],
    make_args: Callable[..., Any],
    older: dict[str, Any] | None = None,
) -> Any:
    """The Args a run continues with on `--resume run_dir` (both trainers): its config.json, with the
    `changeable` flags that the command line `argv` (parsed as `asked`) gives; `older` fills the flags
    that runs of an earlier version did not save. Placement flags (devices, hosts) are the command
    line's, never saved."""
    if not (run_dir / "config.json").exists():
        raise UsageError(f"--resume {run_dir}: no config.json there")
    saved = (older or {}) | read_config(run_dir)
    given = given_flags(argv, list(flat_fields(asked)), aliases) - {"resume", *PLACEMENT_FIELDS}
    return make_args(**resumed_flags(saved, flat_fields(asked), given, changeable))
