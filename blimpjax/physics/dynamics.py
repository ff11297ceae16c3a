"""6-DOF blimp dynamics about the centre of volume, integrated with RK2 by default (RK4, semi-implicit
Euler and "rk4-held" selectable: `INTEGRATORS`).

    (M_RB + M_A) dnu/dt = -C_RB(nu) nu - C_A(nu_r) nu_r + tau_restoring + tau_hull + tau_fins + tau_prop

`step(params, state, command, dt)` advances one blimp by one tick; `jax.vmap` makes it
thousands. Frames: world NED, body FRD, origin at the CV. Actuators are advanced exactly
(first-order lag, rate limits) and held constant inside the integrator's step, as are the wind and the
air density. The 3x3 inverses, cross products and matrix-vector products are written out
(`matvec`): elementwise code that XLA fuses, where each `@` was a kernel of its own
(docs/history.md, "The throughput work"; broadcasts and sums instead measured 3x slower).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.physics.atmosphere import isa
from blimpjax.physics.forces import actuator_forces, cross, hull_forces, restoring_forces
from blimpjax.physics.frames import euler_from_quat, quat_from_euler
from blimpjax.physics.params import BlimpParams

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
    first_moment: jax.Array  # (3,) sum(m r) about the CV, kg m
    inertia: jax.Array  # (3, 3) rigid inertia tensor about the CV
    added_mass: jax.Array  # (6,) diagonal of M_A
    inverse_longitudinal: jax.Array  # (3, 3) inverse of the (u, w, q) block
    inverse_lateral: jax.Array  # (3, 3) inverse of the (v, p, r) block


def matvec(m: jax.Array, v: jax.Array) -> jax.Array:
    """m (3, 3) times v (3,), written out: elementwise, so that it fuses with its neighbours."""
    return jnp.stack([m[i, 0] * v[0] + m[i, 1] * v[1] + m[i, 2] * v[2] for i in range(3)])


def _inverse3(a: jax.Array) -> jax.Array:
    """Closed-form 3x3 inverse (cofactors): elementwise, so it fuses under vmap."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    adj = jnp.stack(
        [
            jnp.stack([c00, a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2], a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]]),
            jnp.stack([c01, a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0], a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]]),
            jnp.stack([c02, a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1], a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]]),
        ]
    )
    return adj / det


def _blocks(params: BlimpParams, rho_air):
    """Rigid and added mass, and the two 3x3 blocks of M_RB + M_A."""
    trim_r = params.trim_position_m
    mass = params.structure_mass_kg + params.helium_mass_kg + params.trim_mass
    first = params.structure_mass_kg * params.cg_body_m + params.trim_mass * trim_r
    zero = 0.0 * mass
    ixz = params.inertia_xz
    rigid = jnp.stack(
        [
            jnp.stack([params.inertia_xx, zero, -ixz]),
            jnp.stack([zero, params.inertia_yy, zero]),
            jnp.stack([-ixz, zero, params.inertia_zz]),
        ]
    )
    # The trim point mass adds dm (|r|^2 I - r r^T).
    eye = jnp.eye(3).reshape((3, 3) + (1,) * jnp.ndim(mass))  # over any trailing batch axes
    inertia = rigid + params.trim_mass * (
        jnp.sum(trim_r * trim_r, 0) * eye - trim_r[:, None] * trim_r[None, :]
    )

    a, b = 0.5 * params.hull_length_m, 0.5 * params.hull_diameter_m
    m_a = rho_air * params.hull_volume_m3
    i_a = m_a * (a * a + b * b) / 5.0
    x_a = params.added_mass_axial_k1 * m_a
    y_a = params.added_mass_lateral_k2 * m_a
    n_a = params.added_inertia_kprime * i_a
    added = jnp.stack([x_a, y_a, y_a, zero, n_a, n_a])

    sx, sz = first[0], first[2]
    longitudinal = jnp.stack(  # rows/cols (u, w, q)
        [
            jnp.stack([mass + x_a, zero, sz]),
            jnp.stack([zero, mass + y_a, -sx]),
            jnp.stack([sz, -sx, inertia[1, 1] + n_a]),
        ]
    )
    lateral = jnp.stack(  # rows/cols (v, p, r)
        [
            jnp.stack([mass + y_a, -sz, sx]),
            jnp.stack([-sz, inertia[0, 0], inertia[0, 2]]),
            jnp.stack([sx, inertia[2, 0], inertia[2, 2] + n_a]),
        ]
    )
    return mass, first, inertia, added, longitudinal, lateral


