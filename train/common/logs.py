"""What a run logs as it trains: metrics.csv (one row per chunk and member, or per evaluation) and
TensorBoard (`RUN_DIR/tensorboard/member-K/`: the same scalars, and each member's HParams at the end).

`TRAINING_COLUMNS` are the per-chunk columns of train.qrdqn's log after its position columns, with
their CSV formats; the CSV header and the TensorBoard scalars are both made from it.
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path
from typing import Any

from blimpjax.onboard.files import atomic_write

# Where a row is: the sweep member, its grid point, its seed, the chunk, env steps and wall time.
POSITION_COLUMNS = ("member", "config", "seed", "chunk", "env_steps", "wall_s", "steps_per_s")
# The chunk's training statistics (the agent's own episodes that ended in it), and their CSV formats.
TRAINING_COLUMNS = {
    "episodes": "d",
    "success_rate": ".4f",
    "held_rate": ".4f",
    "return_mean": ".3f",
    "crashes": "d",
    "loss": ".5f",
    "epsilon": ".3f",
}
# The greedy evaluation of --num-evals (empty on the chunks without one), and the seconds spent in those
# evaluations so far: `wall_s - eval_s` is the training's own time.
GREEDY_COLUMNS = {"greedy_success_rate": ".4f", "greedy_held_rate": ".4f", "eval_s": ".1f"}
CSV_HEADER = ",".join((*POSITION_COLUMNS, *TRAINING_COLUMNS, *GREEDY_COLUMNS))
# The greedy success rates whose first crossing results.json records (`first_reached`).
SUCCESS_THRESHOLDS = (0.5, 0.8, 0.9)


def csv_cells(values: dict[str, Any]) -> list[str]:
    """One member's `TRAINING_COLUMNS` values as metrics.csv cells, in the header's order."""
    return [
        format(int(values[name]) if fmt == "d" else values[name], fmt)
        for name, fmt in TRAINING_COLUMNS.items()
    ]


def greedy_cells(greedy: dict[str, Any] | None, eval_s: float) -> list[str]:
    """The `GREEDY_COLUMNS` cells of one member's row: its greedy evaluation, or empty cells without one."""
    rates = ("", "") if greedy is None else (f"{greedy['success_rate']:.4f}", f"{greedy['held_rate']:.4f}")
    return [*rates, f"{eval_s:.1f}"]


def read_rows(run_dir: Path) -> list[dict[str, str]]:
    """A run's metrics.csv rows, as dicts of their cells."""
    with (Path(run_dir) / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def first_reached(
    rows: list[dict[str, str]], column: str, thresholds: tuple[float, ...] = SUCCESS_THRESHOLDS
) -> dict[str, dict[str, float] | None]:
    """Where a metrics.csv curve (one member's rows, in order) first reached each threshold: per threshold
    ("0.9") its env steps, its `wall_s` and, where the log has `eval_s`, the training's own seconds
    (`wall_s - eval_s`); None where the curve never got there."""
    out: dict[str, dict[str, float] | None] = {}
    for threshold in thresholds:
        out[f"{threshold:g}"] = None
        for row in rows:
            if row.get(column) not in (None, "") and float(row[column]) >= threshold:
                wall = float(row["wall_s"])
                hit = {"env_steps": int(row["env_steps"]), "wall_s": wall}
                if row.get("eval_s") not in (None, ""):
                    hit["training_s"] = round(wall - float(row["eval_s"]), 1)
                out[f"{threshold:g}"] = hit
                break
    return out


class MetricsLog:
    """metrics.csv: a header, then rows; on resume, the rows after the restored chunk are dropped."""

    def __init__(self, path: Path, header: str, chunk_column: int | None = None, resume_from: int = 0):
        self.path = path
        if resume_from > 0 and path.exists() and chunk_column is not None:
            head, *rows = path.read_text().splitlines(keepends=True)
            if header.startswith(head.rstrip("\n") + ","):  # a run from before the newer columns
                head = header.rstrip("\n") + "\n"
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


class Board:
    """TensorBoard event files of a run: `tensorboard/member-K/` per agent (scalars per chunk or
    evaluation, and at the end its HParams entry: sweep values, seed and final metrics).
    `purge_step` (a resumed run) drops the events an interrupted run logged after its checkpoint."""

    def __init__(self, run_dir: Path, purge_step: int | None = None, enabled: bool = True):
        self.root, self.purge_step = run_dir / "tensorboard", purge_step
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

    def scalars(self, member: int, step: int, values: dict[str, float], group: str = "train") -> None:
        if not self.enabled:
            return
        writer = self._writer(member)
        for name, value in values.items():
            writer.add_scalar(f"{group}/{name}", float(value), step)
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
    board = Board(run_dir)
    for row in rows:
        board.hparams(
            row["member"],
            {**row["config"], "seed": row["seed"]},
            {k: v for k, v in row.items() if k not in ("member", "config", "seed")},
        )
    board.close()
