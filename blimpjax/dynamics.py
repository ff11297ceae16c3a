"""6-DOF blimp dynamics about the centre of volume, integrated with RK4 (model spec).

    (M_RB + M_A) dnu/dt = -C_RB(nu) nu - C_A(nu_r) nu_r + tau_restoring + tau_hull + tau_fins + tau_prop

`step(params, state, command, dt)` advances one blimp by one tick; `jax.vmap` makes it
thousands. Frames: world NED, body FRD, origin at the CV. Actuators are advanced exactly
(first-order lag, rate limits) and held constant inside the RK4 step, as are the wind and the
air density. Like `forces`, the derivative is written on scalar components so that a batched
tick compiles to a few fused loops (see the README's performance section).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.atmosphere import isa
from blimpjax.forces import actuator_forces, add, components, cross, hull_forces, restoring_forces, scale
from blimpjax.frames import euler_from_quat, quat_from_euler
from blimpjax.params import BlimpParams

NUM_ACTUATORS = 8  # [m0, m1, m2, s, f0, f1, f2, f3], paper eq. (1)
M0, M1, M2, SERVO, F0, F1, F2, F3 = range(NUM_ACTUATORS)


@struct.dataclass
class BlimpState:
    """One blimp (or a batch, with a leading axis on every leaf)."""

    position_ned: jax.Array  # (3,) m, CV position; altitude = -z
    quaternion: jax.Array  # (4,) [w, x, y, z], body -> NED, unit norm
    velocity_body: jax.Array  # (3,) m/s, ground-relative, FRD
    angular_velocity_body: jax.Array  # (3,) rad/s, FRD
    actuators: jax.Array  # (8,) actual normalised actuator positions in [-1, 1]
    gust_ned: jax.Array  # (3,) m/s, Dryden turbulence state added to the mean wind


def rest_state(position_ned: jax.Array | None = None, yaw: jax.Array | float = 0.0) -> BlimpState:
    """A blimp at rest, level, heading `yaw` (rad from north), actuators idle."""
    if position_ned is None:
        position_ned = jnp.array([0.0, 0.0, -50.0])
    zeros3 = jnp.zeros(3, jnp.float32)
    return BlimpState(
        position_ned=jnp.asarray(position_ned, jnp.float32),
        quaternion=quat_from_euler(0.0, 0.0, yaw),
        velocity_body=zeros3,
        angular_velocity_body=zeros3,
        actuators=jnp.zeros(NUM_ACTUATORS, jnp.float32),
        gust_ned=zeros3,
    )


def euler_angles(state: BlimpState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(roll, pitch, yaw) in rad, ZYX convention, for metrics and plots."""
    return euler_from_quat(state.quaternion)


# ---------------------------------------------------------------------------------------------
# Mass properties. The CG and the trim mass lie in the body x-z plane (validated), so the 6x6
# matrix splits exactly into two 3x3 blocks: longitudinal (u, w, q) and lateral (v, p, r).
# ---------------------------------------------------------------------------------------------


class MassProperties(NamedTuple):
    mass_kg: jax.Array  # rigid: structure + helium + trim
    first_moment: tuple  # sum(m r) about the CV, (sx, sy, sz) kg m
    inertia: tuple  # (Ixx, Iyy, Izz, Ixz) about the CV; the tensor's off-diagonal is -Ixz
    added_mass: tuple  # (X_a, Y_a, Z_a, K_a, M_a, N_a), the diagonal of M_A
    inverse_longitudinal: tuple  # 3x3 inverse of the (u, w, q) block, as rows
    inverse_lateral: tuple  # 3x3 inverse of the (v, p, r) block, as rows


def _inverse3(a):
    """Closed-form 3x3 inverse (cofactors) of a matrix given as rows of scalars."""
    c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1]
    c01 = a[1][2] * a[2][0] - a[1][0] * a[2][2]
    c02 = a[1][0] * a[2][1] - a[1][1] * a[2][0]
    inv_det = 1.0 / (a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02)
    rows = (
        (c00, a[0][2] * a[2][1] - a[0][1] * a[2][2], a[0][1] * a[1][2] - a[0][2] * a[1][1]),
        (c01, a[0][0] * a[2][2] - a[0][2] * a[2][0], a[0][2] * a[1][0] - a[0][0] * a[1][2]),
        (c02, a[0][1] * a[2][0] - a[0][0] * a[2][1], a[0][0] * a[1][1] - a[0][1] * a[1][0]),
    )
    return tuple(tuple(c * inv_det for c in row) for row in rows)