def mass_properties(params: BlimpParams, rho_air: jax.Array) -> MassProperties:
    """Rigid + added mass at air density `rho_air` (added mass scales with the air it moves)."""
    mass, first, inertia, added, longitudinal, lateral = _blocks(params, rho_air)
    return MassProperties(mass, first, inertia, added, _inverse3(longitudinal), _inverse3(lateral))


def mass_matrix(params: BlimpParams, rho_air: jax.Array) -> jax.Array:
    """The full 6x6 M_RB + M_A, order (u, v, w, p, q, r) (for inspection and tests)."""
    *_, longitudinal, lateral = _blocks(params, rho_air)
    m = jnp.zeros((6, 6), longitudinal.dtype)
    m = m.at[jnp.ix_(jnp.array([0, 2, 4]), jnp.array([0, 2, 4]))].set(longitudinal)
    return m.at[jnp.ix_(jnp.array([1, 3, 5]), jnp.array([1, 3, 5]))].set(lateral)


def _solve(mp: MassProperties, force: jax.Array, moment: jax.Array):
    """nu_dot = M^-1 tau with the two blocks."""
    long = matvec(mp.inverse_longitudinal, jnp.stack([force[0], force[2], moment[1]]))
    lat = matvec(mp.inverse_lateral, jnp.stack([force[1], moment[0], moment[2]]))
    return jnp.stack([long[0], lat[0], long[1]]), jnp.stack([lat[1], long[2], lat[2]])


def coriolis(mp: MassProperties, v, w, v_r, munk_factor):
    """C_RB(nu) nu + C_A(nu_r) nu_r from the momenta (Kirchhoff): [w x p; w x h + v x p].

    The added-mass part carries the Munk moment (k2 - k1) rho V u w: counted here, once,
    scaled by `munk_moment_factor` (see BlimpParams).
    """
    p_rb = mp.mass_kg * v + cross(w, mp.first_moment)
    h_rb = matvec(mp.inertia, w) + cross(mp.first_moment, v)
    p_a = mp.added_mass[:3] * v_r
    h_a = mp.added_mass[3:] * w
    force = cross(w, p_rb + p_a)
    moment = cross(w, h_rb + h_a) + cross(v, p_rb) + munk_factor * cross(v_r, p_a)
    return force, moment


def _rotation(q: jax.Array) -> jax.Array:
    """R (3, 3), v_ned = R v_body, from the quaternion [w, x, y, z]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def _air_velocity(rot, v, wind_ned):
    """The body's velocity through the air, in body axes."""
    return v - matvec(jnp.swapaxes(rot, 0, 1), wind_ned)


def _aerodynamic_forces(params, rho_air, actuators, v_r, w, stations=16):
    """(f_hull, m_hull, f_act, m_act): the hull's and the actuators' (fins, motors) forces and
    moments, the costly part of a derivative."""
    f_hull, m_hull = hull_forces(params, rho_air, v_r, w, stations)
    f_act, m_act = actuator_forces(params, rho_air, actuators, v_r, w)
    return f_hull, m_hull, f_act, m_act


