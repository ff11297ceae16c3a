"""The agent's actions: the paper's table of discrete command changes, the continuous basis, and the
actuator command limits of each preset (docs/environment.md, "Actions")."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from blimpjax.envs.config import EnvConfig
from blimpjax.physics import dynamics
from blimpjax.physics.dynamics import M0, M1, SERVO

ACTION_NAMES = (
    "IDLE",
    "THRUST+",
    "THRUST-",
    "NOSE_UP",
    "NOSE_DOWN",
    "NOSE_LEFT",
    "NOSE_RIGHT",
    "SERVO+",
    "SERVO-",
)


def action_table(config: EnvConfig) -> jax.Array:
    """(num_actions, 8) command change per tick for each discrete action (paper Table of actions)."""
    t, f, s = config.thrust_increment, config.fin_increment, config.servo_increment
    z = jnp.zeros_like(t)

    def row(m0=z, m1=z, m2=z, sv=z, f0=z, f1=z, f2=z, f3=z):
        return jnp.stack([m0, m1, m2, sv, f0, f1, f2, f3])

    rows = [
        row(),
        row(m0=t, m1=t),
        row(m0=-t, m1=-t),
        row(f0=f, f1=f),
        row(f0=-f, f1=-f),
        row(m2=f, f2=f, f3=f),
        row(m2=-f, f2=-f, f3=-f),
    ]
    if config.preset == "full":
        rows += [row(sv=s), row(sv=-s)]
    return jnp.stack(rows)


def action_toward(error: jax.Array, step: jax.Array) -> jax.Array:
    """The discrete action toward a goal on the paper's three channels (thrust m0, elevator f0, rudder
    f2): `error` (3,) is goal minus current and `step` (3,) one policy step's change of each. The
    channel furthest from its goal in steps moves (THRUST+- 1/2, NOSE_UP/DOWN 3/4, NOSE_LEFT/RIGHT
    5/6, as `action_table`); IDLE (0) once every channel is within half a step. int32."""
    scaled = jnp.abs(error) / step
    channel = jnp.argmax(scaled)
    action = 1 + 2 * channel + (error[channel] < 0)  # up: 1, 3, 5; down: 2, 4, 6
    return jnp.where(scaled[channel] < 0.5, 0, action).astype(jnp.int32)


def continuous_basis(config: EnvConfig) -> jax.Array:
    """(k, 8): command change per tick for a continuous action of +1 on each channel."""
    table = action_table(config)
    channels = [table[1], table[3], table[5]]  # thrust, nose up, nose left
    if config.preset == "full":
        channels.append(table[7])  # servo
    return jnp.stack(channels)


def command_delta(config: EnvConfig, action: jax.Array) -> jax.Array:
    """(8,) command change per tick for an action: a row of the action table, or continuous rates times the
    basis."""
    if config.continuous:
        return jnp.clip(action, -1.0, 1.0) @ continuous_basis(config)
    return action_table(config)[action]


def command_limits(config: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """Lower and upper bound of each of the 8 actuator commands under the preset."""
    one = jnp.ones(8)
    low = (
        -one.at[M0]
        .set(-config.thrust_range[0])
        .at[M1]
        .set(-config.thrust_range[0])
        .at[SERVO]
        .set(-config.servo_range[0])
    )
    high = (
        one.at[M0]
        .set(config.thrust_range[1])
        .at[M1]
        .set(config.thrust_range[1])
        .at[SERVO]
        .set(config.servo_range[1])
    )
    return low, high


def idle_command(config: EnvConfig) -> jax.Array:
    """The command an episode starts from: zero, clipped to the preset (the paper's servo at its fixed
    angle)."""
    low, high = command_limits(config)
    return jnp.clip(jnp.zeros(dynamics.NUM_ACTUATORS, jnp.float32), low, high)
