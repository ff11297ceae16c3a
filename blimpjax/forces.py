"""External forces and moments in body axes about the CV (model spec, 'Forces').

The hot path of the simulator. It is written on scalar components (a vector is a tuple of
three arrays) rather than on small arrays: under `vmap` every line is then an elementwise
operation on a batch, XLA fuses the whole tick into a few loops, and no batched 3x3 matrix
product leaves the fusion. Every aerodynamic term uses the air-relative velocity `v_r`; safe
norms keep values and gradients finite at zero airspeed.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from blimpjax.params import BlimpParams

_EPS = 1e-6
# 16-point Gauss-Legendre nodes and weights on [-1, 1] for strip theory along the hull.
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)
_NODES = jnp.asarray(_GL_NODES, jnp.float32)
_RADIUS_WEIGHTS = jnp.asarray(_GL_WEIGHTS * np.sqrt(1.0 - _GL_NODES**2), jnp.float32)  # w_k R(x_k) / b


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def add(*vectors):
    return tuple(sum(c) for c in zip(*vectors))


def scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def components(x) -> tuple:
    """An array (..., 3) -> a tuple of its three components."""
    return (x[..., 0], x[..., 1], x[..., 2])


def restoring_forces(params: BlimpParams, rho_air, rho_helium, down_body):
    """Gas lift up at the CV, weight of structure + trim down at their CG (gas not weighed twice)."""
    g = params.gravity_mps2
    lift_n = params.buoyancy * (rho_air - rho_helium) * params.hull_volume_m3 * g
    weight_n = (params.structure_mass_kg + params.trim_mass) * g
    cg, trim = components(params.cg_body_m), components(params.trim_position_m)
    weighed_moment = add(scale(params.structure_mass_kg * g, cg), scale(params.trim_mass * g, trim))  # sum(m g r)
    force = scale(weight_n - lift_n, down_body)
    moment = cross(weighed_moment, down_body)
    return force, moment


def hull_forces(params: BlimpParams, rho_air, v_r, w):
    """Axial drag, strip-theory cross-flow drag (heave/sway force, pitch/yaw damping), linear damping."""
    u_r = v_r[0]
    axial_area = params.hull_axial_cd * params.hull_volume_m3 ** (2.0 / 3.0) + params.parasitic_area_m2
    x_force = -0.5 * rho_air * axial_area * jnp.sqrt(u_r * u_r + _EPS) * u_r

    a = 0.5 * params.hull_length_m
    b = 0.5 * params.hull_diameter_m
    # Force per metre -1/2 rho eta C_DC 2R(x) |v_perp| v_perp at station x, times the weight a w_k.
    base = -rho_air * params.hull_crossflow_efficiency * params.hull_crossflow_cd * a * b
    x = a * _NODES
    coeff = base[..., None] * _RADIUS_WEIGHTS
    vy = v_r[1][..., None] + w[2][..., None] * x
    vz = v_r[2][..., None] - w[1][..., None] * x
    c = coeff * jnp.sqrt(vy * vy + vz * vz + _EPS)
    fy, fz = jnp.sum(c * vy, -1), jnp.sum(c * vz, -1)
    pitch, yaw = -jnp.sum(x * c * vz, -1), jnp.sum(x * c * vy, -1)
    force = (x_force, fy, fz)
    moment = (-params.roll_damping * w[0], pitch - params.pitch_yaw_damping * w[1], yaw - params.pitch_yaw_damping * w[2])
    return force, moment


def fin_force(params: BlimpParams, rho_air, axial, normal, deflection_rad):
    """Axial and normal force of one fin from its in-plane velocity (axial, normal).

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


def fin_positions(params: BlimpParams):
    """Aerodynamic centres of the left, right, top and bottom fins, FRD."""
    x, d = params.fin_x_m, params.fin_offset_m
    zero = 0.0 * x
    return ((x, -d, zero), (x, d, zero), (x, zero, -d), (x, zero, d))


def actuator_forces(params: BlimpParams, rho_air, actuators, v_r, w):
    """Fins (+f0/f1 nose up, +f2/f3 nose left), main motors (+s vectors up), tail motor (+m2 nose left)."""
    force, moment = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for i, r in enumerate(fin_positions(params)):
        local = add(v_r, cross(w, r))
        deflection = actuators[4 + i] * params.fin_max_deflection_rad
        # Left/right fins are horizontal (normal z), top/bottom vertical (normal y): positive
        # deflection pushes the tail down (nose up) or to the right (nose left).
        if i < 2:
            fx, fz = fin_force(params, rho_air, local[0], local[2], deflection)
            f = (fx, 0.0 * fx, fz)
        else:
            fx, fy = fin_force(params, rho_air, local[0], local[1], deflection)
            f = (fx, fy, 0.0 * fx)
        force, moment = add(force, f), add(moment, cross(r, f))

    mu = actuators[3] * params.servo_max_rad
    cos_mu, sin_mu = jnp.cos(mu), jnp.sin(mu)
    rx, ry, rz = components(params.motor_position_m)
    for i, side in enumerate((-1.0, 1.0)):  # m0 left (-y), m1 right (+y)
        speed = actuators[i] * params.motor_max_speed_rad_s
        thrust = params.motor_constant * params.motor_thrust_coeff * speed * jnp.abs(speed)
        f = (thrust * cos_mu, 0.0 * thrust, -thrust * sin_mu)  # s = 0 forward, s = +1 straight up
        force, moment = add(force, f), add(moment, cross((rx, side * ry, rz), f))

    m2 = actuators[2]
    tail = params.motor_constant * params.tail_motor_max_thrust_n * m2 * jnp.abs(m2)
    f = (0.0 * tail, tail, 0.0 * tail)
    force, moment = add(force, f), add(moment, cross(components(params.tail_motor_position_m), f))
    return force, moment
