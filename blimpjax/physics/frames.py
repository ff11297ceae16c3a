"""Quaternions (scalar first, body -> NED), rotations, Euler angles and NED <-> ENU."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def quat_from_euler(roll: jax.Array | float, pitch: jax.Array | float, yaw: jax.Array | float) -> jax.Array:
    """ZYX (yaw, pitch, roll) Euler angles in rad -> unit quaternion [w, x, y, z], body -> NED."""
    cr, sr = jnp.cos(0.5 * roll), jnp.sin(0.5 * roll)
    cp, sp = jnp.cos(0.5 * pitch), jnp.sin(0.5 * pitch)
    cy, sy = jnp.cos(0.5 * yaw), jnp.sin(0.5 * yaw)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    ).astype(jnp.float32)


def euler_from_quat(q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Unit quaternion [w, x, y, z] -> (roll, pitch, yaw) in rad, ZYX convention."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = jnp.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def rotation_matrix(q: jax.Array) -> jax.Array:
    """Rotation matrix R (3, 3) with v_ned = R @ v_body for the quaternion [w, x, y, z]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def body_to_ned(q: jax.Array, v_body: jax.Array) -> jax.Array:
    return rotation_matrix(q) @ v_body


def ned_to_body(q: jax.Array, v_ned: jax.Array) -> jax.Array:
    return rotation_matrix(q).T @ v_ned


# World ENU (x east, y north, z up) is only for tasks and plots; NED lives inside.
# numpy: safe to import under jit
_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=np.float32)


def ned_to_enu(v_ned: jax.Array) -> jax.Array:
    """Position or velocity NED -> ENU (the map is its own inverse)."""
    return jnp.asarray(v_ned) @ _NED_ENU.T


def enu_to_ned(v_enu: jax.Array) -> jax.Array:
    """Position or velocity ENU -> NED."""
    return jnp.asarray(v_enu) @ _NED_ENU.T


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Wrap an angle in rad to [-pi, pi)."""
    return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi
