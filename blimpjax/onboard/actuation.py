"""How an action becomes actuator commands, with numpy alone: the actuator order, the discrete actions'
channels, the presets' command ranges, `Actuation` (the `EnvConfig` fields a policy file records), that
record's reader and writer, and `ActuatorModel` (the simulator's actuator lag, to estimate positions).
`blimpjax.onboard.loop` and `blimpjax.onboard.numpy_pid` build on it; tests/onboard/test_onboard.py proves
it equal to the env's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

Vector = Sequence[float] | np.ndarray  # a 3-vector, a quaternion or 8 commands, as a list or an array

# Actuator order of blimpjax.physics.dynamics: main motors, tail motor, thrust-vectoring servo, four fins.
M0, M1, M2, SERVO, F0, F1, F2, F3 = range(8)
NUM_ACTUATORS = 8


# A channel moves these actuators together by one increment (env.action_table's rows).
_CHANNELS: dict[str, tuple[tuple[int, ...], str]] = {
    "THRUST": ((M0, M1), "thrust_increment"),
    "NOSE_UP": ((F0, F1), "fin_increment"),
    "NOSE_LEFT": ((M2, F2, F3), "fin_increment"),
    "SERVO": ((SERVO,), "servo_increment"),
}
# Each discrete action of env.ACTION_NAMES as (channel, sign); IDLE moves nothing.
_DISCRETE: dict[str, tuple[str, float] | None] = {
    "IDLE": None,
    "THRUST+": ("THRUST", 1.0),
    "THRUST-": ("THRUST", -1.0),
    "NOSE_UP": ("NOSE_UP", 1.0),
    "NOSE_DOWN": ("NOSE_UP", -1.0),
    "NOSE_LEFT": ("NOSE_LEFT", 1.0),
    "NOSE_RIGHT": ("NOSE_LEFT", -1.0),
    "SERVO+": ("SERVO", 1.0),
    "SERVO-": ("SERVO", -1.0),
}
ACTION_NAMES = tuple(_DISCRETE)  # env.ACTION_NAMES; the paper preset has the first 7
# the continuous actions' channels (env.continuous_basis); the paper preset has the first 3
CONTINUOUS_ACTION_NAMES = tuple(_CHANNELS)

PAPER_SERVO = -10.0 / 90.0  # config.PAPER_SERVO: the paper's servo, fixed with the thrust 10 deg down
# The preset's command ranges (config.PRESET_FIELDS); every other actuation number is EnvConfig's default.
_PRESET_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "paper": {"thrust_range": (0.0, 0.5), "servo_range": (PAPER_SERVO, PAPER_SERVO)},
    "full": {"thrust_range": (-1.0, 1.0), "servo_range": (-1.0, 1.0)},
}


@dataclasses.dataclass(frozen=True)
class Actuation:
    """How an action becomes actuator commands: the `EnvConfig` fields of the same names, per preset.

    Increments are the command change per tick (normalised units); ranges are [low, high] of the
    main motors' and the servo's command (every other actuator is in [-1, 1]); `dt` is the tick in s.
    """

    preset: str = "paper"
    thrust_increment: float = 0.01
    fin_increment: float = 0.025
    servo_increment: float = 0.025
    thrust_range: tuple[float, float] = _PRESET_RANGES["paper"]["thrust_range"]
    servo_range: tuple[float, float] = _PRESET_RANGES["paper"]["servo_range"]
    ticks_per_step: int = 5
    dt: float = 0.1
    increment_per_tick: bool = True
    # "pid": the actions move a correction in [-correction_limit, correction_limit] on each actuator, added
    # to the PID's command on every tick (`EnvConfig.residual`; `OnboardController.tick_command`)
    residual: str = "none"
    correction_limit: float = 0.25

    @classmethod
    def for_preset(cls, preset: str, **overrides: Any) -> Actuation:
        """The preset's actuation (`make_config(preset)`'s numbers), with any field overridden."""
        if preset not in _PRESET_RANGES:
            raise ValueError(f"unknown preset {preset!r}: choose one of {tuple(_PRESET_RANGES)}")
        unknown = set(overrides) - ({f.name for f in dataclasses.fields(cls)} - {"preset"})
        if unknown:
            raise ValueError(f"unknown Actuation fields {sorted(unknown)}")
        return cls(preset=preset, **(_PRESET_RANGES[preset] | overrides))

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), float32 (8,): the bounds the env clips every command to (env.command_limits)."""
        low, high = -np.ones(NUM_ACTUATORS, np.float32), np.ones(NUM_ACTUATORS, np.float32)
        low[[M0, M1]], high[[M0, M1]] = self.thrust_range
        low[SERVO], high[SERVO] = self.servo_range
        return low, high

    def idle_command(self) -> np.ndarray:
        """(8,) float32: the command an episode starts from (zero, clipped: the paper's servo at -10/90)."""
        return np.clip(np.zeros(NUM_ACTUATORS, np.float32), *self.limits())

    def moved_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), float32 (8,): what an action's increments move is clipped to: the command
        (`limits()`), or a residual policy's correction (+-`correction_limit` on every actuator)."""
        if self.residual == "none":
            return self.limits()
        limit = np.full(NUM_ACTUATORS, self.correction_limit, np.float32)
        return -limit, limit

    def channel(self, name: str) -> np.ndarray:
        """(8,) float32 command change per tick of a +1 on a channel (THRUST, NOSE_UP, NOSE_LEFT, SERVO)."""
        if name not in _CHANNELS:
            raise ValueError(
                f"unknown action channel {name!r}: this controller knows {CONTINUOUS_ACTION_NAMES}"
            )
        actuators, increment = _CHANNELS[name]
        row = np.zeros(NUM_ACTUATORS, np.float32)
        row[list(actuators)] = np.float32(getattr(self, increment))
        return row

    def action_table(self, action_names: Sequence[str] | None = None) -> np.ndarray:
        """(num_actions, 8) float32 command change per tick of each discrete action (env.action_table)."""
        names = (
            action_names if action_names is not None else ACTION_NAMES[: 7 if self.preset == "paper" else 9]
        )
        unknown = [name for name in names if name not in _DISCRETE]
        if unknown:
            raise ValueError(f"unknown actions {unknown}: this controller knows {ACTION_NAMES}")
        zero = np.zeros(NUM_ACTUATORS, np.float32)
        moves = [_DISCRETE[name] for name in names]
        return np.stack(
            [zero if move is None else np.float32(move[1]) * self.channel(move[0]) for move in moves]
        )

    def continuous_basis(self, channel_names: Sequence[str] | None = None) -> np.ndarray:
        """(k, 8) float32 command change per tick of a rate of +1 on each channel (env.continuous_basis)."""
        names = (
            channel_names
            if channel_names is not None
            else CONTINUOUS_ACTION_NAMES[: 3 if self.preset == "paper" else 4]
        )
        return np.stack([self.channel(name) for name in names])

    def command_ticks(self, command: Vector, delta: np.ndarray, ticks: int | None = None) -> np.ndarray:
        """(ticks, 8) float32: the command the env holds on each tick of one policy step, from the
        command it held before the step and the action's per-tick change `delta` (8,).

        With `increment_per_tick` (the default, the reference code) the env adds `delta` and clips
        to `limits()` on every tick, so a step ramps the command by up to `ticks * delta`; without
        it, it adds `delta` once and clips, and holds that command for every tick. The last row is
        the env's `state.info["command"]` after the step. For a residual policy (`residual` "pid") the
        rows are its correction (`moved_limits()`; the env's `state.info["correction"]`). (In the
        simulator each tick's command gets Gaussian noise before the actuators see it; the command
        itself stays noise-free.)
        """
        low, high = self.moved_limits()
        current = np.asarray(command, np.float32)
        delta = np.asarray(delta, np.float32)
        n = self.ticks_per_step if ticks is None else int(ticks)
        rows = []
        for tick in range(n):
            if self.increment_per_tick or tick == 0:
                current = current + delta
            current = np.clip(current, low, high)
            rows.append(current)
        return np.stack(rows)


