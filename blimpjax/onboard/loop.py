"""The whole onboard decision loop with numpy alone: measurements -> observation -> action -> actuator
commands.

    from blimpjax.onboard.loop import OnboardController
    controller = OnboardController.from_npz("policy.npz")
    command = controller.idle_command()
    decision = controller.step(position_ned_m, velocity_ned_mps, quaternion_wxyz, command, target_ned_m)
    for tick_command in decision.tick_commands:   # ticks_per_step commands, one every dt s
        send(tick_command)
    command = decision.command
    if decision.fault:                            # the failsafe flew this step: say so
        log(decision.mode, decision.fault)

Every measurement is checked (`blimpjax.onboard.checks`): a wrong shape or type is a ValueError at the
first call; a bad value (NaN, inf, a quaternion far from unit norm, a position or speed the blimp cannot
reach, a command out of range) is a fault that the failsafe flies (`Failsafe`): the last good command for
`hold_s`, then motors idle and fins neutral, until the measurements are good again. A missing position or
velocity (None) is dead-reckoned for `dead_reckoning_s` first. No decision holds a non-finite command.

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

from blimpjax.onboard import checks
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
from blimpjax.onboard.actuation import ActuatorModel as ActuatorModel
from blimpjax.onboard.actuation import Vector as Vector
from blimpjax.onboard.actuation import actuation_record as actuation_record
from blimpjax.onboard.actuation import recorded_actuation as recorded_actuation
from blimpjax.onboard.checks import Failsafe as Failsafe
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


Action = int | np.integer | Vector  # a discrete action's index, or (PPO) k rates in [-1, 1]


MODES = ("policy", "dead-reckoning", "hold", "safe")


class Decision(NamedTuple):
    """One onboard decision: the action, the observation it saw, the command of each tick of the step
    (send one every `dt` s) and the command at the step's end (the next step's `command`).

    `fault` is None, or a short reason naming the measurement that was bad or missing. `mode` says who
    flew the step (`MODES`): "policy"; "dead-reckoning" (the policy, on a position or velocity carried on
    from the last good one); "hold" (the failsafe: the last good command); "safe" (the failsafe: motors
    idle, fins neutral). In "hold" and "safe" the policy was not asked: `action` and `observation` are None.
    """

    action: Action | None
    observation: np.ndarray | None
    tick_commands: np.ndarray
    command: np.ndarray
    fault: str | None = None
    mode: str = "policy"


class OnboardController:
    """An exported policy flown as the env flies it: observation, greedy (or deterministic) action, commands.

    `policy` is a `NumpyPolicy` (QR-DQN: discrete actions; PPO: continuous rates); `actuation`
    defaults to the policy's preset (its metadata "preset"); `failsafe` is what bad measurements do
    (`Failsafe`).
    """

    def __init__(
        self, policy: NumpyPolicy, actuation: Actuation | None = None, failsafe: Failsafe | None = None
    ):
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
        self.failsafe = failsafe if failsafe is not None else Failsafe()
        self._forget()

    @classmethod
    def from_npz(cls, path: str | Path, **overrides: Any) -> OnboardController:
        """The controller of a `policy.npz`, flying the actuation it was trained with (the file's
        "actuation"; a file written before it was recorded: the preset's, with the increments its
        "reward_config" holds, and a one-line note on stderr); `overrides` (any `Actuation` field) win."""
        failsafe = overrides.pop("failsafe", None)
        policy = NumpyPolicy.load(path)
        values = recorded_actuation(policy.metadata, path, note=True)
        actuation = Actuation.for_preset(policy.metadata.get("preset", "paper"), **(values | overrides))
        return cls(policy, actuation, failsafe)

    def reset(self) -> None:
        """Call at the start of every flight or episode: a policy with memory (`obs_stack` > 1) forgets the
        last, a residual policy's PID its integrators, the failsafe its last good measurements."""
        self.policy.reset()
        if self.pid is not None:
            self.pid.reset()
        self._forget()

    def _forget(self) -> None:
        """The failsafe's state at the start of a flight."""
        self.clock_s = 0.0  # time since reset, in decisions of `step_s`
        self._good: dict[str, tuple[float, np.ndarray]] = {}  # measurement -> (clock, last good value)
        self._held: np.ndarray | None = None  # the last command a good decision left
        self._held_tick: np.ndarray | None = None  # a residual policy: the last good tick's command
        self._fault_since_s: float | None = None  # when the failsafe took over
        self._mode = "policy"
        self._frozen: tuple[float, np.ndarray] | None = None  # (since, value) of an unchanged quaternion
        self.tick_fault: str | None = None  # the last `tick_command`'s fault

    @property
    def step_s(self) -> float:
        """One decision's time in s: `ticks_per_step` ticks of `dt`."""
        return self.actuation.ticks_per_step * self.actuation.dt

    def safe_command(self) -> np.ndarray:
        """(8,) float32: the failsafe's command once the hold is over: motors idle, fins neutral, the servo at
        its idle position (the paper preset's fixed -10/90). Absolute, for a residual policy too."""
        return self.actuation.idle_command()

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
        position_ned_m: Vector | None,
        velocity_body_mps: Vector | None,
        quaternion_wxyz: Vector,
        angular_velocity_body_rps: Vector,
        target_ned_m: Vector,
    ) -> np.ndarray:
        """A residual policy's command for one tick: the PID's (`blimpjax.onboard.numpy_pid.NumpyPID`, from
        this tick's measurements) plus the tick's correction (a row of `Decision.tick_commands`), clipped to
        the actuators' limits, as the env's residual step sends. (8,) float32; call once per tick, in
        order.

        While the last `step` flew the failsafe, or when this tick's measurements are bad or missing
        (`tick_fault` says which), the PID is not run, so that its integrators do not wind up on bad
        data: the command is the last good tick's (in "hold") or the safe command (in "safe")."""
        if self.pid is None:
            raise ValueError("tick_command is for residual policies; this one moves the commands itself")
        values = {
            "correction": checks.measurement("correction", correction, (NUM_ACTUATORS,)),
            "position_ned_m": checks.measurement("position_ned_m", position_ned_m, (3,), missing=True),
            "velocity_body_mps": checks.measurement(
                "velocity_body_mps", velocity_body_mps, (3,), missing=True
            ),
            "quaternion_wxyz": checks.measurement("quaternion_wxyz", quaternion_wxyz, (4,)),
            "angular_velocity_body_rps": checks.measurement(
                "angular_velocity_body_rps", angular_velocity_body_rps, (3,)
            ),
            "target_ned_m": checks.measurement("target_ned_m", target_ned_m, (3,)),
        }
        faults = [f"{name} missing" for name, v in values.items() if v is None]
        faults += [r for name, v in values.items() if v is not None and (r := checks.finite(name, v))]
        quaternion = values["quaternion_wxyz"]
        if not faults:
            quaternion, reason = checks.attitude(
                "quaternion_wxyz", quaternion, self.failsafe.quaternion_tolerance
            )
            faults += [reason] if reason else []
        if not faults:
            faults += self._bounds(values["position_ned_m"], None, values["target_ned_m"])
        self.tick_fault = "; ".join(faults) or None
        if self._mode in ("hold", "safe") or faults:
            held = self._held_tick if self._mode != "safe" and self._held_tick is not None else None
            return (held if held is not None else self.safe_command()).copy()
        pid_command = self.pid.tick(
            values["position_ned_m"],
            values["velocity_body_mps"],
            quaternion,
            values["angular_velocity_body_rps"],
            values["target_ned_m"],
        )
        total = pid_command + np.clip(values["correction"], *self.actuation.moved_limits()).astype(np.float32)
        command = np.clip(total, *self.actuation.limits()).astype(np.float32)
        self._held_tick = command
        return command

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
        position_ned_m: Vector | None,
        velocity_ned_mps: Vector | None,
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

        Every measurement is checked first (module docstring): the wrong shape or type is a ValueError; a
        bad value, or a position / velocity missing (None) for longer than `failsafe.dead_reckoning_s`, is
        a fault that the failsafe flies (`Decision.fault`, `Decision.mode`). A policy with memory is reset
        when the failsafe hands back to it: its last observations are from before the gap.
        """
        fs = self.failsafe
        position = checks.measurement("position_ned_m", position_ned_m, (3,), missing=True)
        velocity = checks.measurement("velocity_ned_mps", velocity_ned_mps, (3,), missing=True)
        attitude_values = checks.measurement("attitude", attitude, (4, 3))
        command_values = checks.measurement("command", command, (NUM_ACTUATORS,))
        target = checks.measurement("target_ned_m", target_ned_m, (3,))
        measured = checks.measurement("actuators", actuators, (NUM_ACTUATORS,), missing=True)
        if self.residual:
            measured = None

        faults = []
        for name, value in (("target_ned_m", target), ("command", command_values), ("actuators", measured)):
            if value is not None and (reason := checks.finite(name, value)):
                faults.append(reason)
        attitude_values, reason = checks.attitude("attitude", attitude_values, fs.quaternion_tolerance)
        faults += [reason] if reason else []
        faults += self._frozen_attitude(attitude_values)
        if not faults:
            faults += self._command_range(command_values)
        if measured is not None and not faults and np.any(np.abs(measured) > 1.0 + fs.command_tolerance):
            faults.append("actuators outside [-1, 1]")
        notes = []
        estimates = {}
        for name, value in (("position_ned_m", position), ("velocity_ned_mps", velocity)):
            if value is not None and (reason := checks.finite(name, value)):
                faults.append(reason)
            elif value is None:
                since, last = self._good.get(name, (None, None))
                if last is None or self.clock_s - since > fs.dead_reckoning_s + 1e-9:
                    gone = "" if last is None else f" (for {self.clock_s - since:.1f} s)"
                    faults.append(f"{name} missing{gone}")
                else:
                    estimates[name] = since
                    notes.append(f"{name} missing: dead-reckoned ({self.clock_s - since:.1f} s)")
        if not faults:
            if "velocity_ned_mps" in estimates:
                velocity = self._good["velocity_ned_mps"][1]
            if "position_ned_m" in estimates:
                since, last = self._good["position_ned_m"]
                position = last + velocity * (self.clock_s - since)
            faults += self._bounds(position, velocity, target)

        if faults:
            return self._failsafe_decision("; ".join(faults))
        for name, value in (("position_ned_m", position), ("velocity_ned_mps", velocity)):
            if name not in estimates:
                self._good[name] = (self.clock_s, value)
        if self._mode in ("hold", "safe"):  # the failsafe hands back: a memory of before the gap is stale
            self.policy.reset()
        self._fault_since_s = None
        self._mode = "dead-reckoning" if estimates else "policy"
        if self.residual:
            command_values = np.clip(command_values, *self.actuation.moved_limits())
            measured = command_values
        obs = self.observation(
            position, velocity, attitude_values, command_values if measured is None else measured, target
        )
        action = self.policy.act(obs)
        ticks = self.command_ticks(command_values, action)
        self._held = ticks[-1]
        self.clock_s += self.step_s
        return Decision(
            action=action,
            observation=obs,
            tick_commands=ticks,
            command=ticks[-1],
            fault="; ".join(notes) or None,
            mode=self._mode,
        )

    def _failsafe_decision(self, fault: str) -> Decision:
        """The failsafe's step: the last good command until `hold_s` after the fault began, then the safe
        command (a residual policy: its correction held; `tick_command` sends the failsafe's command)."""
        if self._fault_since_s is None:
            self._fault_since_s = self.clock_s
        holding = self.clock_s - self._fault_since_s < self.failsafe.hold_s - 1e-9
        if self.residual:
            self._mode = "hold" if holding and self._held_tick is not None else "safe"
            kept = self._held if self._held is not None else self.idle_command()
        else:
            self._mode = "hold" if holding and self._held is not None else "safe"
            kept = self._held if self._mode == "hold" else self.safe_command()
        self.clock_s += self.step_s
        ticks = np.repeat(kept[None], self.actuation.ticks_per_step, 0).astype(np.float32)
        return Decision(None, None, ticks, ticks[-1].copy(), fault=fault, mode=self._mode)

    def _command_range(self, command: np.ndarray) -> list[str]:
        low, high = self.actuation.moved_limits()
        tolerance = self.failsafe.command_tolerance
        if np.any(command < low - tolerance) or np.any(command > high + tolerance):
            name = "correction" if self.residual else "command"
            return [f"{name} outside its range"]
        return []

    def _bounds(
        self, position: np.ndarray | None, velocity: np.ndarray | None, target: np.ndarray
    ) -> list[str]:
        fs, faults = self.failsafe, []
        if position is not None:
            distance = float(np.linalg.norm(target - position))
            what = "too far from the target"
            reason = checks.within("position_ned_m", distance, fs.max_target_distance_m, "m", what)
            faults += [reason] if reason else []
        if velocity is not None:
            reason = checks.within(
                "velocity_ned_mps", float(np.linalg.norm(velocity)), fs.max_speed_mps, "m/s", "too fast"
            )
            faults += [reason] if reason else []
        return faults

    def _frozen_attitude(self, attitude_values: np.ndarray | None) -> list[str]:
        """A frozen IMU (`Failsafe.frozen_s`): the same attitude, bit for bit, for that long."""
        if self.failsafe.frozen_s is None or attitude_values is None:
            return []
        if self._frozen is None or not np.array_equal(self._frozen[1], attitude_values):
            self._frozen = (self.clock_s, attitude_values.copy())
            return []
        unchanged = self.clock_s - self._frozen[0]
        if unchanged >= self.failsafe.frozen_s - 1e-9:
            return [f"attitude frozen (unchanged for {unchanged:.1f} s)"]
        return []
