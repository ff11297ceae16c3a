"""The whole onboard decision loop with numpy alone: measurements -> observation -> action -> actuator
commands.

    from blimpjax.onboard import OnboardController
    controller = OnboardController.from_npz("policy.npz")
    command = controller.idle_command()
    decision = controller.step(position_ned_m, velocity_ned_mps, quaternion_wxyz, command, target_ned_m)
    for tick_command in decision.tick_commands:   # ticks_per_step commands, one every dt s
        send(tick_command)
    command = decision.command

This is `blimpjax.env` without JAX: `observation` is `env.observe` (noise-free) and
`Actuation.command_ticks` is what `BlimpEnv.step` does to `state.info["command"]`. The numbers
the env reads from `EnvConfig` (increments, command ranges, ticks per step) are restated here
for each preset, since `blimpjax.config` imports JAX; tests/test_onboard.py proves them, the
action table and the command update equal to the env's.

Frames and units as inside the env: world NED in m and m/s (only differences of positions enter,
so any NED origin works), body FRD, quaternions [w, x, y, z] body -> NED, angles in rad,
actuator commands normalised, [m0, m1, m2, s, f0, f1, f2, f3] (paper eq. (1)).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from blimpjax.layout import OBS_NAMES, OBS_SCALE
from blimpjax.policy import NumpyPolicy

Vector = Sequence[float] | np.ndarray  # a 3-vector, a quaternion or 8 commands, as a list or an array

# Actuator order of blimpjax.dynamics: main motors, tail motor, thrust-vectoring servo, four fins.
M0, M1, M2, SERVO, F0, F1, F2, F3 = range(8)
NUM_ACTUATORS = 8

_OBSERVED_ACTUATORS = [M0, M2, SERVO, F0, F2]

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
# policy.CONTINUOUS_ACTION_NAMES; the paper preset has the first 3
CONTINUOUS_ACTION_NAMES = tuple(_CHANNELS)

PAPER_SERVO = -10.0 / 90.0  # config.PAPER_SERVO: the paper's servo, fixed with the thrust 10 deg down
# The preset's command ranges (config.PRESET_FIELDS); every other actuation number is EnvConfig's default.
_PRESET_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "paper": {"thrust_range": (0.0, 0.5), "servo_range": (PAPER_SERVO, PAPER_SERVO)},
    "full": {"thrust_range": (-1.0, 1.0), "servo_range": (-1.0, 1.0)},
}


def yaw_from_attitude(attitude: Vector) -> float:
    """Heading in rad from north (+ = nose right, NED): from a quaternion [w, x, y, z] body FRD -> NED
    (normalised here), or from ZYX Euler angles (roll, pitch, yaw) in rad."""
    a = np.asarray(attitude, np.float64)
    if a.shape == (3,):
        return float(a[2])
    if a.shape != (4,):
        raise ValueError(
            f"attitude must be a quaternion [w, x, y, z] or Euler angles (roll, pitch, yaw), got "
            f"shape {a.shape}"
        )
    w, x, y, z = a / np.linalg.norm(a)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def observation(
    position_ned_m: Vector,
    velocity_ned_mps: Vector,
    attitude: Vector,
    actuators: Vector,
    target_ned_m: Vector,
    obs_scale: Sequence[float] = OBS_SCALE,
) -> np.ndarray:
    """The env's 10-value observation (`env.observe`, without its noise), float32 in [-1, 1].

    position_ned_m, target_ned_m: (3,) NED, m (the blimp's centre of volume in the env).
    velocity_ned_mps: (3,) ground-relative velocity, NED, m/s (the env rotates its body-frame velocity to
    NED).
    attitude: quaternion [w, x, y, z] body FRD -> NED, or Euler (roll, pitch, yaw) in rad; only the yaw is
    used.
    actuators: (8,) normalised actuator positions [m0, m1, m2, s, f0, f1, f2, f3]. The env observes the
        actual positions (motors lag the command, `ActuatorModel`), not the commands.

    Layout (OBS_NAMES): m0, m2, s, f0, f2; planar distance to the target; bearing of the target from the
    nose (+ = right); altitude difference (NED: + = target below); speed; vertical speed (NED: + = sinking).
    """
    delta = np.asarray(target_ned_m, np.float64) - np.asarray(position_ned_m, np.float64)
    velocity = np.asarray(velocity_ned_mps, np.float64)
    planar = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + 1e-12)
    bearing = (math.atan2(delta[1], delta[0]) - yaw_from_attitude(attitude) + math.pi) % (
        2.0 * math.pi
    ) - math.pi
    speed = math.sqrt(float(velocity @ velocity) + 1e-12)
    act = np.asarray(actuators, np.float64)[_OBSERVED_ACTUATORS]
    raw = np.concatenate([act, [planar, bearing, delta[2], speed, velocity[2]]])
    return np.clip(raw / np.asarray(obs_scale, np.float64), -1.0, 1.0).astype(np.float32)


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


Action = int | np.integer | Vector  # a discrete action's index, or (PPO) k rates in [-1, 1]


class Decision(NamedTuple):
    """One onboard decision: the action, the observation it saw, the command of each tick of the step
    (send one every `dt` s) and the command at the step's end (the next step's `command`)."""

    action: Action
    observation: np.ndarray
    tick_commands: np.ndarray
    command: np.ndarray


class OnboardController:
    """An exported policy flown as the env flies it: observation, greedy (or deterministic) action, commands.

    `policy` is a `NumpyPolicy` (QR-DQN: discrete actions; PPO: continuous rates); `actuation`
    defaults to the policy's preset (its metadata "preset").
    """

    def __init__(self, policy: NumpyPolicy, actuation: Actuation | None = None):
        metadata = policy.metadata
        names = tuple(metadata.get("obs_names", OBS_NAMES))
        if names != OBS_NAMES:
            raise ValueError(f"the policy observes {names}, this controller builds {OBS_NAMES}")
        self.policy = policy
        self.actuation = (
            actuation if actuation is not None else Actuation.for_preset(metadata.get("preset", "paper"))
        )
        self.obs_scale = tuple(float(s) for s in metadata.get("obs_scale", OBS_SCALE))
        self.continuous = policy.continuous
        default_names = CONTINUOUS_ACTION_NAMES if self.continuous else ACTION_NAMES
        self.action_names = tuple(metadata.get("action_names", default_names[: policy.num_actions]))
        if self.continuous:
            self._deltas = self.actuation.continuous_basis(self.action_names)
        else:
            self._deltas = self.actuation.action_table(self.action_names)
        if len(self._deltas) != policy.num_actions:
            raise ValueError(f"the policy has {policy.num_actions} actions, its names {self.action_names}")
        self.pid = None
        if self.actuation.residual == "pid":
            from blimpjax.numpy_pid import NumpyPID

            # the env's residual PID: the teacher's gains, the preset's command ranges, the policy's tick
            self.pid = NumpyPID(Actuation.for_preset(self.actuation.preset, dt=self.actuation.dt))
        elif self.actuation.residual != "none":
            raise ValueError(f"residual must be 'none' or 'pid', got {self.actuation.residual!r}")

    @classmethod
    def from_npz(cls, path: str | Path, **overrides: Any) -> OnboardController:
        """The controller of a `policy.npz`, flying the actuation it was trained with (the file's
        "actuation"; a file written before it was recorded: the preset's, with the increments its
        "reward_config" holds, and a one-line note on stderr); `overrides` (any `Actuation` field) win."""
        policy = NumpyPolicy.load(path)
        values = recorded_actuation(policy.metadata, path, note=True)
        return cls(
            policy, Actuation.for_preset(policy.metadata.get("preset", "paper"), **(values | overrides))
        )

    def reset(self) -> None:
        """Call at the start of every flight or episode: a policy with memory (`obs_stack` > 1) forgets the
        last, a residual policy's PID its integrators."""
        self.policy.reset()
        if self.pid is not None:
            self.pid.reset()

    @property
    def residual(self) -> bool:
        """Whether the policy corrects the PID's command (`tick_command`) rather than moving the command."""
        return self.pid is not None

    @property
    def dt(self) -> float:
        """The physics tick in s: one command every dt, `ticks_per_step` of them per decision."""
        return self.actuation.dt

    def idle_command(self) -> np.ndarray:
        """(8,) float32: the command to start from (env.idle_command), or a residual policy's correction
        (zero)."""
        if self.residual:
            return np.zeros(NUM_ACTUATORS, np.float32)
        return self.actuation.idle_command()

    def tick_command(
        self,
        correction: Vector,
        position_ned_m: Vector,
        velocity_body_mps: Vector,
        quaternion_wxyz: Vector,
        angular_velocity_body_rps: Vector,
        target_ned_m: Vector,
    ) -> np.ndarray:
        """A residual policy's command for one tick: the PID's (`blimpjax.numpy_pid.NumpyPID`, from this
        tick's measurements) plus the tick's correction (a row of `Decision.tick_commands`), clipped to the
        actuators' limits, as the env's residual step sends. (8,) float32; call once per tick, in order."""
        if self.pid is None:
            raise ValueError("tick_command is for residual policies; this one moves the commands itself")
        pid_command = self.pid.tick(
            position_ned_m, velocity_body_mps, quaternion_wxyz, angular_velocity_body_rps, target_ned_m
        )
        total = pid_command + np.asarray(correction, np.float32)
        return np.clip(total, *self.actuation.limits()).astype(np.float32)

    def observation(
        self,
        position_ned_m: Vector,
        velocity_ned_mps: Vector,
        attitude: Vector,
        actuators: Vector,
        target_ned_m: Vector,
    ) -> np.ndarray:
        """`observation` with the policy file's scales: (10,) float32."""
        return observation(
            position_ned_m, velocity_ned_mps, attitude, actuators, target_ned_m, self.obs_scale
        )

    def command_delta(self, action: Action) -> np.ndarray:
        """(8,) float32 command change per tick of an action: a row of the action table, or (PPO)
        the rates clipped to [-1, 1] times the channel basis (env.command_delta)."""
        if self.continuous:
            rates = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
            return (rates[:, None] * self._deltas).sum(0)
        return self._deltas[int(action)]

    def command_ticks(self, command: Vector, action: Action, ticks: int | None = None) -> np.ndarray:
        """(ticks, 8) float32 commands of each tick of the step that applies `action`
        (`Actuation.command_ticks`)."""
        return self.actuation.command_ticks(command, self.command_delta(action), ticks)

    def command_after(self, command: Vector, action: Action, ticks: int | None = None) -> np.ndarray:
        """(8,) float32: the command after one policy step of `action` (the env's next info["command"])."""
        return self.command_ticks(command, action, ticks)[-1]

    def step(
        self,
        position_ned_m: Vector,
        velocity_ned_mps: Vector,
        attitude: Vector,
        command: Vector,
        target_ned_m: Vector,
        actuators: Vector | None = None,
    ) -> Decision:
        """One decision: observation -> the policy's action -> the commands of the next `ticks_per_step`
        ticks.

        `command` (8,) is the command held so far (the last `Decision.command`, or `idle_command()`).
        `actuators` (8,) are the measured or estimated (`ActuatorModel`) actuator positions the
        observation holds; without them the command stands in, which the motors' 1 s lag makes
        differ from what the policy was trained on.

        A residual policy (`residual`) observes its own correction instead of the actuators, as the env
        does: `command` is that correction, `actuators` is not read, and each row of `tick_commands` is a
        tick's correction, to send through `tick_command` with that tick's measurements.
        """
        if self.residual:
            actuators = command
        obs = self.observation(
            position_ned_m,
            velocity_ned_mps,
            attitude,
            command if actuators is None else actuators,
            target_ned_m,
        )
        action = self.policy.act(obs)
        ticks = self.command_ticks(command, action)
        return Decision(action=action, observation=obs, tick_commands=ticks, command=ticks[-1])
