"""The residual policies' cascaded PID with numpy alone, to fly on an onboard computer without JAX.

    from blimpjax.onboard.numpy_pid import NumpyPID
    pid = NumpyPID()                          # the paper preset's actuation, the teacher's gains
    pid.reset()                               # at the start of every flight
    command = pid.tick(position_ned_m, velocity_body_mps, quaternion_wxyz, angular_velocity_body_rps,
                       target_ned_m)          # every physics tick (actuation.dt s)

`NumpyPID.tick` is `blimpjax.control.controllers.PIDController.tick` (heading, altitude through pitch, speed
and, where the preset's servo range allows it, thrust vectoring), and the teacher's gains
(`blimpjax.control.teacher.TEACHER_GAINS`) are its default. `blimpjax.control.controllers` imports JAX, so
its gains are restated here as plain floats; tests/onboard/test_numpy_pid.py proves them, the commands and the
integrators equal to the JAX controller's on both presets.

Frames and units as inside the env: world NED in m, body FRD, velocities in m/s, rates in rad/s,
quaternions [w, x, y, z] body -> NED (taken as unit, as PIDController takes them: not normalised
here), actuator commands normalised, [m0, m1, m2, s, f0, f1, f2, f3].
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blimpjax.onboard.actuation import F0, F1, F2, F3, M0, M1, M2, NUM_ACTUATORS, SERVO, Actuation, Vector

# `blimpjax.control.controllers.PIDGains()`, field by field (params.FLAP_STALL_COMMAND is the elevator limit).
DEFAULT_GAIN_VALUES: dict[str, float] = {
    "heading_p": 0.3,
    "yaw_rate_max_rps": 0.12,
    "descent_turn_margin_m": 3.0,
    "descent_turn_span_m": 6.0,
    "descent_turn_share": 0.55,
    "descent_aim_m": 0.0,
    "descent_aim_below_m": 30.0,
    "descent_aim_near_m": 10.0,
    "descent_aim_span_m": 30.0,
    "yaw_rate_p": 6.0,
    "yaw_rate_i": 1.0,
    "altitude_p": 0.15,
    "climb_rate_max_mps": 1.0,
    "climb_rate_p": 0.6,
    "climb_rate_i": 0.04,
    "pitch_max_rad": 0.35,
    "pitch_p": 10.0,
    "pitch_rate_d": 4.0,
    "elevator_max": 22.0 / 45.0,
    "speed_mps": 3.0,
    "descent_speed_gain": 0.5,
    "speed_max_mps": 5.0,
    "slow_down_radius_m": 20.0,
    "cruise_altitude_error_m": math.inf,
    "thrust_feedforward": 0.2,
    "speed_p": 0.3,
    "speed_i": 0.1,
    "lift_p": 0.3,
    "lift_i": 0.3,
}

# `blimpjax.control.teacher.TEACHER_GAINS`: the defaults with the teacher's five changes.
TEACHER_GAIN_VALUES: dict[str, float] = DEFAULT_GAIN_VALUES | {
    "cruise_altitude_error_m": 5.0,
    "climb_rate_max_mps": 3.0,
    "altitude_p": 0.3,
    "pitch_max_rad": 0.52,
    "descent_turn_share": 0.3,
}

# PIDController's output limits of the integral terms (anti-windup), in output units.
_YAW_RATE_LIMIT, _SPEED_LIMIT, _LIFT_LIMIT = 0.5, 0.6, 1.0


@dataclasses.dataclass(frozen=True)
class _Gains:
    """The gains as attributes (the names of PIDGains' fields)."""

    heading_p: float
    yaw_rate_max_rps: float
    descent_turn_margin_m: float
    descent_turn_span_m: float
    descent_turn_share: float
    descent_aim_m: float
    descent_aim_below_m: float
    descent_aim_near_m: float
    descent_aim_span_m: float
    yaw_rate_p: float
    yaw_rate_i: float
    altitude_p: float
    climb_rate_max_mps: float
    climb_rate_p: float
    climb_rate_i: float
    pitch_max_rad: float
    pitch_p: float
    pitch_rate_d: float
    elevator_max: float
    speed_mps: float
    descent_speed_gain: float
    speed_max_mps: float
    slow_down_radius_m: float
    cruise_altitude_error_m: float
    thrust_feedforward: float
    speed_p: float
    speed_i: float
    lift_p: float
    lift_i: float


def _vector(value: Vector, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, np.float64)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {array.shape}")
    return array


class NumpyPID:
    """`blimpjax.control.controllers.PIDController` in numpy: the same loops, gains, integrators and limits.

    `actuation` gives the tick `dt` and the command limits (default: the paper preset's); the servo
    vectors the thrust where its range is not a single value (the full preset). `gains` maps
    PIDGains' field names to values, as `PIDGains(**gains)`: a name it leaves out takes PIDGains'
    default (DEFAULT_GAIN_VALUES); without it, the teacher's gains (TEACHER_GAIN_VALUES).
    """

    def __init__(self, actuation: Actuation | None = None, gains: dict[str, float] | None = None):
        self.actuation = actuation if actuation is not None else Actuation.for_preset("paper")
        values = dict(TEACHER_GAIN_VALUES if gains is None else gains)
        unknown = sorted(set(values) - set(DEFAULT_GAIN_VALUES))
        if unknown:
            raise ValueError(f"unknown PID gains {unknown}: the gains are {sorted(DEFAULT_GAIN_VALUES)}")
        self.gains: dict[str, float] = {k: float(v) for k, v in (DEFAULT_GAIN_VALUES | values).items()}
        self._g = _Gains(**self.gains)
        self.dt = float(self.actuation.dt)
        servo_low, servo_high = self.actuation.servo_range
        self.vectoring = bool(servo_low < servo_high)  # a fixed servo (the paper's) does not vector
        self._low, self._high = self.actuation.limits()
        self._integrators = np.zeros(4, np.float64)

    def reset(self) -> None:
        """Zero the integrators: call at the start of every flight (PIDController.init)."""
        self._integrators = np.zeros(4, np.float64)

    @property
    def integrators(self) -> np.ndarray:
        """(4,) float64 copy of the integrators (PIDState): yaw rate, climb rate, speed, lift."""
        return self._integrators.copy()

    def _pi(self, error: float, index: int, p: float, i: float, limit: float) -> float:
        # Anti-windup: the integral term alone never exceeds `limit` (in output units).
        integral = float(np.clip(self._integrators[index] + error * self.dt, -limit / i, limit / i))
        self._integrators[index] = integral
        return p * error + i * integral

    def tick(
        self,
        position_ned_m: Vector,
        velocity_body_mps: Vector,
        quaternion_wxyz: Vector,
        angular_velocity_body_rps: Vector,
        target_ned_m: Vector,
    ) -> np.ndarray:
        """One physics tick: the (8,) float32 command [m0, m1, m2, s, f0, f1, f2, f3], clipped to the
        actuation's limits; updates the integrators (PIDController.tick, which ignores its command).

        position_ned_m, target_ned_m: (3,) NED, m. velocity_body_mps: (3,) body FRD, m/s (the
        state's velocity_body). quaternion_wxyz: (4,) body -> NED. angular_velocity_body_rps: (3,)
        body rates p, q, r in rad/s.
        """
        g = self._g
        position = _vector(position_ned_m, 3, "position_ned_m")
        velocity_body = _vector(velocity_body_mps, 3, "velocity_body_mps")
        w, x, y, z = _vector(quaternion_wxyz, 4, "quaternion_wxyz")
        rates = _vector(angular_velocity_body_rps, 3, "angular_velocity_body_rps")
        target = _vector(target_ned_m, 3, "target_ned_m")

        # frames.euler_from_quat and frames.rotation_matrix
        pitch = math.asin(min(max(2.0 * (w * y - z * x), -1.0), 1.0))
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        rotation = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        velocity_ned = rotation @ velocity_body
        q_rps, r_rps = float(rates[1]), float(rates[2])
        delta = target - position
        planar_m = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + 1e-12)
        if delta[2] > 0.0 and -target[2] < g.descent_aim_below_m:  # above a low target: aim higher while far
            far = min(max((planar_m - g.descent_aim_near_m) / g.descent_aim_span_m, 0.0), 1.0)
            delta[2] -= g.descent_aim_m * far

        # Heading -> yaw-rate reference -> rudders and tail motor (positive rudder: nose left).
        if self.vectoring:
            yaw_rate_max = g.yaw_rate_max_rps
        else:  # above the target, beyond the margin, the turn-rate limit shrinks
            above_m = delta[2] - g.descent_turn_margin_m
            share = min(max(1.0 - above_m / g.descent_turn_span_m, g.descent_turn_share), 1.0)
            yaw_rate_max = g.yaw_rate_max_rps * share
        heading_error = (math.atan2(delta[1], delta[0]) - yaw + math.pi) % (2.0 * math.pi) - math.pi
        yaw_rate_ref = min(max(g.heading_p * heading_error, -yaw_rate_max), yaw_rate_max)
        rudder = -self._pi(yaw_rate_ref - r_rps, 0, g.yaw_rate_p, g.yaw_rate_i, _YAW_RATE_LIMIT)

        # Altitude -> climb-rate reference -> pitch reference -> elevators (positive: nose up).
        altitude_error = -delta[2]  # + = the target is above (NED z is down)
        climb_ref = min(max(g.altitude_p * altitude_error, -g.climb_rate_max_mps), g.climb_rate_max_mps)
        climb_error = climb_ref + velocity_ned[2]  # reference minus the climb rate (climb = -w)
        climb_out = self._pi(climb_error, 1, g.climb_rate_p, g.climb_rate_i, g.pitch_max_rad)
        pitch_ref = min(max(climb_out, -g.pitch_max_rad), g.pitch_max_rad)
        elevator = min(
            max(g.pitch_p * (pitch_ref - pitch) - g.pitch_rate_d * q_rps, -g.elevator_max), g.elevator_max
        )

        # Speed along the heading -> thrust, the reference slowing near the target.
        if self.vectoring:
            cruise_mps = g.speed_mps
        else:
            cruise_mps = min(
                max(g.speed_mps + g.descent_speed_gain * -altitude_error, g.speed_mps), g.speed_max_mps
            )
        if abs(delta[2]) > g.cruise_altitude_error_m:
            slow_down = 1.0
        else:
            slow_down = planar_m / g.slow_down_radius_m
        speed_ref = cruise_mps * min(max(slow_down, 0.0), 1.0)
        forward_mps = velocity_ned[0] * math.cos(yaw) + velocity_ned[1] * math.sin(yaw)
        speed_out = self._pi(speed_ref - forward_mps, 2, g.speed_p, g.speed_i, _SPEED_LIMIT)
        thrust = g.thrust_feedforward * speed_ref / g.speed_mps + speed_out

        command = np.zeros(NUM_ACTUATORS, np.float64)
        if self.vectoring:  # forward and vertical demands in units of full thrust (thrust ~ command^2)
            vertical = self._pi(climb_error, 3, g.lift_p, g.lift_i, _LIFT_LIMIT)
            forward = max(thrust, 0.0) ** 2
            thrust = math.sqrt(math.sqrt(forward**2 + vertical**2 + 1e-12))
            command[SERVO] = math.atan2(vertical, forward + 1e-6) / (0.5 * math.pi)
        command[[M0, M1]] = thrust
        command[[F0, F1]] = elevator
        command[[M2, F2, F3]] = rudder
        return np.clip(command.astype(np.float32), self._low, self._high)
