"""The onboard loop's measurement checks, with numpy alone (`blimpjax.onboard.loop.OnboardController`).

Two kinds of bad input, told apart here:
- a programming error (a measurement of the wrong shape or type: `ValueError`, naming the argument and the
  shape it must have, at the first call);
- a fault (a value the sensors can give but the controller must not fly: NaN or inf, a quaternion far from
  unit norm, a position or speed beyond what the blimp can reach, a command outside its range): a short
  reason naming the measurement, which the controller answers with its failsafe (`Failsafe`).

The bounds are `Failsafe`'s fields; docs/onboard.md states them with
the physics behind each.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Failsafe:
    """What the onboard controller does with bad measurements, and the bounds that make one bad.

    A fault holds the last good command for `hold_s`, then flies the safe command (motors idle, fins
    neutral) until the measurements are good again. A missing position or velocity (None: a GPS without a
    fix) is dead-reckoned from the last good one for `dead_reckoning_s` before it becomes a fault.
    """

    hold_s: float = 2.0
    """After a fault, the last good command is held this long (s), then the safe command."""
    dead_reckoning_s: float = 5.0
    """A missing position / velocity: the last good one, moved with the velocity, for this long (s)."""
    max_target_distance_m: float = 2000.0
    """A position (or target) farther than this from the target (from the blimp) is a fault: 250 s at the
    full preset's top airspeed (12 m/s) plus a 5 m/s wind."""
    max_speed_mps: float = 30.0
    """A ground speed above this is a fault: twice the top airspeed plus the strongest wind studied."""
    quaternion_tolerance: float = 0.1
    """A quaternion whose norm is within 1 +- this is renormalised; beyond it, a fault."""
    command_tolerance: float = 1e-4
    """The command held so far may exceed its range by this (rounding) before it is a fault."""
    frozen_s: float | None = None
    """A quaternion bit-identical for this long (s) is a frozen IMU, a fault (None: not checked; a real IMU's
    noise changes every sample, a test's hand-made constant does not)."""

    def __post_init__(self) -> None:
        for name in ("hold_s", "dead_reckoning_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"Failsafe.{name} must be finite and >= 0 s, got {value!r}")
        for name in ("max_target_distance_m", "max_speed_mps", "quaternion_tolerance", "command_tolerance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"Failsafe.{name} must be finite and > 0, got {value!r}")
        if self.frozen_s is not None and not (math.isfinite(self.frozen_s) and self.frozen_s > 0.0):
            raise ValueError(f"Failsafe.frozen_s must be None or > 0 s, got {self.frozen_s!r}")


def measurement(name: str, value: Any, sizes: tuple[int, ...], missing: bool = False) -> np.ndarray | None:
    """`value` as a float64 vector of one of `sizes` values (None where `missing` allows it). A wrong shape
    or type is a ValueError naming `name`; the values themselves are not judged here (`finite`)."""
    if value is None:
        if missing:
            return None
        raise ValueError(f"{name} is None; it must be {_shape_words(sizes)}")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"{name} must be {_shape_words(sizes)} of numbers, got {type(value).__name__}"
        ) from error
    if array.shape not in [(n,) for n in sizes]:
        raise ValueError(f"{name} must be {_shape_words(sizes)}, got shape {array.shape}")
    return array


def _shape_words(sizes: tuple[int, ...]) -> str:
    return " or ".join(f"shape ({n},)" for n in sizes)


def finite(name: str, array: np.ndarray) -> str | None:
    """A fault reason if any value is NaN or inf."""
    if np.all(np.isfinite(array)):
        return None
    bad = "NaN" if np.any(np.isnan(array)) else "inf"
    return f"{name} holds {bad}"


def attitude(name: str, array: np.ndarray, tolerance: float) -> tuple[np.ndarray | None, str | None]:
    """A quaternion renormalised within `tolerance` of unit norm, or Euler angles as given; else a fault."""
    reason = finite(name, array)
    if reason:
        return None, reason
    if array.shape == (4,):
        norm = float(np.linalg.norm(array))
        if abs(norm - 1.0) > tolerance:
            return None, f"{name} not of unit norm (norm {norm:.3g}, tolerance {tolerance:g})"
        return array / norm, None
    return array, None


def within(name: str, value: float, bound: float, unit: str, what: str) -> str | None:
    """A fault reason if `value` exceeds `bound`: the measurement, what is wrong, the numbers in brackets."""
    if value > bound:
        return f"{name} {what} ({value:.3g} {unit} > {bound:g} {unit})"
    return None
