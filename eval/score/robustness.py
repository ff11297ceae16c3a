"""The paper's robustness study (its Table I and wind figure) for any controllers.

    python -m eval.score.robustness --controller pid checkpoints/main-qrdqn/policy.npz \
        --out results/robustness

The square task with one condition changed at a time: buoyancy 100..80 %, trim mass
-250..+250 g, a constant wind of 2 and 4 m/s. Every cell of one controller flies in one
vectorised run (one compiled program), all with the same noise seed. A cell is NA when the
three laps are not done within the time limit (`--time-limit`, 2400 s by default: 800 s per
square). Writes DIR/robustness.md (the paper's agent beside ours), .csv, .json and the figures
DIR/robustness.png and DIR/wind-<controller>.png.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Literal

from blimpjax.onboard.files import atomic_write
from eval.progress import progress
from eval.score.tasks import (
    SQUARE,
    Condition,
    PlannerFlags,
    check_condition,
    cli_main,
    fly_task,
    make_controllers,
    planner_settings,
    task_metrics,
)
from train.common.launch import UsageError
from train.common.rundir import writable_dir

# Paper, Table I (a, b) and the wind study: average time per square in s; None = NA; True = completed,
# no time given (the 2 m/s run was one lap only).
PAPER_AGENT = {
    ("buoyancy", 1.0): 238,
    ("buoyancy", 0.95): 545,
    ("buoyancy", 0.9): None,
    ("buoyancy", 0.85): None,
    ("buoyancy", 0.8): None,
    ("trim_mass_g", 0.0): 238,
    ("trim_mass_g", -100.0): 237,
    ("trim_mass_g", -250.0): None,
    ("trim_mass_g", 100.0): 328,
    ("trim_mass_g", 250.0): None,
    ("wind_mps", 0.0): 238,
    ("wind_mps", 2.0): True,
    ("wind_mps", 4.0): None,
}
DEFAULT_WIND_FROM_DEG = 90.0  # from the east: the square's second leg (to the west) flies into it
UNITS = {"buoyancy": "buoyancy", "trim_mass_g": "trim mass (g)", "wind_mps": "wind (m/s)"}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One condition of the grid: which quantity changed, its value, and the flight condition."""

    condition: str  # "buoyancy", "trim_mass_g" or "wind_mps"
    value: float
    flight: Condition
    wind_from_deg: float | None = None


def wind_enu(speed_mps: float, from_deg: float) -> tuple[float, float, float]:
    """A horizontal wind blowing *from* the compass direction `from_deg` (0 = from the north), ENU m/s."""
    to = math.radians(from_deg + 180.0)
    return (speed_mps * math.sin(to), speed_mps * math.cos(to), 0.0)


def grid(
    buoyancy: tuple[float, ...],
    trim_mass_g: tuple[float, ...],
    wind_mps: tuple[float, ...],
    wind_from_deg: tuple[float, ...],
) -> tuple[list[Cell], list[tuple[str, float, int, float | None]]]:
    """The distinct flights (nominal once) and, per table row (condition, value, wind from), the flight it
    reads."""
    cells = [Cell("nominal", 0.0, Condition())]
    rows: list[tuple[str, float, int, float | None]] = []
    for b in buoyancy:
        rows.append(("buoyancy", b, 0 if b == 1.0 else len(cells), None))
        if b != 1.0:
            cells.append(Cell("buoyancy", b, Condition(buoyancy=b)))
    for m in trim_mass_g:
        rows.append(("trim_mass_g", m, 0 if m == 0.0 else len(cells), None))
        if m != 0.0:
            cells.append(Cell("trim_mass_g", m, Condition(trim_mass_kg=m / 1000.0)))
    for direction in wind_from_deg:
        for w in wind_mps:
            if w == 0.0 and direction != wind_from_deg[0]:
                continue  # calm air has no direction: one row
            rows.append(("wind_mps", w, 0 if w == 0.0 else len(cells), direction))
            if w != 0.0:
                cells.append(Cell("wind_mps", w, Condition(wind_enu_mps=wind_enu(w, direction)), direction))
    return cells, rows


def table_rows(
    controller: str, metrics: list[dict], rows: list[tuple[str, float, int, float | None]]
) -> list[dict]:
    """robustness.json rows: {controller, condition, value, completed, time_per_square_s (None = NA)}."""
    out = []
    for condition, value, cell, direction in rows:
        m = metrics[cell]
        row = {
            "controller": controller,
            "condition": condition,
            "value": value,
            "completed": bool(m["completed"]),
            "time_per_square_s": m["time_per_square_s"] if m["completed"] else None,
            "registrations": m["registrations"],
        }
        if direction is not None:
            row["wind_from_deg"] = direction
        out.append(row)
    return out


def format_cell(completed: bool, time_per_square_s: float | None) -> str:
    """A table cell: the time per square, or NA when the three laps were not done in the time limit."""
    if not completed or time_per_square_s is None:
        return "NA"
    return f"{time_per_square_s:.0f}"


def _paper_cell(condition: str, value: float, direction: float | None) -> str:
    paper = PAPER_AGENT.get((condition, float(value)), "-")
    if direction not in (None, DEFAULT_WIND_FROM_DEG) and value != 0.0:
        return "-"  # the paper flew one wind direction only
    if paper is True:
        return "done"
    return "NA" if paper is None else str(paper)


