"""Every `python -m` command of the README and the guide pages in docs/ names a module that runs: each
answers `--help` with its usage and exit status 0. (docs/history.md keeps the commands of their day.)"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", ROOT / "checkpoints" / "README.md"] + sorted(
    p for p in (ROOT / "docs").glob("*.md") if p.name != "history.md"
)
OURS = ("blimpjax", "train", "eval")
COMMAND = re.compile(r"python3? -m ([A-Za-z_](?:[\w.]*\w)?)")


def documented_modules() -> dict[str, list[str]]:
    """Our modules that a page runs with `python -m`, each with the pages that name it."""
    found: dict[str, list[str]] = {}
    for page in PAGES:
        for module in COMMAND.findall(page.read_text()):
            if module.split(".")[0] in OURS:
                found.setdefault(module, [])
                if page.name not in found[module]:
                    found[module].append(page.name)
    return found


DOCUMENTED = documented_modules()

# One interpreter runs every module's --help in turn (runpy, as `python -m` does): a module that
# cannot be found, fails to import or answers --help with another status shows up by name.
_HELP = textwrap.dedent(
    """
    import contextlib, io, json, runpy, sys

    out = {}
    for module in sys.argv[1:]:
        text = io.StringIO()
        sys.argv = [module, "--help"]
        try:
            with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
                runpy.run_module(module, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as done:
            code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
        except BaseException as error:
            code, text = 1, io.StringIO(f"{type(error).__name__}: {error}")
        out[module] = [code, text.getvalue()[:600]]
    print(json.dumps(out))
    """
)


def test_the_pages_name_the_main_commands():
    main = {"train.qrdqn", "train.ppo", "eval.score.success", "eval.score.tasks", "eval.bench"}
    assert main <= set(DOCUMENTED)


@pytest.fixture(scope="module")
def helps():
    modules = sorted(DOCUMENTED)
    done = subprocess.run(
        [sys.executable, "-c", _HELP, *modules], capture_output=True, text=True, timeout=600, cwd=ROOT
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", sorted(DOCUMENTED))
def test_every_documented_command_answers_help(helps, module):
    code, text = helps[module]
    where = ", ".join(DOCUMENTED[module])
    assert code == 0, f"python -m {module} --help (named in {where}) exits {code}: {text}"
    assert "usage" in text.lower(), f"python -m {module} --help (named in {where}) prints no usage: {text}"
