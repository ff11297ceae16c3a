"""External forces and moments in body axes about the CV (model spec, 'Forces').

Each function returns `(force, moment)`, two (3,) arrays. Every aerodynamic term uses the
air-relative velocity `v_r`; safe norms keep values and gradients finite at zero airspeed.

Layout: components first. A vector is (3,), the fins' points (3, 8), and a batch of blimps
adds *trailing* axes ((3, n), (3, 8, n); `dynamics.step`'s batching rule lays it out so):
every component is then a contiguous row that XLA on CPU vectorises, where a leading batch
axis made each 3-vector an unvectorisable minor axis of 3 (docs/history.md, "The throughput work"). So the
code indexes components with `v[0]`, sums over axis 0 (stations) or 1 (fins, motors), and shapes
its constants with `_col`. Cross products are written out (jnp.cross lowers to gathers).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.physics.params import BlimpParams

_EPS = 1e-6
# 16-point Gauss-Legendre nodes and weights on [-1, 1] for strip theory along the hull.
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)
# Module constants are numpy, not jax, arrays: a jnp call at import time would be staged into
# (and leak out of) whatever trace is active when the module is first imported inside a jit.
_NODES = _GL_NODES.astype(np.float32)
_RADIUS_WEIGHTS = (_GL_WEIGHTS * np.sqrt(1.0 - _GL_NODES**2)).astype(np.float32)  # w_k R(x_k) / b
_MIRROR_Y = np.array([1.0, -1.0, 1.0], np.float32)


def _col(c: np.ndarray, like) -> np.ndarray:
    """Constant `c` shaped to broadcast over the trailing batch axes of `like` (none for one blimp)."""
    return c.reshape(c.shape + (1,) * jnp.ndim(like))


def cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product over the first (component) axis, written out (jnp.cross lowers to gathers)."""
    a0, a1, a2 = a[0], a[1], a[2]
    b0, b1, b2 = b[0], b[1], b[2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """`arctan2` in vectorisable arithmetic: as accurate as `jnp.arctan2` in float32 (max error
    2.7e-7 rad against float64 over magnitudes 1e-6 to 1e3, where jnp's is 2.4e-7), 17x cheaper
    on CPU, where XLA lowers `jnp.arctan2` to a scalar call per element (37% of a tick's time in
    the profile, docs/performance.md). Octant reduction, then Cephes' atanf polynomial on
    [0, tan(pi/8)] after the pi/4 shift. atan2(0, 0) = 0; a zero y counts as positive."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    t = jnp.minimum(ax, ay) / jnp.maximum(jnp.maximum(ax, ay), 1e-30)  # in [0, 1]
    shifted = t > 0.41421356237309503  # tan(pi/8): atan t = pi/4 + atan((t - 1) / (t + 1))
    t = jnp.where(shifted, (t - 1.0) / (t + 1.0), t)
    z = t * t
    r = (
        ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    ) * z * t + t
    r = jnp.where(shifted, r + 0.25 * np.pi, r)
    r = jnp.where(ay > ax, 0.5 * np.pi - r, r)
    r = jnp.where(x < 0.0, np.pi - r, r)
    return jnp.where(y < 0.0, -r, r)


def restoring_forces(params: BlimpParams, rho_air, rho_helium, down_body):
    """Gas lift up at the CV, weight of structure + trim down at their CG (gas not weighed twice)."""
    g = params.gravity_mps2
    lift_n = params.buoyancy * (rho_air - rho_helium) * params.hull_volume_m3 * g
    weight_n = (params.structure_mass_kg + params.trim_mass) * g
    weighed_moment = g * (
        params.structure_mass_kg * params.cg_body_m + params.trim_mass * params.trim_position_m
    )
    return (weight_n - lift_n) * down_body, cross(weighed_moment, down_body)


def lift_coefficient(alpha: jax.Array, slope: jax.Array, stall_rad: jax.Array) -> jax.Array:
    """c_L of a lift segment (ref sim LiftDrag): `slope * alpha` up to the stall, then falling
    linearly to 0 at 90 deg (not clipped: a surface past stall keeps part of its force), 0 beyond."""
    a = jnp.abs(alpha)
    peak = slope * stall_rad
    post_stall = jnp.maximum(peak * (0.5 * np.pi - a) / (0.5 * np.pi - stall_rad), 0.0)
    return jnp.sign(alpha) * jnp.where(a <= stall_rad, slope * a, post_stall)


def drag_coefficient(
    alpha: jax.Array, cd0: jax.Array, cd_stall: jax.Array, cd90: jax.Array, stall_rad: jax.Array
) -> jax.Array:
    """c_D of a lift segment (ref sim cw0, cw1, cw2): linear in |alpha| from cd0 at 0 to cd_stall at
    the stall, then to cd90 at 90 deg (and held there)."""
    a = jnp.minimum(jnp.abs(alpha), 0.5 * np.pi)
    before = cd0 + (cd_stall - cd0) * a / stall_rad
    after = cd_stall + (cd90 - cd_stall) * (a - stall_rad) / (0.5 * np.pi - stall_rad)
    return jnp.where(a <= stall_rad, before, after)


def surface_force(rho_air, axial, normal, deflection_rad, area_m2, slope, stall_rad, cd0, cd_stall, cd90):
    """Axial and normal force of a flat lift segment from its in-plane air-relative velocity.

    The angle of attack is `atan2(normal, |axial|)` (reverse flow folds back into +-90 deg, as
    in the reference); a deflection `delta` makes it `alpha - delta`, so a positive deflection
    pushes along +normal. Lift acts perpendicular to the local velocity, drag against it; both
    scale with the dynamic pressure, so they vanish at zero airspeed.
    """
    speed = jnp.sqrt(axial * axial + normal * normal + _EPS)
    abs_axial = jnp.sqrt(axial * axial + _EPS)
    alpha = atan2(normal, abs_axial) - deflection_rad
    c_l = lift_coefficient(alpha, slope, stall_rad)
    c_d = drag_coefficient(alpha, cd0, cd_stall, cd90, stall_rad)
    half_rho_s_v = 0.5 * rho_air * area_m2 * speed
    # Unit lift direction (axial, normal) = (sign(axial) normal, -|axial|) / speed.
    axial_force = half_rho_s_v * (c_l * normal * axial / abs_axial - c_d * axial)
    normal_force = -half_rho_s_v * (c_l * abs_axial + c_d * normal)
    return axial_force, normal_force


def hull_stations(count: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes on [-1, 1] and their weights times R(x) / b for `count` strip-theory
    stations along the hull (16, the default, as the module's constants)."""
    if count == 16:
        return _NODES, _RADIUS_WEIGHTS
    nodes, weights = np.polynomial.legendre.leggauss(count)
    return nodes.astype(np.float32), (weights * np.sqrt(1.0 - nodes**2)).astype(np.float32)


def hull_forces(params: BlimpParams, rho_air, v_r, w, stations: int = 16):
    """Axial drag, hull lift segments, strip-theory cross-flow drag (at `stations` Gauss-Legendre
    stations) and linear rotational damping."""
    station_nodes, radius_weights = hull_stations(stations)
    u_r = v_r[0]
    frontal_m2 = 0.25 * np.pi * params.hull_diameter_m**2
    axial_area = params.hull_axial_cd * frontal_m2 + params.parasitic_area_m2
    x_force = -0.5 * rho_air * axial_area * jnp.sqrt(u_r * u_r + _EPS) * u_r

    # Lift segments, radially symmetric, in slender-body form: a force normal to the hull axis,
    # against the local cross-flow (v_r + r x, w_r - q x), of c(alpha) q S with the reference's
    # lift curve; no axial part (the axial drag and the cross-flow drag are their own terms).
    x_lift = params.hull_lift_x_m
    ly = v_r[1] + w[2] * x_lift
    lz = v_r[2] - w[1] * x_lift
    cross_sq = ly * ly + lz * lz + _EPS
    alpha = atan2(jnp.sqrt(cross_sq), jnp.sqrt(u_r * u_r + _EPS))
    c_n = lift_coefficient(alpha, params.hull_lift_slope, params.hull_lift_stall_rad)
    # -1/2 rho S c_n |V|^2 along -(ly, lz) / |cross|, with |V|^2 / |cross| = sqrt(u^2 + cross^2) / sin(alpha).
    per_velocity = (
        -0.5 * rho_air * params.hull_lift_area_m2 * c_n * (u_r * u_r + cross_sq) / jnp.sqrt(cross_sq)
    )
    lift_y, lift_z = per_velocity * ly, per_velocity * lz

    a = 0.5 * params.hull_length_m
    b = 0.5 * params.hull_diameter_m
    # Force per metre -1/2 rho eta C_DC 2R(x) |v_perp| v_perp at station x, times the weight a w_k.
    coeff = (
        -rho_air
        * params.hull_crossflow_efficiency
        * params.hull_crossflow_cd
        * a
        * b
        * _col(radius_weights, a)
    )
    x = a * _col(station_nodes, a)
    vy = v_r[1] + w[2] * x
    vz = v_r[2] - w[1] * x
    c = coeff * jnp.sqrt(vy * vy + vz * vz + _EPS)
    fy, fz = c * vy, c * vz
    force = jnp.stack([x_force, jnp.sum(fy, 0) + jnp.sum(lift_y, 0), jnp.sum(fz, 0) + jnp.sum(lift_z, 0)])
    damping = jnp.stack([params.roll_damping, params.pitch_yaw_damping, params.pitch_yaw_damping])
    pitch = -jnp.sum(x * fz, 0) - jnp.sum(x_lift * lift_z, 0)
    yaw = jnp.sum(x * fy, 0) + jnp.sum(x_lift * lift_y, 0)
    moment = jnp.stack([0.0 * x_force, pitch, yaw]) - damping * w
    return force, moment


def fin_positions(params: BlimpParams) -> jax.Array:
    """Lift-segment points of the fins, FRD (3, 8): fixed parts (left, right, top, bottom), then flaps."""
    d, fixed, flap = params.fin_offset_m, params.fin_fixed_x_m, params.fin_flap_x_m
    zero = 0.0 * d
    xs = [fixed] * 4 + [flap] * 4
    ys = [-d, d, zero, zero] * 2
    zs = [zero, zero, -d, d] * 2
    return jnp.stack([jnp.stack(xs), jnp.stack(ys), jnp.stack(zs)])


def actuator_forces(params: BlimpParams, rho_air, actuators, v_r, w):
    """Fins (+f0/f1 nose up, +f2/f3 nose left), main motors (+s vectors up), tail motor (+m2 nose left)."""
    fin_r = fin_positions(params)  # (3, 8)
    local = v_r[:, None] + cross(w[:, None], fin_r)
    # Left/right fins are horizontal (normal z), top/bottom vertical (normal y): positive
    # deflection pushes the tail down (nose up) or to the right (nose left).
    fin_normal = jnp.concatenate([local[2, 0:2], local[1, 2:4], local[2, 4:6], local[1, 6:8]])
    flap = actuators[4:] * params.fin_max_deflection_rad * params.flap_effectiveness
    # Two calls (fixed parts, flaps) of four segments each, so each part's scalars broadcast.
    p = params
    fixed_x, fixed_n = surface_force(
        rho_air,
        local[0, :4],
        fin_normal[:4],
        0.0,
        p.fin_fixed_area_m2,
        p.fin_fixed_lift_slope,
        p.fin_stall_rad,
        p.fin_fixed_cd0,
        p.fin_fixed_cd_stall,
        p.fin_cd90,
    )
    flap_x, flap_n = surface_force(
        rho_air,
        local[0, 4:],
        fin_normal[4:],
        flap,
        p.fin_flap_area_m2,
        p.fin_flap_lift_slope,
        p.fin_stall_rad,
        p.fin_flap_cd0,
        p.fin_flap_cd_stall,
        p.fin_cd90,
    )
    fx, fn = jnp.concatenate([fixed_x, flap_x]), jnp.concatenate([fixed_n, flap_n])
    horizontal = np.array([1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0], np.float32)
    horizontal = _col(horizontal, fx[0])
    fin_f = jnp.stack([fx, fn * (1.0 - horizontal), fn * horizontal])

    speed = actuators[:2] * params.motor_max_speed_rad_s
    # m0 left, m1 right
    thrust = params.motor_constant * params.motor_thrust_coeff * speed * jnp.abs(speed)
    mu = actuators[3] * params.servo_max_rad
    direction = jnp.stack([jnp.cos(mu), 0.0 * mu, -jnp.sin(mu)])  # s = 0 forward, s = +1 straight up
    motor_f = direction[:, None] * thrust[None]
    motor_r = jnp.stack([params.motor_position_m * _col(_MIRROR_Y, mu), params.motor_position_m], axis=1)

    m2 = actuators[2]
    tail = params.motor_constant * params.tail_motor_max_thrust_n * m2 * jnp.abs(m2)
    tail_f = jnp.stack([0.0 * tail, tail, 0.0 * tail])

    force = jnp.sum(fin_f, 1) + jnp.sum(motor_f, 1) + tail_f
    moment = (
        jnp.sum(cross(fin_r, fin_f), 1)
        + jnp.sum(cross(motor_r, motor_f), 1)
        + cross(params.tail_motor_position_m, tail_f)
    )
    return force, moment