# The `Actuation` fields a policy file records (its training EnvConfig's, under "actuation").
ACTUATION_FIELDS = tuple(f.name for f in dataclasses.fields(Actuation) if f.name != "preset")


def actuation_record(config: Any) -> dict[str, Any]:
    """A training `EnvConfig`'s actuation as plain JSON values, for a policy file's metadata."""

    def plain(value: Any) -> Any:
        if isinstance(value, bool | int | float | str):
            return value
        array = np.asarray(value, np.float64)
        return [float(x) for x in array] if array.ndim else float(array)

    return {name: plain(getattr(config, name)) for name in ACTUATION_FIELDS}


def recorded_actuation(metadata: dict, path: str | Path = "policy.npz", note: bool = False) -> dict[str, Any]:
    """The actuation a policy file records, as `Actuation` / `EnvConfig` fields. A file written before the
    record existed gives the increments of its "reward_config" (a sweep point's) and leaves the rest to
    the preset; with `note`, one line on stderr says so."""
    if "actuation" in metadata:
        values = dict(metadata["actuation"])
    else:
        import sys

        recorded = metadata.get("reward_config", {})
        values = {name: recorded[name] for name in ACTUATION_FIELDS if name in recorded}
        if note:
            print(f"note: {path} records no actuation: its preset's, with its increments", file=sys.stderr)
    unknown = set(values) - set(ACTUATION_FIELDS)
    if unknown:
        raise ValueError(f"{path}: unknown actuation fields {sorted(unknown)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


class ActuatorModel(NamedTuple):
    """The simulator's actuators (dynamics.advance_actuators, BlimpParams' defaults), to estimate the
    positions the observation holds where the flight controller does not measure them: motors
    follow the command with a first-order lag, servo and fins move at a limited rate."""

    motor_time_constant_s: float = 1.0
    servo_rate_rad_s: float = 2.0
    servo_max_rad: float = math.pi / 2
    fin_rate_rad_s: float = 2.0
    fin_max_deflection_rad: float = math.radians(45.0)

    def advance(self, actuators: Vector, command: Vector, dt: float) -> np.ndarray:
        """(8,) float32 actuator positions after holding `command` (normalised, clipped to [-1, 1]) for dt
        s."""
        actuators = np.asarray(actuators, np.float32)
        target = np.clip(np.asarray(command, np.float32), -1.0, 1.0)
        alpha = 1.0 - math.exp(-dt / self.motor_time_constant_s)
        rate = np.full(NUM_ACTUATORS, dt * self.fin_rate_rad_s / self.fin_max_deflection_rad, np.float32)
        rate[SERVO] = dt * self.servo_rate_rad_s / self.servo_max_rad
        moved = actuators + np.clip(target - actuators, -rate, rate)
        moved[:3] = actuators[:3] + np.float32(alpha) * (target[:3] - actuators[:3])
        return moved
