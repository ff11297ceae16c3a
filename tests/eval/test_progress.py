"""`eval.progress`: the bar of the evaluation's long loops is drawn on stderr only when stderr is a
terminal, and stdout receives the same text with or without it (tests and scripts parse stdout)."""

from __future__ import annotations

import io
import sys

import pytest

from eval.progress import progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _loop() -> None:
    for i in progress(range(3), "flights"):
        print(f"flight {i}: done", flush=True)
        print("half a line", end="")
        print(", the rest")


EXPECTED = "".join(f"flight {i}: done\nhalf a line, the rest\n" for i in range(3))


def test_off_a_terminal_there_is_no_bar_and_stdout_is_untouched(capsys):
    captured_stdout = sys.stdout
    seen = [sys.stdout is captured_stdout for _ in progress(range(3), "flights")]
    assert seen == [True, True, True]  # not even wrapped while the loop runs
    _loop()
    out, err = capsys.readouterr()
    assert (out, err) == (EXPECTED, "")


def test_on_a_terminal_the_bar_goes_to_stderr_and_stdout_gets_the_same_text(monkeypatch):
    out, err = io.StringIO(), _Terminal()
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(sys, "stderr", err)
    _loop()
    assert sys.stdout is out  # given back after the loop
    assert out.getvalue() == EXPECTED
    assert "flights" in err.getvalue() and "/3" in err.getvalue()


@pytest.mark.slow  # two eval.score.success flights: 30 s; the bar's own tests above are instant
def test_eval_success_prints_the_same_with_or_without_the_bar(capsys, monkeypatch):
    """A real loop (`eval.score.success` over its policies): no bar when stderr is captured, a bar when it
    is a terminal, and the same stdout both times."""
    from eval.score import success

    flags = ["pid", "--episodes", "2", "--episode-steps", "1"]
    assert success.main(flags) == 0
    plain, err = capsys.readouterr()
    assert "policies" not in err and plain.startswith("pid: success")
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert success.main(flags) == 0
    assert capsys.readouterr().out == plain
    assert "policies" in terminal.getvalue()