def _blocks(params: BlimpParams, rho_air):
    """Rigid and added mass, and the two 3x3 blocks of M_RB + M_A, as scalars."""
    mass = params.structure_mass_kg + params.helium_mass_kg + params.trim_mass
    trim = components(params.trim_position_m)
    first = add(scale(params.structure_mass_kg, components(params.cg_body_m)), scale(params.trim_mass, trim))
    dm = params.trim_mass  # a point mass adds dm (|r|^2 I - r r^T)
    ixx = params.inertia_xx + dm * (trim[1] ** 2 + trim[2] ** 2)
    iyy = params.inertia_yy + dm * (trim[0] ** 2 + trim[2] ** 2)
    izz = params.inertia_zz + dm * (trim[0] ** 2 + trim[1] ** 2)
    ixz = params.inertia_xz + dm * trim[0] * trim[2]

    a, b = 0.5 * params.hull_length_m, 0.5 * params.hull_diameter_m
    m_a = rho_air * params.hull_volume_m3
    i_a = m_a * (a * a + b * b) / 5.0
    x_a = params.added_mass_axial_k1 * m_a
    y_a = params.added_mass_lateral_k2 * m_a
    n_a = params.added_inertia_kprime * i_a
    added = (x_a, y_a, y_a, 0.0 * x_a, n_a, n_a)

    sx, sz = first[0], first[2]
    longitudinal = ((mass + x_a, 0.0 * sx, sz), (0.0 * sx, mass + y_a, -sx), (sz, -sx, iyy + n_a))
    lateral = ((mass + y_a, -sz, sx), (-sz, ixx, -ixz), (sx, -ixz, izz + n_a))
    return mass, first, (ixx, iyy, izz, ixz), added, longitudinal, lateral


def mass_properties(params: BlimpParams, rho_air: jax.Array) -> MassProperties:
    """Rigid + added mass at air density `rho_air` (added mass scales with the air it moves)."""
    mass, first, inertia, added, longitudinal, lateral = _blocks(params, rho_air)
    return MassProperties(mass, first, inertia, added, _inverse3(longitudinal), _inverse3(lateral))


def mass_matrix(params: BlimpParams, rho_air: jax.Array) -> jax.Array:
    """The full 6x6 M_RB + M_A, order (u, v, w, p, q, r) (for inspection and tests)."""
    *_, longitudinal, lateral = _blocks(params, rho_air)
    m = jnp.zeros((6, 6))
    for block, index in ((longitudinal, (0, 2, 4)), (lateral, (1, 3, 5))):
        for i, row in enumerate(block):
            for j, value in enumerate(row):
                m = m.at[index[i], index[j]].set(value)
    return m


def _solve(mp: MassProperties, force, moment):
    """nu_dot = M^-1 tau with the two blocks."""
    a, b = mp.inverse_longitudinal, mp.inverse_lateral
    long = (force[0], force[2], moment[1])
    lat = (force[1], moment[0], moment[2])
    du, dw, dq = (row[0] * long[0] + row[1] * long[1] + row[2] * long[2] for row in a)
    dv, dp, dr = (row[0] * lat[0] + row[1] * lat[1] + row[2] * lat[2] for row in b)
    return (du, dv, dw), (dp, dq, dr)


def _coriolis(mp: MassProperties, v, w, v_r, munk_factor):
    """C_RB(nu) nu + C_A(nu_r) nu_r from the momenta (Kirchhoff): [w x p; w x h + v x p].

    The added-mass part carries the Munk moment (k2 - k1) rho V u w: counted here, once,
    scaled by `munk_moment_factor` (see BlimpParams).
    """
    ixx, iyy, izz, ixz = mp.inertia
    x_a, y_a, z_a, _, m_a, n_a = mp.added_mass
    p_rb = add(scale(mp.mass_kg, v), cross(w, mp.first_moment))
    h_rb = add((ixx * w[0] - ixz * w[2], iyy * w[1], izz * w[2] - ixz * w[0]), cross(mp.first_moment, v))
    p_a = (x_a * v_r[0], y_a * v_r[1], z_a * v_r[2])
    h_a = (0.0 * w[0], m_a * w[1], n_a * w[2])
    force = cross(w, add(p_rb, p_a))
    moment = add(cross(w, add(h_rb, h_a)), cross(v, p_rb), scale(munk_factor, cross(v_r, p_a)))
    return force, moment


def _rotation(q):
    """Rows of R (body -> NED) from a quaternion given as 4 scalars."""
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _matvec(rows, v):
    return tuple(r[0] * v[0] + r[1] * v[1] + r[2] * v[2] for r in rows)


def _matvec_t(rows, v):
    return tuple(rows[0][i] * v[0] + rows[1][i] * v[1] + rows[2][i] * v[2] for i in range(3))


def _derivatives(params, mp, rho_air, rho_helium, actuators, wind_ned, x):
    _, q, v, w = x
    rot = _rotation(q)
    v_r = add(v, scale(-1.0, _matvec_t(rot, wind_ned)))
    down_body = rot[2]  # R^T e_z: the world "down" direction in body axes

    forces = (
        restoring_forces(params, rho_air, rho_helium, down_body),
        hull_forces(params, rho_air, v_r, w),
        actuator_forces(params, rho_air, actuators, v_r, w),
    )
    c_force, c_moment = _coriolis(mp, v, w, v_r, params.munk_moment_factor)
    force = add(*(f for f, _ in forces), scale(-1.0, c_force))
    moment = add(*(m for _, m in forces), scale(-1.0, c_moment))
    v_dot, w_dot = _solve(mp, force, moment)
    qw, qx, qy, qz = q
    p, qr, r = w
    q_dot = (  # 0.5 q * [0, w]
        0.5 * (-qx * p - qy * qr - qz * r),
        0.5 * (qw * p + qy * r - qz * qr),
        0.5 * (qw * qr - qx * r + qz * p),
        0.5 * (qw * r + qx * qr - qy * p),
    )
    return _matvec(rot, v), q_dot, v_dot, w_dot