def markdown(rows: list[dict], time_limit_s: float) -> str:
    """The paper's table layout, one column per controller, the paper's agent first."""
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    keys = list(dict.fromkeys((r["condition"], r["value"], r.get("wind_from_deg")) for r in rows))
    lookup = {(r["controller"], r["condition"], r["value"], r.get("wind_from_deg")): r for r in rows}
    lines = [
        f"Average time per square (s), 3 laps; NA = 3 laps not done within {time_limit_s:.0f} s.",
        "",
        "| condition | paper's agent | " + " | ".join(controllers) + " |",
        "|---|---:|" + "---:|" * len(controllers),
    ]
    for condition, value, direction in keys:
        label = f"{UNITS[condition]} {value:g}" + (
            f" from {direction:g} deg" if direction is not None and value else ""
        )
        found = [lookup[(c, condition, value, direction)] for c in controllers]
        cells = [format_cell(r["completed"], r["time_per_square_s"]) for r in found]
        lines.append(f"| {label} | {_paper_cell(condition, value, direction)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path) -> None:
    fields = [
        "controller",
        "condition",
        "value",
        "wind_from_deg",
        "completed",
        "time_per_square_s",
        "registrations",
    ]
    with atomic_write(path) as f:  # whole or not at all, like the table and the JSON
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {k: ("NA" if k == "time_per_square_s" and row[k] is None else row.get(k, "")) for k in fields}
            )


@dataclasses.dataclass
class Args(PlannerFlags):
    """Fly the paper's robustness grid (square task, one condition changed at a time) for each controller."""

    controller: tuple[str, ...] = ("pid",)
    """pid / pid-full (the PID on the paper / full preset), teacher (the trainer's PID teacher),
    teacher-pid / teacher-pid-full, planner / planner-full (the privileged planner), or a path to a
    policy.npz (see eval.score.tasks); each one flies every cell."""
    out: Path = Path("results/robustness")
    """Directory for robustness.md, .csv, .json and the figures."""
    buoyancy: tuple[float, ...] = (1.0, 0.95, 0.9, 0.85, 0.8)
    """Buoyancy fractions (paper Table Ia)."""
    trim_mass_g: tuple[float, ...] = (0.0, -100.0, -250.0, 100.0, 250.0)
    """Trim masses in g at the front of the gondola, + = nose heavy (paper Table Ib)."""
    wind: tuple[float, ...] = (0.0, 2.0, 4.0)
    """Constant wind speeds in m/s (the paper's wind study)."""
    wind_from: tuple[float, ...] = (DEFAULT_WIND_FROM_DEG,)
    """Compass directions the wind blows from, deg (0 = north, 90 = east); several: every speed from each."""
    time_limit: float = SQUARE.duration_s
    """Seconds allowed for the 3 laps; a cell that needs longer is NA."""
    seed: int = 0
    """Noise seed, the same for every cell."""
    noise: bool = True
    """Observation and actuator noise, the task's 5 % for every controller (train.qrdqn trains at 0.02
    on the observations); --no-noise for noise-free runs."""
    obs_noise: float | None = None
    """Observation noise std in scaled units in place of the task's 0.05
    (docs/environment.md#noise-settings)."""
    backend: Literal["jax", "numpy"] = "jax"
    """Run policies in JAX or through blimpjax.NumpyPolicy."""
    plots: bool = True
    """Write the figures."""


def run(args: Args) -> list[dict]:
    if not 60.0 <= args.time_limit <= 36000.0:
        raise UsageError(f"--time-limit must be in [60, 36000] s, got {args.time_limit}")
    cells, row_index = grid(args.buoyancy, args.trim_mass_g, args.wind, args.wind_from)
    for cell in cells:
        check_condition(cell.flight)
    controllers = make_controllers(
        args.controller, args.noise, args.backend, args.obs_noise, planner_settings(args)
    )
    writable_dir(args.out, "--out")  # before the flights, not after them
    rows, runs = [], {}
    for controller in progress(controllers, "controllers"):
        print(
            f"{controller.name}: {len(cells)} cells x {args.time_limit:.0f} s in one vectorised run ...",
            flush=True,
        )
        flights = fly_task(
            controller, SQUARE, [c.flight for c in cells], seed=args.seed, duration_s=args.time_limit
        )
        metrics = [task_metrics(SQUARE, f) for f in flights]
        rows += table_rows(controller.name, metrics, row_index)
        runs[controller.name] = (cells, flights)
    table = markdown(rows, args.time_limit)
    print(table)
    with atomic_write(args.out / "robustness.md") as f:
        f.write(table)
    with atomic_write(args.out / "robustness.json") as f:
        f.write(json.dumps(rows, indent=2) + "\n")
    write_csv(rows, args.out / "robustness.csv")
    written = ["robustness.md", "robustness.json", "robustness.csv"]
    if args.plots:
        from eval.view import figures

        figures.robustness_chart(rows, args.out / "robustness.png", args.time_limit, PAPER_AGENT, UNITS)
        written.append("robustness.png")
        for name, (cells_, flights) in runs.items():
            first_direction = (None, args.wind_from[0])
            winds = [
                (c.value, f)
                for c, f in zip(cells_, flights, strict=True)
                if c.condition in ("nominal", "wind_mps") and c.wind_from_deg in first_direction
            ]
            figures.wind_figure(name, winds, args.out / f"wind-{name}.png", SQUARE, args.wind_from[0])
            written.append(f"wind-{name}.png")
    print(f"wrote {', '.join(str(args.out / w) for w in written)}")
    return rows


def main(argv: list[str] | None = None) -> int:
    return cli_main(Args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
