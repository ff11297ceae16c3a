"""The cascaded PID (the paper's baseline, Price et al. 2021) and the trainer's teacher's gains.

`PIDController` is the eval tools' `pid`, the trainer's teacher (`blimpjax.control.teacher`, with
`TEACHER_GAINS`) and the PID a residual env adds its agent's correction to (`BlimpEnv`,
`EnvConfig.residual`); `blimpjax.control.controllers` re-exports it. It imports nothing of the env, so the env
can build it. `blimpjax.onboard.numpy_pid.NumpyPID` is the same in numpy (tests/onboard/test_numpy_pid.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from blimpjax.envs.actions import command_limits
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.physics.dynamics import F0, F1, F2, F3, M0, M1, M2, NUM_ACTUATORS, SERVO, BlimpState
from blimpjax.physics.frames import euler_from_quat, rotation_matrix, wrap_angle
from blimpjax.physics.params import FLAP_STALL_COMMAND

# ---------------------------------------------------------------------------------------------
# Cascaded PID (the paper's baseline, Price et al. 2021): three loops at the physics tick.
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class PIDGains:
    """Gains of the cascaded PID, in SI units (rad, m, s) and normalised actuator commands.

    Chosen by hand on the nominal square, hover and 4 m/s wind (docs/environment.md, "PID baseline"); every
    outer loop saturates the reference it hands the inner one.
    """

    # heading error (rad) -> yaw-rate reference (rad/s) -> rudders f2 = f3 and tail motor m2
    heading_p: float = 0.3
    yaw_rate_max_rps: float = 0.12
    descent_turn_margin_m: float = 3.0
    descent_turn_span_m: float = 6.0
    descent_turn_share: float = 0.55
    # Above a target less than `descent_aim_below_m` above the ground (NED z 0), aim this much higher while
    # far from it (planar), by a share rising from 0 at `descent_aim_near_m` to 1 at `descent_aim_near_m +
    # descent_aim_span_m`: a long descent to a low target ends at the success sphere's top, which it
    # reaches sooner than the centre, clear of the ground (0: off, the baseline).
    descent_aim_m: float = 0.0
    descent_aim_below_m: float = 30.0
    descent_aim_near_m: float = 10.0
    descent_aim_span_m: float = 30.0
    yaw_rate_p: float = 6.0
    yaw_rate_i: float = 1.0
    # altitude error (m) -> climb-rate reference (m/s) -> pitch reference (rad) -> elevators f0 = f1
    altitude_p: float = 0.15
    climb_rate_max_mps: float = 1.0
    climb_rate_p: float = 0.6
    climb_rate_i: float = 0.04
    pitch_max_rad: float = 0.35  # 20 deg
    pitch_p: float = 10.0
    pitch_rate_d: float = 4.0
    # Past the flaps' stall (f = 0.49) the elevators give less force and more drag.
    elevator_max: float = FLAP_STALL_COMMAND
    # ground speed along the heading (m/s) -> thrust m0 = m1
    # The paper's PID flew at 2 m/s; at 3 m/s the elevators hold the 0.1 kg light blimp down on the
    # paper preset (hover +0.7 m against +2.4 m) and both presets fly the square faster.
    speed_mps: float = 3.0
    # Above the target the reference rises by this much per metre, to speed_max_mps: in this model the
    # elevators only hold the nose down at speed, and the 0.1 kg light blimp climbs otherwise
    # (docs/environment.md, "PID baseline").
    descent_speed_gain: float = 0.5
    speed_max_mps: float = 5.0
    slow_down_radius_m: float = 20.0  # the reference falls linearly to 0 inside this planar distance
    # ... except while the altitude error exceeds this (m): the elevators need speed to climb or dive,
    # so the blimp circles at cruise speed until it is near the target's altitude (inf: off, the baseline)
    cruise_altitude_error_m: float = float("inf")
    thrust_feedforward: float = 0.2  # roughly what holds 2 m/s in calm air
    speed_p: float = 0.3
    speed_i: float = 0.1
    # thrust vectoring (when the preset's servo range allows it): climb-rate error -> vertical share of
    # the thrust, in units of full thrust (18.6 N); 0.05 is the 1 N that the nominal blimp is light at 50 m
    lift_p: float = 0.3
    lift_i: float = 0.3


@struct.dataclass
class PIDState:
    yaw_rate_integral: jax.Array
    climb_rate_integral: jax.Array
    speed_integral: jax.Array
    lift_integral: jax.Array


class PIDController:
    """Heading, altitude (through pitch) and speed loops driving the same actuators as the agent.

    Reads the true state (attitude, rates, GPS velocity), as the reference autopilot reads its
    estimator. Where the preset allows the thrust-vectoring servo ("full"), the climb-rate error
    also tilts the thrust vector up or down; on the "paper" preset the servo stays forward and
    altitude comes from pitch alone, which in this model only bites at speed (docs/environment.md,
    "PID baseline").
    """

    def __init__(self, config: EnvConfig | None = None, gains: PIDGains | None = None):
        self.config = config if config is not None else make_config("paper")
        self.gains = gains if gains is not None else PIDGains()
        servo = np.asarray(self.config.servo_range)
        self.vectoring = bool(servo[0] < servo[1])  # a fixed servo (the paper's) does not vector
        # the controller names of every tool: `pid` flies the paper preset, `pid-full` the full one
        self.name = "pid" if self.config.preset == "paper" else f"pid-{self.config.preset}"

    def init(self, blimp: BlimpState) -> PIDState:
        zero = jnp.zeros((), jnp.float32)
        return PIDState(zero, zero, zero, zero)

    def decide(self, carry: PIDState, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array) -> PIDState:
        return carry

    def tick(
        self, carry: PIDState, blimp: BlimpState, target_ned: jax.Array, command: jax.Array
    ) -> tuple[PIDState, jax.Array]:
        g, dt = self.gains, self.config.dt
        _, pitch, yaw = euler_from_quat(blimp.quaternion)
        velocity_ned = rotation_matrix(blimp.quaternion) @ blimp.velocity_body
        q_rps, r_rps = blimp.angular_velocity_body[1], blimp.angular_velocity_body[2]
        delta_ned = target_ned - blimp.position_ned
        planar_m = jnp.sqrt(delta_ned[0] ** 2 + delta_ned[1] ** 2 + 1e-12)
        # gains without the aim trace the program they traced before it existed (XLA fuses an added zero
        # differently, which moves batched flights by float rounding)
        if not isinstance(g.descent_aim_m, (int, float)) or g.descent_aim_m != 0.0:
            far = jnp.clip((planar_m - g.descent_aim_near_m) / g.descent_aim_span_m, 0.0, 1.0)
            low = (delta_ned[2] > 0.0) & (-target_ned[2] < g.descent_aim_below_m)
            delta_ned = delta_ned.at[2].add(-g.descent_aim_m * far * low)

        def pi(error, integral, p, i, limit):
            # Anti-windup: the integral term alone never exceeds `limit` (in output units).
            integral = jnp.clip(integral + error * dt, -limit / i, limit / i)
            return p * error + i * integral, integral

        # Heading: positive rudder yaws the nose left (negative r), hence the minus sign.
        # Turning raises the nose (the rudders' drag slows the blimp and the elevators lose authority),
        # so above the target the turn-rate limit shrinks, down to `descent_turn_share`, to let it descend.
        if self.vectoring:  # the servo descends without help from the turn rate or the speed
            yaw_rate_max = g.yaw_rate_max_rps
        else:
            # how far above the target, beyond the margin
            above_m = delta_ned[2] - g.descent_turn_margin_m
            yaw_rate_max = g.yaw_rate_max_rps * jnp.clip(
                1.0 - above_m / g.descent_turn_span_m, g.descent_turn_share, 1.0
            )
        heading_error = wrap_angle(jnp.arctan2(delta_ned[1], delta_ned[0]) - yaw)
        yaw_rate_ref = jnp.clip(g.heading_p * heading_error, -yaw_rate_max, yaw_rate_max)
        yaw_out, yaw_i = pi(yaw_rate_ref - r_rps, carry.yaw_rate_integral, g.yaw_rate_p, g.yaw_rate_i, 0.5)
        rudder = -yaw_out

        # Altitude: climb-rate reference, then pitch reference, then elevators (positive = nose up).
        altitude_error = -delta_ned[2]  # m, + = the target is above (NED z is down)
        climb_ref = jnp.clip(g.altitude_p * altitude_error, -g.climb_rate_max_mps, g.climb_rate_max_mps)
        climb_error = climb_ref + velocity_ned[2]  # reference minus the climb rate (NED: climb = -w)
        climb_out, climb_i = pi(
            climb_error, carry.climb_rate_integral, g.climb_rate_p, g.climb_rate_i, g.pitch_max_rad
        )
        pitch_ref = jnp.clip(climb_out, -g.pitch_max_rad, g.pitch_max_rad)
        elevator = jnp.clip(
            g.pitch_p * (pitch_ref - pitch) - g.pitch_rate_d * q_rps, -g.elevator_max, g.elevator_max
        )

        # Speed: ground speed along the heading, reference slowing near the target.
        if self.vectoring:
            cruise_mps = g.speed_mps
        else:
            cruise_mps = jnp.clip(
                g.speed_mps + g.descent_speed_gain * -altitude_error, g.speed_mps, g.speed_max_mps
            )
        slow_down = jnp.where(
            jnp.abs(delta_ned[2]) > g.cruise_altitude_error_m, 1.0, planar_m / g.slow_down_radius_m
        )
        speed_ref = cruise_mps * jnp.clip(slow_down, 0.0, 1.0)
        forward_mps = velocity_ned[0] * jnp.cos(yaw) + velocity_ned[1] * jnp.sin(yaw)
        speed_out, speed_i = pi(speed_ref - forward_mps, carry.speed_integral, g.speed_p, g.speed_i, 0.6)
        thrust = g.thrust_feedforward * speed_ref / g.speed_mps + speed_out

        lift_i = carry.lift_integral
        command = jnp.zeros(NUM_ACTUATORS, jnp.float32)
        if self.vectoring:
            # Forward and vertical demands in units of full thrust (thrust goes with command^2).
            vertical, lift_i = pi(climb_error, lift_i, g.lift_p, g.lift_i, 1.0)
            forward = jnp.maximum(thrust, 0.0) ** 2
            thrust = jnp.sqrt(jnp.sqrt(forward**2 + vertical**2 + 1e-12))
            command = command.at[SERVO].set(jnp.arctan2(vertical, forward + 1e-6) / (0.5 * jnp.pi))
        command = command.at[jnp.array([M0, M1])].set(thrust)
        command = command.at[jnp.array([F0, F1])].set(elevator)
        command = command.at[jnp.array([M2, F2, F3])].set(rudder)
        low, high = command_limits(self.config)
        return PIDState(yaw_i, climb_i, speed_i, lift_i), jnp.clip(command, low, high)


# The teacher's own gains: the baseline PID's, retuned for the random-target task, where a target
# may lie 95 m below or 100 m above the spawn (the baseline's were tuned on the square and hover
# tasks). It keeps cruise speed while the altitude error exceeds 5 m, since the elevators need speed
# to climb or dive and it would otherwise slow down over the target and float there; it asks for up
# to 3 m/s of climb or sink (1 before) at twice the altitude gain, pitches up to 30 deg (20 before),
# and turns at 30 % of its rate (55 % before) while far above the target. Measured on the main job's
# 1000 evaluation episodes: 93.3 % success against the baseline gains' 74.3 %, no band of target
# altitude under 67 % (26 % before); on 1000 other episodes 93.2 % against 75.6 %
# (docs/training.md, "The teacher").
TEACHER_GAINS = PIDGains(
    cruise_altitude_error_m=5.0,
    climb_rate_max_mps=3.0,
    altitude_p=0.3,
    pitch_max_rad=0.52,
    descent_turn_share=0.3,
)

# The teacher retuned again for the same task (`python -m train.qrdqn --teacher-gains swift`): a 4 m/s speed
# reference (3; the paper preset's thrust cap holds about 4), a yaw-rate limit of 0.15 rad/s (0.12), its
# cut over the target spread over 10 m of altitude (6), and a stiffer altitude loop (altitude gain 0.5 for
# 0.3, climb-rate gain 1.0 for 0.6). On the main job's 1000 evaluation episodes 97.1 % success against
# TEACHER_GAINS' 93.4 %, held 12.6 % against 9.3 %, every band of target altitude at 98-100 % but 0-25 m
# (81 %, 66 %); on 1000 other episodes 97.4 % against 92.8 % (docs/training.md, "The teacher").
SWIFT_TEACHER_GAINS = dataclasses.replace(
    TEACHER_GAINS,
    speed_mps=4.0,
    yaw_rate_max_rps=0.15,
    descent_turn_span_m=10.0,
    altitude_p=0.5,
    climb_rate_p=1.0,
)
# The swift teacher aiming 5 m above a target below it and less than 30 m above the ground while 40 m or
# more from it (planar; from 10 m in, its altitude): it flew low targets to their altitude first and then,
# out of time, circled them 15-50 m away. On the main job's 1000 evaluation episodes 98.6 % success against
# 97.1 %, the 0-25 m band 95 % (81 %), held 12.8 % (12.6 %); on 1000 other episodes 98.3 % against 97.4 %
# (docs/training.md, "The teacher"). The nominal tasks (at 50 m) fly as the swift teacher's.
SPHERE_TEACHER_GAINS = dataclasses.replace(SWIFT_TEACHER_GAINS, descent_aim_m=5.0)
# The sphere teacher slowing down from 50 m of planar distance (20): at cruise speed it circled every target
# about 26 m away, wider than its slow-down radius, so it never slowed; from 50 m it closes in at 1-2 m/s and
# stays near. On the main job's 1000 evaluation episodes 99.6 % success and held 50.5 % against 98.6 % and
# 12.8 %; on 1000 other episodes 99.0 % and 48.4 %. Slower, the elevators hold the light blimp down less: it
# hovers 3.6 m above the point (0.5 m) and flies the square in 127.7 s (120.0 s; docs/training.md).
HOLD_TEACHER_GAINS = dataclasses.replace(SPHERE_TEACHER_GAINS, slow_down_radius_m=50.0)
# the trainer's teacher, by `--teacher-gains` name
TEACHER_GAIN_SETS = {
    "teacher": TEACHER_GAINS,
    "swift": SWIFT_TEACHER_GAINS,
    "sphere": SPHERE_TEACHER_GAINS,
    "hold": HOLD_TEACHER_GAINS,
}