def advance_actuators(params: BlimpParams, actuators: jax.Array, command: jax.Array, dt: float) -> jax.Array:
    """Exact actuator update over dt: motors first-order lag, servo and fins rate-limited."""
    command = jnp.clip(command, -1.0, 1.0)
    alpha = 1.0 - jnp.exp(-dt / params.motor_time_constant_s)
    motors = actuators[:3] + alpha * (command[:3] - actuators[:3])
    servo_step = dt * params.servo_rate_rad_s / params.servo_max_rad
    fin_step = dt * params.fin_rate_rad_s / params.fin_max_deflection_rad
    servo = actuators[3] + jnp.clip(command[3] - actuators[3], -servo_step, servo_step)
    fins = actuators[4:] + jnp.clip(command[4:] - actuators[4:], -fin_step, fin_step)
    return jnp.concatenate([motors, servo[None], fins])


def advance_gust(params: BlimpParams, state: BlimpState, dt: float, noise: jax.Array | None) -> jax.Array:
    """Exact Ornstein-Uhlenbeck update of the Dryden gust (MIL-F-8785C low-altitude length scale)."""
    if noise is None:
        noise = jnp.zeros(3, jnp.float32)
    altitude_ft = jnp.clip(-state.position_ned[2], 3.0, 300.0) / 0.3048
    length_m = 0.3048 * altitude_ft / (0.177 + 0.000823 * altitude_ft) ** 1.2
    speed = jnp.sqrt(jnp.sum(params.wind**2) + 1e-6)
    decay = jnp.exp(-dt * jnp.maximum(speed, 1.0) / length_m)
    return decay * state.gust_ned + params.turbulence * jnp.sqrt(1.0 - decay * decay) * noise


def step(
    params: BlimpParams,
    state: BlimpState,
    command: jax.Array,
    dt: float = 0.1,
    gust_noise: jax.Array | None = None,
) -> BlimpState:
    """Advance one blimp by `dt` seconds towards the actuator `command` (8,) in [-1, 1].

    `gust_noise` is a (3,) standard-normal draw that drives the turbulence; without it the
    gust state only decays (the env passes fresh noise every tick).
    """
    actuators = advance_actuators(params, state.actuators, command, dt)
    gust = advance_gust(params, state, dt, gust_noise)
    wind_ned = components(params.wind + gust)
    # Air density is evaluated once per tick: it changes by ~1e-5 over the metres of one tick.
    rho_air, rho_helium = isa(-state.position_ned[2], params.temperature_offset)
    mp = mass_properties(params, rho_air)
    act = tuple(actuators[i] for i in range(NUM_ACTUATORS))

    def f(x):
        return _derivatives(params, mp, rho_air, rho_helium, act, wind_ned, x)

    x0 = (
        components(state.position_ned),
        tuple(state.quaternion[i] for i in range(4)),
        components(state.velocity_body),
        components(state.angular_velocity_body),
    )
    k1 = f(x0)
    k2 = f(jax.tree.map(lambda x, k: x + 0.5 * dt * k, x0, k1))
    k3 = f(jax.tree.map(lambda x, k: x + 0.5 * dt * k, x0, k2))
    k4 = f(jax.tree.map(lambda x, k: x + dt * k, x0, k3))
    position, quaternion, velocity, angular_velocity = (
        jnp.stack(c) for c in jax.tree.map(lambda x, a, b, c, d: x + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), x0, k1, k2, k3, k4)
    )
    quaternion = quaternion / jnp.sqrt(jnp.sum(quaternion**2))
    position, velocity = _ground_contact(position, quaternion, velocity)
    return BlimpState(
        position_ned=position,
        quaternion=quaternion,
        velocity_body=velocity,
        angular_velocity_body=angular_velocity,
        actuators=actuators,
        gust_ned=gust,
    )


def _ground_contact(position_ned: jax.Array, quaternion: jax.Array, velocity_body: jax.Array):
    """The ground is z = 0 NED: an inelastic stop (no penetration, no sinking, no sliding)."""
    on_ground = position_ned[2] >= 0.0
    rot = _rotation(tuple(quaternion[i] for i in range(4)))
    down_speed = jnp.minimum(_matvec(rot, components(velocity_body))[2], 0.0)
    stopped = jnp.stack(_matvec_t(rot, (0.0, 0.0, down_speed)))
    velocity_body = jnp.where(on_ground, stopped, velocity_body)
    position_ned = position_ned.at[2].set(jnp.minimum(position_ned[2], 0.0))
    return position_ned, velocity_body
