"""The trainer's teacher: the cascaded PID (`blimpjax.control.controllers.PIDController`) with its own gains,
flying the agent's own discrete actions, one per 0.5 s step.

`train.qrdqn --teacher-share` flies a share of its envs with it; `python -m eval.score.success teacher`
flies `TeacherController`; the planner (`blimpjax.control.planner`) starts its search from its plan.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from blimpjax.control.controllers import IncrementController
from blimpjax.envs.actions import action_toward
from blimpjax.envs.pid import TEACHER_GAINS as TEACHER_GAINS
from blimpjax.envs.pid import PIDController, PIDGains, PIDState
from blimpjax.physics.dynamics import F0, F2, M0, SERVO


def teacher_action(
    pid: PIDController, pid_state: PIDState, blimp: Any, target_ned: jax.Array
) -> tuple[jax.Array, PIDState]:
    """One env's discrete action toward the PID's command (IDLE 0, THRUST+- 1/2, NOSE_UP/DOWN 3/4,
    NOSE_LEFT/RIGHT 5/6, and on the full preset SERVO+- 7/8, as `env.action_table`), and the PID's
    new state: the channel furthest from the PID's command, in units of one step's change of its
    action (`pid.config`'s increments over one 0.5 s step), moves; IDLE once every channel is within
    half a step of it. The servo is a channel only where the PID vectors the thrust (full preset)."""
    index, step = _action_channels(pid.config, servo=pid.vectoring)
    pid_state, want = pid.tick(pid_state, blimp, target_ned, blimp.actuators)
    return action_toward(want[index] - blimp.actuators[index], step), pid_state


def residual_teacher_action(config: Any, correction: jax.Array) -> jax.Array:
    """A residual env's teacher (`EnvConfig.residual` "pid"): the PID alone, i.e. the discrete action that
    steers the correction (8,) back to zero on the channel furthest from it (`action_toward`; the servo
    only on the full preset), IDLE once it is within half a step."""
    index, step = _action_channels(config, servo=config.preset == "full")
    return action_toward(-correction[index], step)


def _action_channels(config: Any, servo: bool) -> tuple[jax.Array, jax.Array]:
    """The actuators the discrete actions move, in `action_toward`'s order (thrust, elevator, rudder, and
    the servo where it moves), and one policy step's change of each (`config`'s increments)."""
    channels = [M0, F0, F2] + ([SERVO] if servo else [])
    increments = [config.thrust_increment, config.fin_increment, config.fin_increment]
    increments += [config.servo_increment] if servo else []
    per_step = config.ticks_per_step if config.increment_per_tick else 1
    return jnp.array(channels), per_step * jnp.stack(increments)


class TeacherController(IncrementController):
    """The teacher as a tick controller (`python -m eval.score.success teacher`): the trainer's teacher
    envs fly exactly this, one `teacher_action` per 0.5 s step through the env's increments."""

    def __init__(self, config: Any, gains: PIDGains = TEACHER_GAINS, name: str = "teacher") -> None:
        self.config = config
        self.name = name
        self.pid = PIDController(config, gains)

    def init_decider(self, blimp: Any) -> PIDState:
        return self.pid.init(blimp)

    def choose(
        self, decider: PIDState, obs: jax.Array, blimp: Any, target_ned: jax.Array
    ) -> tuple[jax.Array, PIDState]:
        return teacher_action(self.pid, decider, blimp, target_ned)
