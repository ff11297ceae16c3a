"""The whole onboard decision loop with numpy alone: measurements -> observation -> action -> actuator
commands.

    from blimpjax.onboard.loop import OnboardController
    controller = OnboardController.from_npz("policy.npz")
    command = controller.idle_command()
    decision = controller.step(position_ned_m, velocity_ned_mps, quaternion_wxyz, command, target_ned_m)
    for tick_command in decision.tick_commands:   # ticks_per_step commands, one every dt s
        send(tick_command)
    command = decision.command

This is `blimpjax.envs.blimp` without JAX: `observation` is `env.observe` (noise-free) and
`Actuation.command_ticks` is what `BlimpEnv.step` does to `state.info["command"]`. The numbers
the env reads from `EnvConfig` (increments, command ranges, ticks per step) are restated
for each preset, since `blimpjax.envs.config` imports JAX; tests/onboard/test_onboard.py proves them, the
action table and the command update equal to the env's.

Frames and units as inside the env: world NED in m and m/s (only differences of positions enter,
so any NED origin works), body FRD, quaternions [w, x, y, z] body -> NED, angles in rad,
actuator commands normalised, [m0, m1, m2, s, f0, f1, f2, f3] (paper eq. (1)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from blimpjax.onboard.actuation import ACTION_NAMES as ACTION_NAMES
from blimpjax.onboard.actuation import ACTUATION_FIELDS as ACTUATION_FIELDS
from blimpjax.onboard.actuation import CONTINUOUS_ACTION_NAMES as CONTINUOUS_ACTION_NAMES
from blimpjax.onboard.actuation import F0 as F0
from blimpjax.onboard.actuation import F1 as F1
from blimpjax.onboard.actuation import F2 as F2
from blimpjax.onboard.actuation import F3 as F3
from blimpjax.onboard.actuation import M0 as M0
from blimpjax.onboard.actuation import M1 as M1
from blimpjax.onboard.actuation import M2 as M2
from blimpjax.onboard.actuation import NUM_ACTUATORS as NUM_ACTUATORS
from blimpjax.onboard.actuation import PAPER_SERVO as PAPER_SERVO
from blimpjax.onboard.actuation import SERVO as SERVO
from blimpjax.onboard.actuation import Actuation as Actuation
from blimpjax.onboard.actuation import Vector as Vector
from blimpjax.onboard.layout import OBS_NAMES, OBS_SCALE
from blimpjax.onboard.numpy_pid import NumpyPID
from blimpjax.onboard.policy import NumpyPolicy

_OBSERVED_ACTUATORS = [M0, M2, SERVO, F0, F2]  # what the observation holds of the 8 actuators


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
        """A residual policy's command for one tick: the PID's (`blimpjax.onboard.numpy_pid.NumpyPID`, from
        this tick's measurements) plus the tick's correction (a row of `Decision.tick_commands`), clipped to
        the actuators' limits, as the env's residual step sends. (8,) float32; call once per tick, in
        order."""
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
