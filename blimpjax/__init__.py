"""blimpjax: a vectorised outdoor-blimp simulator and RL environment in JAX.

Names are imported lazily, so `from blimpjax.onboard.policy import NumpyPolicy` works on a computer
without JAX (an onboard computer that runs an exported policy with numpy alone).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
from typing import Any


def _prefer_xla_cpu_fusions() -> None:
    """Keep XLA's own CPU fusions instead of handing them to YNNPACK (jaxlib >= 0.10's default).

    On this project's programs, many small per-blimp vectors and the batch-256 MLP, YNNPACK's
    fusions made the physics 1.3x and QR-DQN training 4x slower on the 2-core CPU
    (docs/performance.md). XLA reads XLA_FLAGS when its first backend starts, so this works when
    blimpjax is imported before JAX runs anything; an XLA_FLAGS that names the flag wins.
    """
    flag = "--xla_cpu_experimental_ynn_fusion_type"
    flags = os.environ.get("XLA_FLAGS", "")
    if flag in flags:
        return
    try:
        major, minor = (int(part) for part in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return  # no jaxlib (numpy-only onboard use) or an unknown version: XLA may not know the flag
    if (major, minor) >= (0, 10):
        os.environ["XLA_FLAGS"] = f"{flags} {flag}=".strip()


_prefer_xla_cpu_fusions()

_EXPORTS = {
    "BlimpParams": "blimpjax.physics.params",
    "BlimpState": "blimpjax.physics.dynamics",
    "rest_state": "blimpjax.physics.dynamics",
    "step": "blimpjax.physics.dynamics",
    "euler_angles": "blimpjax.physics.dynamics",
    "mass_matrix": "blimpjax.physics.dynamics",
    "BlimpEnv": "blimpjax.envs.blimp",
    "EnvConfig": "blimpjax.envs.config",
    "make_config": "blimpjax.envs.config",
    "ned_to_enu": "blimpjax.physics.frames",
    "enu_to_ned": "blimpjax.physics.frames",
    "NumpyPolicy": "blimpjax.onboard.policy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'blimpjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
