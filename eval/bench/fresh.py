"""What the benchmarks that run each case in a fresh process share: the machine's name, and one case run as
`python -m MODULE --only CASE ...` whose last line of output is its JSON result."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

from train.common.launch import RunError


def machine() -> dict[str, str]:
    """The CPU's model name (Linux, or the platform's word for it) and the Python version."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    cpu = f"{names[0]}, {len(names)} logical CPUs" if names else platform.processor() or platform.machine()
    return {"cpu": cpu, "python": platform.python_version()}


def run_case(module: str, case: str, flags: list[str], env: dict[str, str]) -> dict:
    """`python -m module --only case *flags` in a fresh process with environment `env`: the JSON object
    its last line of output holds; a failure is a RunError with its last line of errors."""
    command = [sys.executable, "-m", module, "--only", case, *flags]
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        last = done.stderr.strip().splitlines()[-1:] or ["failed"]
        raise RunError(f"{case}: {last[0]}")
    return json.loads(done.stdout.strip().splitlines()[-1])
