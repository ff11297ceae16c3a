"""blimpjax: a vectorised outdoor-blimp simulator and RL environment in JAX.

Names are imported lazily, so `from blimpjax.policy import NumpyPolicy` works on a computer
without JAX (an onboard computer that runs an exported policy with numpy alone).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "BlimpParams": "blimpjax.params",
    "BlimpState": "blimpjax.dynamics",
    "rest_state": "blimpjax.dynamics",
    "step": "blimpjax.dynamics",
    "euler_angles": "blimpjax.dynamics",
    "mass_matrix": "blimpjax.dynamics",
    "BlimpEnv": "blimpjax.env",
    "EnvConfig": "blimpjax.config",
    "make_config": "blimpjax.config",
    "ned_to_enu": "blimpjax.frames",
    "enu_to_ned": "blimpjax.frames",
    "NumpyPolicy": "blimpjax.policy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'blimpjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
