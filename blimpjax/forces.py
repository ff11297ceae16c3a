"""External forces and moments in body axes about the CV (model spec, 'Forces').

Each function returns `(force, moment)`, two (3,) arrays. Every aerodynamic term uses the
air-relative velocity `v_r`; safe norms keep values and gradients finite at zero airspeed.
Cross products are written out (jnp.cross lowers to gathers), so that a batched tick stays
inside XLA's elementwise fusions on CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.params import BlimpParams

_EPS = 1e-6
# 16-point Gauss-Legendre nodes and weights on [-1, 1] for strip theory along the hull.
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)
# Module constants are numpy, not jax, arrays: a jnp call at import time would be staged into
# (and leak out of) whatever trace is active when the module is first imported inside a jit.
_NODES = _GL_NODES.astype(np.float32)
_RADIUS_WEIGHTS = (_GL_WEIGHTS * np.sqrt(1.0 - _GL_NODES**2)).astype(np.float32)  # w_k R(x_k) / b
_MIRROR_Y = np.array([1.0, -1.0, 1.0], np.float32)


def cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product over the last axis, written out (jnp.cross lowers to gathers)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def restoring_forces(params: BlimpParams, rho_air, rho_helium, down_body):
    """Gas lift up at the CV, weight of structure + trim down at their CG (gas not weighed twice)."""
    g = params.gravity_mps2
    lift_n = params.buoyancy * (rho_air - rho_helium) * params.hull_volume_m3 * g
    weight_n = (params.structure_mass_kg + params.trim_mass) * g
    weighed_moment = g * (params.structure_mass_kg * params.cg_body_m + params.trim_mass * params.trim_position_m)
    return (weight_n - lift_n) * down_body, cross(weighed_moment, down_body)


def hull_forces(params: BlimpParams, rho_air, v_r, w):
    """Axial drag, strip-theory cross-flow drag (heave/sway force, pitch/yaw damping), linear damping."""
    u_r = v_r[0]
    axial_area = params.hull_axial_cd * params.hull_volume_m3 ** (2.0 / 3.0) + params.parasitic_area_m2
    x_force = -0.5 * rho_air * axial_area * jnp.sqrt(u_r * u_r + _EPS) * u_r

    a = 0.5 * params.hull_length_m
    b = 0.5 * params.hull_diameter_m
    # Force per metre -1/2 rho eta C_DC 2R(x) |v_perp| v_perp at station x, times the weight a w_k.
    coeff = -rho_air * params.hull_crossflow_efficiency * params.hull_crossflow_cd * a * b * _RADIUS_WEIGHTS
    x = a * _NODES
    vy = v_r[1] + w[2] * x
    vz = v_r[2] - w[1] * x
    c = coeff * jnp.sqrt(vy * vy + vz * vz + _EPS)
    fy, fz = c * vy, c * vz
    force = jnp.stack([x_force, jnp.sum(fy), jnp.sum(fz)])
    damping = jnp.stack([params.roll_damping, params.pitch_yaw_damping, params.pitch_yaw_damping])
    moment = jnp.stack([0.0 * x_force, -jnp.sum(x * fz), jnp.sum(x * fy)]) - damping * w
    return force, moment


def fin_force(params: BlimpParams, rho_air, axial, normal, deflection_rad):
    """Axial and normal force of a fin from its in-plane velocity (axial, normal).

    Positive deflection makes a force along +normal; the effective angle is clipped at stall;
    forces scale with the local dynamic pressure, so they vanish at zero airspeed.
    """
    speed_sq = axial * axial + normal * normal + _EPS
    speed = jnp.sqrt(speed_sq)
    alpha = jnp.arctan2(normal, jnp.sqrt(axial * axial + _EPS))
    alpha_eff = jnp.clip(alpha - params.flap_effectiveness * deflection_rad, -params.fin_stall_rad, params.fin_stall_rad)
    c_n = params.fin_lift_slope * alpha_eff
    c_d = params.fin_cd0 + params.fin_induced_k * c_n * c_n
    half_rho_s = 0.5 * rho_air * params.fin_area_m2
    normal_force = -half_rho_s * (speed_sq * c_n + c_d * speed * normal)
    axial_force = -half_rho_s * c_d * speed * axial
    return axial_force, normal_force


def fin_positions(params: BlimpParams) -> jax.Array:
    """Aerodynamic centres of the left, right, top and bottom fins, FRD (4, 3)."""
    x, d = params.fin_x_m, params.fin_offset_m
    zero = 0.0 * x
    return jnp.stack([jnp.stack([x, -d, zero]), jnp.stack([x, d, zero]), jnp.stack([x, zero, -d]), jnp.stack([x, zero, d])])


def actuator_forces(params: BlimpParams, rho_air, actuators, v_r, w):
    """Fins (+f0/f1 nose up, +f2/f3 nose left), main motors (+s vectors up), tail motor (+m2 nose left)."""
    fin_r = fin_positions(params)
    local = v_r + cross(w, fin_r)  # (4, 3)
    deflection = actuators[4:] * params.fin_max_deflection_rad
    # Left/right fins are horizontal (normal z), top/bottom vertical (normal y): positive
    # deflection pushes the tail down (nose up) or to the right (nose left). One call, 4 fins.
    normal_velocity = jnp.concatenate([local[:2, 2], local[2:, 1]])
    fx, fn = fin_force(params, rho_air, local[:, 0], normal_velocity, deflection)
    zero2 = jnp.zeros(2)
    fin_f = jnp.stack([fx, jnp.concatenate([zero2, fn[2:]]), jnp.concatenate([fn[:2], zero2])], axis=-1)

    speed = actuators[:2] * params.motor_max_speed_rad_s
    thrust = params.motor_constant * params.motor_thrust_coeff * speed * jnp.abs(speed)  # m0 left, m1 right
    mu = actuators[3] * params.servo_max_rad
    direction = jnp.stack([jnp.cos(mu), 0.0 * mu, -jnp.sin(mu)])  # s = 0 forward, s = +1 straight up
    motor_f = thrust[:, None] * direction
    motor_r = jnp.stack([params.motor_position_m * _MIRROR_Y, params.motor_position_m])

    m2 = actuators[2]
    tail = params.motor_constant * params.tail_motor_max_thrust_n * m2 * jnp.abs(m2)
    tail_f = jnp.stack([0.0 * tail, tail, 0.0 * tail])

    force = jnp.sum(fin_f, 0) + jnp.sum(motor_f, 0) + tail_f
    moment = jnp.sum(cross(fin_r, fin_f), 0) + jnp.sum(cross(motor_r, motor_f), 0) + cross(params.tail_motor_position_m, tail_f)
    return force, moment
