"""The progress bar of the evaluation's long host-side loops (policies, controllers, benchmark sizes).

The bar goes to stderr, and only when stderr is a terminal (tqdm's `disable=None`): piped, redirected
or captured (as in the tests), nothing is drawn and stdout is not touched. While the bar is drawn,
what the loop prints reaches stdout a whole line at a time, the bar cleared before and drawn again
after it, so that no line lands inside the bar on a terminal: stdout receives the same text either way.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TextIO, TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(items: Iterable[T], description: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """`items`, one at a time, behind a bar "description: k/total" on stderr when it is a terminal
    (`total` defaults to len(items))."""
    bar = tqdm(items, desc=description, total=total, unit=unit, file=sys.stderr, disable=None, leave=False)
    if bar.disable:
        yield from items
        return
    lines = LinesAboveTheBar(sys.stdout, bar)
    try:
        with contextlib.redirect_stdout(lines):
            yield from bar
    finally:
        bar.close()
        lines.finish()


class LinesAboveTheBar:
    """stdout while `bar` is drawn: each whole line written with the bar cleared, then the bar drawn again."""

    def __init__(self, out: TextIO, bar: tqdm) -> None:
        self.out, self.bar, self.pending = out, bar, ""

    def write(self, text: str) -> int:
        done, newline, self.pending = (self.pending + text).rpartition("\n")
        if newline:
            with self.bar.get_lock():
                self.bar.clear(nolock=True)
                self.out.write(done + newline)
                self.out.flush()
                self.bar.refresh(nolock=True)
        return len(text)

    def finish(self) -> None:
        """Write the rest of an unfinished line (the bar is gone by then)."""
        if self.pending:
            self.out.write(self.pending)
            self.pending = ""

    def __getattr__(self, name: str) -> Any:  # flush, encoding, isatty, fileno: stdout's own
        return getattr(self.out, name)