def _derivatives(params, mp, rho_air, rho_helium, actuators, wind_ned, x, held=None, stations=16):
    """d/dt of (position, quaternion, velocity, angular velocity); `held`: the aerodynamic forces
    (`_aerodynamic_forces`) to use instead of evaluating them at `x` (the "rk4-held" scheme)."""
    _, q, v, w = x
    rot = _rotation(q)
    v_r = _air_velocity(rot, v, wind_ned)
    down_body = rot[2]  # R^T e_z: the world "down" direction in body axes

    f_rest, m_rest = restoring_forces(params, rho_air, rho_helium, down_body)
    aero = _aerodynamic_forces(params, rho_air, actuators, v_r, w, stations) if held is None else held
    f_hull, m_hull, f_act, m_act = aero
    f_cor, m_cor = coriolis(mp, v, w, v_r, params.munk_moment_factor)
    v_dot, w_dot = _solve(mp, f_rest + f_hull + f_act - f_cor, m_rest + m_hull + m_act - m_cor)
    return matvec(rot, v), _quaternion_rate(q, w), v_dot, w_dot


def _quaternion_rate(q, w):
    """dq/dt = q * [0, w] / 2 for the body rates w."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    p, qq, r = w[0], w[1], w[2]
    return 0.5 * jnp.stack(
        [
            -qx * p - qy * qq - qz * r,
            qw * p + qy * r - qz * qq,
            qw * qq - qx * r + qz * p,
            qw * r + qx * qq - qy * p,
        ]
    )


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
        noise = jnp.zeros_like(state.gust_ned)
    altitude_ft = jnp.clip(-state.position_ned[2], 3.0, 300.0) / 0.3048
    length_m = 0.3048 * altitude_ft / (0.177 + 0.000823 * altitude_ft) ** 1.2
    speed = jnp.sqrt(jnp.sum(params.wind**2, 0) + 1e-6)
    decay = jnp.exp(-dt * jnp.maximum(speed, 1.0) / length_m)
    return decay * state.gust_ned + params.turbulence * jnp.sqrt(1.0 - decay * decay) * noise


# The integrators a tick may use (`step`'s `integrator`, each in `substeps` equal steps of the tick):
# RK4; RK2 (midpoint), the default (`DEFAULT_INTEGRATOR`); semi-implicit Euler (velocities first, then
# the pose from the new velocities); RK4 with the hull's and actuators' forces evaluated once per step,
# at its start, and held across its four stages. eval.bench.integrators measures them against RK4 at 1 ms.
INTEGRATORS = ("rk4", "rk2", "euler", "rk4-held")
# The scheme `step`, `advance` and `EnvConfig` use unless told otherwise (docs/physics.md, "Numerics").
DEFAULT_INTEGRATOR = "rk2"


def _integrate(f, x0, dt: float, integrator: str, aero):
    """One step of `integrator` (one of INTEGRATORS, checked by the caller) over `dt` on the state
    tuple x0, with the derivative function `f(x, held)` and the aerodynamic forces `aero(x)`."""

    def moved(x, k, h):
        return jax.tree.map(lambda a, b: a + h * b, x, k)

    if integrator in ("rk4", "rk4-held"):
        held = aero(x0) if integrator == "rk4-held" else None
        k1 = f(x0, held)
        k2 = f(moved(x0, k1, 0.5 * dt), held)
        k3 = f(moved(x0, k2, 0.5 * dt), held)
        k4 = f(moved(x0, k3, dt), held)
        return jax.tree.map(
            lambda x, a, b, c, d: x + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), x0, k1, k2, k3, k4
        )
    if integrator == "rk2":
        k1 = f(x0, None)
        return moved(x0, f(moved(x0, k1, 0.5 * dt), None), dt)
    # semi-implicit Euler: the velocities first, then the pose moves with the new velocities
    _, _, v_dot, w_dot = f(x0, None)
    velocity, angular_velocity = x0[2] + dt * v_dot, x0[3] + dt * w_dot
    position = x0[0] + dt * matvec(_rotation(x0[1]), velocity)
    return (position, x0[1] + dt * _quaternion_rate(x0[1], angular_velocity), velocity, angular_velocity)


def _step(
    params: BlimpParams,
    state: BlimpState,
    command: jax.Array,
    gust_noise: jax.Array,
    dt: float,
    integrator: str = DEFAULT_INTEGRATOR,
    substeps: int = 1,
    stations: int = 16,
) -> BlimpState:
    """`step` for one blimp, or for a batch laid out components first (batch on the trailing axes)."""
    actuators = advance_actuators(params, state.actuators, command, dt)
    gust = advance_gust(params, state, dt, gust_noise)
    wind_ned = params.wind + gust
    # Air density is evaluated once per tick: it changes by ~1e-5 over the metres of one tick.
    rho_air, rho_helium = isa(-state.position_ned[2], params.temperature_offset)
    mp = mass_properties(params, rho_air)

    def f(x, held):
        return _derivatives(params, mp, rho_air, rho_helium, actuators, wind_ned, x, held, stations)

    def aero(x):
        v_r = _air_velocity(_rotation(x[1]), x[2], wind_ned)
        return _aerodynamic_forces(params, rho_air, actuators, v_r, x[3], stations)

    x0 = (state.position_ned, state.quaternion, state.velocity_body, state.angular_velocity_body)
    if substeps == 1:
        position, quaternion, velocity, angular_velocity = _integrate(f, x0, dt, integrator, aero)
    else:  # the rigid body in `substeps` steps, the actuators and the wind held over the tick
        h = dt / substeps
        x = jax.lax.fori_loop(0, substeps, lambda _, x: _integrate(f, x, h, integrator, aero), x0)
        position, quaternion, velocity, angular_velocity = x
    quaternion = quaternion / jnp.sqrt(jnp.sum(quaternion**2, 0))
    position, velocity = _ground_contact(position, quaternion, velocity)
    return BlimpState(
        position_ned=position,
        quaternion=quaternion,
        velocity_body=velocity,
        angular_velocity_body=angular_velocity,
        actuators=actuators,
        gust_ned=gust,
    )


def _components_first(plain):
    """`plain(params, state, commands, gust_noise)` whose `jax.vmap` lays the batch out components first.

    Under `jax.vmap` the batch axis comes first: (n, 3) per vector, so every 3-vector the tick
    stacks is a minor axis of 3 that XLA on CPU cannot vectorise. This rule moves the batch to
    the trailing axis, (3, n), runs the same code (each component a contiguous row) and moves it
    back: 1.6x the ticks per second at 4096 blimps (docs/history.md, "The throughput work"), the same numbers
    up to float32 rounding. Unbatched arguments (one set of params for many blimps) are broadcast.

    `plain` is traced once per shape (an inlined `jax.jit`: the same operations in the caller's
    program): a rule that `jax.vmap` applies again, as a scan's batching does until its carry settles,
    reuses that trace instead of tracing the physics again.
    """
    plain = jax.jit(plain, inline=True)

    @jax.custom_batching.custom_vmap
    def one(params, state, command, gust_noise):
        return plain(params, state, command, gust_noise)

    @one.def_vmap
    def batched(axis_size, in_batched, params, state, command, gust_noise):
        def trailing(x, is_batched):
            return (
                jnp.moveaxis(x, 0, -1)
                if is_batched
                else jnp.broadcast_to(x[..., None], (*jnp.shape(x), axis_size))
            )

        args = jax.tree.map(trailing, (params, state, command, gust_noise), tuple(in_batched))
        out = jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), plain(*args))
        return out, jax.tree.map(lambda _: True, out)

    # custom_vmap has no reverse-mode rule: derivatives come from the plain code.
    differentiable = jax.custom_jvp(one)
    differentiable.defjvp(lambda primals, tangents: jax.jvp(plain, primals, tangents))
    return differentiable


@functools.cache
def _batchable_step(dt: float, integrator: str = DEFAULT_INTEGRATOR, substeps: int = 1, stations: int = 16):
    """`_step` at a fixed dt, components first under `jax.vmap`."""
    numerics = {"integrator": integrator, "substeps": substeps, "stations": stations}
    return _components_first(functools.partial(_step, dt=dt, **numerics))


def _advance(
    params: BlimpParams,
    state: BlimpState,
    commands: jax.Array,
    gust_noise: jax.Array,
    dt: float,
    integrator: str = DEFAULT_INTEGRATOR,
):
    """`_step` once per row of `commands` (ticks first, in either layout), and whether any tick ended on the
    ground."""

    def tick(carry, xs):
        state, touched = carry
        state = _step(params, state, xs[0], xs[1], dt, integrator)
        return (state, touched | (state.position_ned[2] >= 0.0)), None

    (state, touched), _ = jax.lax.scan(tick, (state, state.position_ned[2] > jnp.inf), (commands, gust_noise))
    return state, touched


@functools.cache
def _batchable_advance(dt: float, integrator: str = DEFAULT_INTEGRATOR):
    """`_advance` at a fixed dt, components first under `jax.vmap`: one transpose in and out for all its
    ticks."""
    return _components_first(functools.partial(_advance, dt=dt, integrator=integrator))


def advance(
    params: BlimpParams,
    state: BlimpState,
    commands: jax.Array,
    dt: float = 0.1,
    gust_noise: jax.Array | None = None,
    integrator: str = DEFAULT_INTEGRATOR,
) -> tuple[BlimpState, jax.Array]:
    """`step` once for each row of `commands` (ticks, 8), with `gust_noise` (ticks, 3) per tick, each tick
    by `integrator` (as `step`'s).

    Returns the last state and whether any tick ended on the ground (z >= 0). The same numbers
    as a `lax.scan` of `step` (up to float32 rounding); under `jax.vmap` the batch is laid out
    components first once for all the ticks instead of once per tick, which is what an open-loop
    command sequence (the env's action increments) allows.
    """
    commands = jnp.asarray(commands, jnp.float32)
    if gust_noise is None:
        gust_noise = jnp.zeros((commands.shape[0], 3), jnp.float32)
    return _batchable_advance(float(dt), _checked(integrator))(params, state, commands, gust_noise)


def step(
    params: BlimpParams,
    state: BlimpState,
    command: jax.Array,
    dt: float = 0.1,
    gust_noise: jax.Array | None = None,
    integrator: str = DEFAULT_INTEGRATOR,
    substeps: int = 1,
    hull_stations: int = 16,
) -> BlimpState:
    """Advance one blimp by `dt` seconds towards the actuator `command` (8,) in [-1, 1].

    `gust_noise` is a (3,) standard-normal draw that drives the turbulence; without it the
    gust state only decays (the env passes fresh noise every tick). `jax.vmap` it for many
    blimps: its batching rule runs the batch components first (`_batchable_step`). `integrator` is
    one of `INTEGRATORS` (`DEFAULT_INTEGRATOR` unless told: docs/physics.md, "Numerics"), applied in
    `substeps` equal steps of `dt` with the actuators advanced once for the whole of `dt`; the hull's strip
    theory at `hull_stations` Gauss-Legendre stations.
    """
    if gust_noise is None:
        gust_noise = jnp.zeros_like(state.gust_ned)
    if int(substeps) < 1 or int(hull_stations) < 1:
        raise ValueError(f"substeps and hull_stations must be >= 1, got {substeps}, {hull_stations}")
    step_ = _batchable_step(float(dt), _checked(integrator), int(substeps), int(hull_stations))
    return step_(params, state, jnp.asarray(command, jnp.float32), gust_noise)


def _checked(integrator: str) -> str:
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return integrator


def _ground_contact(position_ned: jax.Array, quaternion: jax.Array, velocity_body: jax.Array):
    """The ground is z = 0 NED: an inelastic stop (no penetration, no sinking, no sliding)."""
    on_ground = position_ned[2] >= 0.0
    rot = _rotation(quaternion)
    down_speed = jnp.minimum(matvec(rot, velocity_body)[2], 0.0)
    stopped = rot[2] * down_speed  # R^T [0, 0, down_speed]
    velocity_body = jnp.where(on_ground, stopped, velocity_body)
    position_ned = position_ned.at[2].set(jnp.minimum(position_ned[2], 0.0))
    return position_ned, velocity_body
