"""Exact physical invariants of the simulator: balances, norms, symmetries, frames, batching."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams, mass_matrix, rest_state, step
from blimpjax.physics.atmosphere import isa
from blimpjax.physics.dynamics import BlimpState
from blimpjax.physics.forces import actuator_forces
from blimpjax.physics.frames import (
    body_to_ned,
    enu_to_ned,
    euler_from_quat,
    ned_to_body,
    ned_to_enu,
    quat_from_euler,
)
from blimpjax.physics.params import neutral_structure_mass

jit_step = jax.jit(step, static_argnums=3)


def test_neutral_mass_blimp_released_at_rest_stays_at_rest():
    base = BlimpParams().replace(cg_body_m=jnp.array([0.0, 0.0, 0.33]))  # CG under the CV: no moment
    params = base.replace(structure_mass_kg=neutral_structure_mass(base, 50.0))
    state = jit_step(params, rest_state(jnp.array([0.0, 0.0, -50.0])), jnp.zeros(8), 0.1)
    assert float(jnp.max(jnp.abs(state.velocity_body))) < 1e-5
    assert float(jnp.max(jnp.abs(state.angular_velocity_body))) < 1e-6


def test_neutral_mass_matches_the_spec_gas_lift():
    # kg at 50 m ISA
    assert float(neutral_structure_mass(BlimpParams(), 50.0)) == pytest.approx(11.00, abs=0.01)
    rho_air, rho_he = isa(50.0)
    assert float(rho_air) == pytest.approx(1.2191, abs=1e-4)
    assert float(rho_he) == pytest.approx(0.1685, abs=1e-4)
    warm, _ = isa(50.0, 15.0)
    assert float(warm) < float(rho_air)  # warm air lifts less


def test_quaternion_stays_unit_norm_while_tumbling():
    state = rest_state().replace(angular_velocity_body=jnp.array([0.7, -0.4, 1.1]))
    command = jnp.array([1.0, -1.0, 1.0, 0.5, 1.0, -1.0, 1.0, -1.0])
    for _ in range(50):
        state = jit_step(BlimpParams(), state, command, 0.1)
    assert float(jnp.linalg.norm(state.quaternion)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("trim_kg", [-0.3, 0.0, 0.3])
def test_mass_matrix_is_symmetric_positive_definite(trim_kg):
    m = np.asarray(mass_matrix(BlimpParams(trim_mass=trim_kg), 1.2191), np.float64)
    np.testing.assert_allclose(m, m.T, atol=1e-6)
    assert np.linalg.eigvalsh(m).min() > 0.0
    # Added mass as the spec states it: ~2.0 kg axial, ~9.8 kg lateral, ~6.8 kg m^2 pitch/yaw.
    rigid = 10.90 + 1.76 + trim_kg
    assert m[0, 0] - rigid == pytest.approx(2.0, abs=0.1)
    assert m[1, 1] - rigid == pytest.approx(9.8, abs=0.2)


def test_frame_conversions_round_trip():
    rng = np.random.default_rng(0)
    for roll, pitch, yaw in rng.uniform([-3, -1.5, -3], [3, 1.5, 3], (20, 3)):
        q = quat_from_euler(roll, pitch, yaw)
        np.testing.assert_allclose(np.array(euler_from_quat(q)), [roll, pitch, yaw], atol=1e-5)
        v = jnp.asarray(rng.normal(size=3), jnp.float32)
        np.testing.assert_allclose(ned_to_body(q, body_to_ned(q, v)), v, atol=1e-5)
    p = jnp.array([[10.0, -3.0, -50.0]])
    np.testing.assert_allclose(enu_to_ned(ned_to_enu(p)), p)
    np.testing.assert_allclose(ned_to_enu(p), [[-3.0, 10.0, 50.0]])  # east, north, up


def test_jitted_vmapped_step_equals_unbatched_step_per_blimp():
    n = 8
    key = jax.random.PRNGKey(3)
    k = jax.random.split(key, 6)
    params = jax.vmap(lambda b, t, w: BlimpParams().replace(buoyancy=b, trim_mass=t, wind=w))(
        jax.random.uniform(k[0], (n,), minval=0.8, maxval=1.05),
        jax.random.uniform(k[1], (n,), minval=-0.3, maxval=0.3),
        jax.random.normal(k[2], (n, 3)),
    )
    states = BlimpState(
        position_ned=jnp.array([0.0, 0.0, -60.0]) + jax.random.normal(k[3], (n, 3)),
        quaternion=jax.vmap(quat_from_euler)(*jax.random.uniform(k[4], (3, n), minval=-0.3, maxval=0.3)),
        velocity_body=jax.random.normal(k[5], (n, 3)),
        angular_velocity_body=0.1 * jax.random.normal(k[0], (n, 3)),
        actuators=jax.random.uniform(k[1], (n, 8), minval=-1.0, maxval=1.0),
        gust_ned=jnp.zeros((n, 3)),
    )
    commands = jax.random.uniform(k[2], (n, 8), minval=-1.0, maxval=1.0)
    batched = jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None)), static_argnums=3)(
        params, states, commands, 0.1
    )
    for i in range(n):
        pick = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        one = jit_step(pick(params), pick(states), commands[i], 0.1)
        chex.assert_trees_all_close(one, pick(batched), rtol=1e-5, atol=1e-6)


def test_gradient_through_a_step_at_rest_is_finite():
    def altitude_after(command):
        return -step(BlimpParams(), rest_state(), command, 0.1).position_ned[2]

    grad = jax.grad(altitude_after)(jnp.zeros(8))
    chex.assert_tree_all_finite(grad)


def test_actuator_sign_semantics():
    params, rho = BlimpParams(), 1.2191
    cruise = jnp.array([5.0, 0.0, 0.0])
    still = jnp.zeros(3)

    def wrench(**set_):
        act = jnp.zeros(8)
        for index, value in set_.items():
            act = act.at[int(index[1:])].set(value)
        return actuator_forces(params, rho, act, cruise, still)

    assert float(wrench(a4=1.0, a5=1.0)[1][1]) > 0.0  # f0, f1 +: nose up (pitch moment +)
    assert float(wrench(a6=1.0, a7=1.0)[1][2]) < 0.0  # f2, f3 +: nose left (yaw moment -)
    assert float(wrench(a2=1.0)[1][2]) < 0.0  # tail motor +: nose left
    assert float(wrench(a0=1.0, a1=1.0)[0][0]) > 0.0  # main motors: forward
    assert float(wrench(a0=1.0, a1=1.0, a3=1.0)[0][2]) < 0.0  # servo +1: thrust straight up (-z)
    assert float(wrench(a0=-1.0, a1=-1.0)[0][0]) < 0.0  # reverse thrust


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(buoyancy=-1.0), "buoyancy"),
        (dict(wind=jnp.array([jnp.nan, 0.0, 0.0])), "wind"),
        (dict(wind=jnp.array([1.0, 2.0])), "wind"),
        (dict(turbulence=-0.5), "turbulence"),
        (dict(trim_mass=10.0), "trim_mass"),
        (dict(cg_body_m=jnp.array([0.0, 0.1, 0.3])), "cg_body_m"),
    ],
)
def test_bad_parameters_are_a_clear_value_error(kwargs, field):
    with pytest.raises(ValueError, match=field):
        BlimpParams(**kwargs)
    with pytest.raises(ValueError, match=field):
        BlimpParams().replace(**kwargs)


def test_traced_parameters_are_not_checked():
    out = jax.jit(lambda b: BlimpParams().replace(buoyancy=b).buoyancy)(jnp.float32(0.9))
    assert float(out) == pytest.approx(0.9)


def test_trees_jax_rebuilds_from_leaves_skip_the_checks():
    # A jit's output or a batching rule's flag tree is rebuilt from leaves, not given by a user:
    # checking it would wait on the device (and reject jax's own placeholder trees).
    flipped = jax.tree.map(lambda x: -x, BlimpParams())  # negative lengths and masses
    assert float(flipped.hull_length_m) == -5.0
    flags = jax.tree.map(lambda _: True, BlimpParams())
    assert flags.wind is True
    with pytest.raises(ValueError, match="hull_length_m"):
        BlimpParams().replace(hull_length_m=flipped.hull_length_m)  # a user's value is checked


def _batch_of_three():
    n = 3
    states = jax.vmap(lambda z: rest_state(jnp.stack([0.0, 0.0, z]), 0.4 * z))(jnp.linspace(-20.0, -60.0, n))
    states = states.replace(velocity_body=jnp.array([[2.0, 0.3, -0.2], [0.0, 0.0, 0.0], [-1.0, 0.5, 1.0]]))
    command = jnp.array([0.6, 0.4, -0.3, 0.2, 0.5, -0.5, 0.3, 0.1])
    return BlimpParams(wind=jnp.array([2.0, -1.0, 0.0]), trim_mass=0.1), states, command


def test_vmap_with_shared_params_and_nested_vmap_match_one_blimp():
    """The batching rule of `step` (batch components first) for the cases the env meets:
    one set of params for a batch, and a sweep's vmap over members around the vmap over envs."""
    params, states, command = _batch_of_three()
    nested = jax.jit(
        jax.vmap(jax.vmap(step, in_axes=(None, 0, None, None)), in_axes=(None, 0, None, None)),
        static_argnums=3,
    )(params, jax.tree.map(lambda x: jnp.stack([x, 0.5 * x]), states), command, 0.1)
    for member, scale in ((0, 1.0), (1, 0.5)):
        for i in range(3):
            state = jax.tree.map(lambda x, i=i, s=scale: s * x[i], states)
            one = jit_step(params, state, command, 0.1)
            picked = jax.tree.map(lambda x, m=member, i=i: x[m, i], nested)
            chex.assert_trees_all_close(picked, one, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_gradients_of_a_vmapped_step_match_one_blimps():
    params, states, command = _batch_of_three()

    def altitude_after(command, state):
        return -step(params, state, command, 0.1).position_ned[2]

    grads = jax.jit(jax.vmap(jax.grad(altitude_after), in_axes=(None, 0)))(command, states)
    one = jax.jit(jax.grad(altitude_after))
    for i in range(3):
        np.testing.assert_allclose(
            grads[i], one(command, jax.tree.map(lambda x, i=i: x[i], states)), rtol=1e-5, atol=1e-9
        )
    assert float(jnp.abs(grads[0][0])) > 0.0  # thrust moves the blimp within a tick
