"""The trainer's teacher: the cascaded PID (`blimpjax.controllers.PIDController`) with its own gains,
flying the agent's own discrete actions, one per 0.5 s step.

`train.qrdqn --teacher-share` flies a share of its envs with it; `python -m eval.success teacher`
flies `TeacherController`; the planner (`blimpjax.planner`) starts its search from its plan.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from blimpjax.controllers import IncrementController, PIDController, PIDGains, PIDState
from blimpjax.dynamics import F0, F2, M0, SERVO
from blimpjax.env import action_toward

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


def teacher_action(
    pid: PIDController, pid_state: PIDState, blimp: Any, target_ned: jax.Array
) -> tuple[jax.Array, PIDState]:
    """One env's discrete action toward the PID's command (IDLE 0, THRUST+- 1/2, NOSE_UP/DOWN 3/4,
    NOSE_LEFT/RIGHT 5/6, and on the full preset SERVO+- 7/8, as `env.action_table`), and the PID's
    new state: the channel furthest from the PID's command, in units of one step's change of its
    action (`pid.config`'s increments over one 0.5 s step), moves; IDLE once every channel is within
    half a step of it. The servo is a channel only where the PID vectors the thrust (full preset)."""
    cfg = pid.config
    channels = [M0, F0, F2] + ([SERVO] if pid.vectoring else [])
    increments = [cfg.thrust_increment, cfg.fin_increment, cfg.fin_increment]
    increments += [cfg.servo_increment] if pid.vectoring else []
    pid_state, want = pid.tick(pid_state, blimp, target_ned, blimp.actuators)
    index = jnp.array(channels)
    error = want[index] - blimp.actuators[index]
    per_step = cfg.ticks_per_step if cfg.increment_per_tick else 1
    return action_toward(error, per_step * jnp.stack(increments)), pid_state


def residual_teacher_action(config: Any, correction: jax.Array) -> jax.Array:
    """A residual env's teacher (`EnvConfig.residual` "pid"): the PID alone, i.e. the discrete action that
    steers the correction (8,) back to zero on the channel furthest from it (`action_toward`; the servo
    only on the full preset), IDLE once it is within half a step."""
    channels = [M0, F0, F2] + ([SERVO] if config.preset == "full" else [])
    increments = [config.thrust_increment, config.fin_increment, config.fin_increment]
    increments += [config.servo_increment] if config.preset == "full" else []
    per_step = config.ticks_per_step if config.increment_per_tick else 1
    return action_toward(-correction[jnp.array(channels)], per_step * jnp.stack(increments))


class TeacherController(IncrementController):
    """The teacher as a tick controller (`python -m eval.success teacher`): the trainer's teacher
    envs fly exactly this, one `teacher_action` per 0.5 s step through the env's increments."""

    def __init__(self, config: Any, gains: PIDGains = TEACHER_GAINS) -> None:
        self.config = config
        self.name = "teacher"
        self.pid = PIDController(config, gains)

    def init_decider(self, blimp: Any) -> PIDState:
        return self.pid.init(blimp)

    def choose(
        self, decider: PIDState, obs: jax.Array, blimp: Any, target_ned: jax.Array
    ) -> tuple[jax.Array, PIDState]:
        return teacher_action(self.pid, decider, blimp, target_ned)
