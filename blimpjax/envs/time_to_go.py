"""A time to go: how many seconds a blimp at this state still needs to be inside the success sphere.

The planner (`blimpjax.control.planner`) pays it along its sequences, and the task reward
(`EnvConfig.w_time_to_go`, docs/environment.md "Rewards") shapes with it as a potential,
`gamma * phi(s') - phi(s)` with `phi = -time to go`. It is privileged: it reads the episode's
buoyancy and trim mass (which way the blimp drifts), which no agent observes; in the reward only the
simulator computes it.

The time to go is the slower of the planar distance at `cruise_mps` and the altitude error at
`descent_mps` (above the target) or `climb_mps` (below), scaled by the share of the 3-D distance that
lies outside the success radius (0 inside the sphere). Where the altitude must change against the
blimp's own drift (a light blimp above the target, a heavy one below it) it adds `spin_up_s` times the
share of cruise speed the blimp has yet to gain: the paper's actuators climb or descend against their
drift only at speed.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from blimpjax.physics.dynamics import BlimpState
from blimpjax.physics.params import BlimpParams, neutral_structure_mass


@dataclasses.dataclass(frozen=True)
class Speeds:
    """The rates of the time to go (the paper preset's own, docs/physics.md)."""

    cruise_mps: float = 4.0  # planar speed: the paper preset's cruise at its thrust cap
    descent_mps: float = 0.9  # descent rate (the paper preset's best is 0.96 m/s)
    climb_mps: float = 1.5  # climb rate
    spin_up_s: float = 60.0  # against the drift, times the share of cruise speed still to gain


def time_to_go_s(
    blimp: BlimpState,
    params: BlimpParams,
    target_ned: jax.Array,
    success_radius_m: jax.Array | float,
    speeds: Speeds = Speeds(),
) -> tuple[jax.Array, jax.Array]:
    """(the time to go in s, the distance as a share of the success radius, at most 1) of one blimp."""
    delta_ned = target_ned - blimp.position_ned
    distance = jnp.sqrt(jnp.sum(delta_ned**2))
    altitude = delta_ned[2]  # + = above the target (NED: the target lies deeper)
    planar = jnp.sqrt(jnp.maximum(distance**2 - altitude**2, 0.0))
    vertical = jnp.abs(altitude) / jnp.where(altitude > 0, speeds.descent_mps, speeds.climb_mps)
    light = neutral_structure_mass(params, -blimp.position_ned[2]) > params.structure_mass_kg
    against = jnp.where(altitude > 0, light, ~light) & (jnp.abs(altitude) > success_radius_m)
    slow = jnp.clip(1.0 - blimp.velocity_body[0] / speeds.cruise_mps, 0.0, 1.0)
    vertical = vertical + jnp.where(against, speeds.spin_up_s * slow, 0.0)
    slowest = jnp.maximum(planar / speeds.cruise_mps, vertical)
    outside = jnp.maximum(distance - success_radius_m, 0.0) / jnp.maximum(distance, 1e-3)
    return slowest * outside, jnp.minimum(distance / success_radius_m, 1.0)
