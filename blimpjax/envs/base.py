"""brax's `Env` and `State`, imported without brax's start-up noise.

brax's env registry imports `mujoco.mjx.warp`, which prints "Failed to import warp" and "Failed to
import mujoco_warp" when the optional warp package is absent. We use neither warp nor MJX, and
the lines read like an installation error, so exactly those are dropped; anything else brax
prints is passed on. Import brax's env classes from here (or from `blimpjax.envs.blimp`).
"""

from __future__ import annotations

import contextlib
import io


def _import_quietly() -> None:
    """`import brax.envs.base` with its two warp lines dropped from stdout."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import brax.envs.base  # noqa: F401
    for line in printed.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


_import_quietly()
from brax.envs.base import Env, State  # noqa: E402  (after the quiet import above)

__all__ = ["Env", "State"]
