"""The integrators of `blimpjax.physics.dynamics`: RK4 stays the default bit for bit, every other scheme is a
consistent integrator of the same model (its error shrinks with the step), and the study's CLI checks
its flags (eval.bench.integrators)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams, rest_state
from blimpjax.envs.actions import command_delta, command_limits
from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.physics import dynamics
from eval.bench import integrators

PARAMS = BlimpParams().replace(wind=jnp.array([1.0, 2.0, 0.0]), buoyancy=0.95)
COMMAND = jnp.array([0.5, 0.4, 0.3, 0.2, -0.3, -0.2, 0.4, 0.5])


@functools.cache
def _fly(integrator: str, dt: float, seconds: float = 3.0):
    state = rest_state(jnp.array([0.0, 0.0, -50.0]), yaw=0.3)

    def tick(s, _):
        return dynamics.step(PARAMS, s, COMMAND, dt, integrator=integrator), None

    return jax.jit(lambda s: jax.lax.scan(tick, s, None, length=round(seconds / dt))[0])(state)


def test_the_default_scheme_is_one_for_the_physics_and_the_env():
    state = rest_state(jnp.array([0.0, 0.0, -50.0]))
    default = dynamics.step(PARAMS, state, COMMAND, 0.1)
    named = dynamics.step(PARAMS, state, COMMAND, 0.1, integrator=dynamics.DEFAULT_INTEGRATOR)
    for a, b in zip(jax.tree.leaves(default), jax.tree.leaves(named), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert EnvConfig().integrator == dynamics.DEFAULT_INTEGRATOR


@pytest.mark.parametrize("integrator", ["rk4", "rk2"])
def test_the_env_flies_its_configured_scheme(integrator):
    """One env step of 5 ticks is `dynamics.advance` under the config's scheme, and the schemes differ."""
    config = make_config("paper", integrator=integrator, obs_noise_std=0.0, action_noise_std=0.0)
    env = BlimpEnv(config)
    state = env.reset(jax.random.PRNGKey(3))
    after = env.step(state, jnp.int32(1))  # THRUST+
    commands = jnp.clip(
        state.info["command"] + jnp.arange(1, 6)[:, None] * command_delta(config, jnp.int32(1)),
        *command_limits(config),
    )
    expected, _ = dynamics.advance(
        state.info["params"], state.pipeline_state, commands, integrator=integrator
    )
    np.testing.assert_allclose(after.pipeline_state.position_ned, expected.position_ned, atol=1e-6)
    other = "rk2" if integrator == "rk4" else "rk4"
    moved, _ = dynamics.advance(state.info["params"], state.pipeline_state, commands, integrator=other)
    assert not np.allclose(
        np.asarray(moved.velocity_body), np.asarray(expected.velocity_body), atol=1e-7, rtol=0
    )


def test_a_policy_file_flies_the_scheme_it_was_trained_on(tmp_path):
    from blimpjax.control.controllers import load_controller
    from train.common.policy_file import export_policy
    from train.qrdqn.networks import QuantileNetwork

    network = QuantileNetwork(num_actions=7, num_quantiles=3, hidden=4)
    params = network.init(jax.random.PRNGKey(0), jnp.zeros((1, 10)))
    for recorded, flown in (({"integrator": "rk2"}, "rk2"), ({"integrator": "rk4"}, "rk4"), ({}, "rk4")):
        path = export_policy(tmp_path / "policy.npz", params, "paper", 3, reward_config=recorded)
        assert load_controller(str(path)).config.integrator == flown  # no record: trained before RK2 existed


@pytest.mark.parametrize("integrator", [i for i in dynamics.INTEGRATORS if i != "rk4"])
def test_every_scheme_converges_to_rk4_as_the_step_shrinks(integrator):
    """Over 3 s of a turning, climbing flight in wind, the distance to RK4 at 10 ms falls when the
    scheme's step falls from 0.1 s to 0.025 s (a consistent scheme of the same equations)."""
    reference = _fly("rk4", 0.01).position_ned
    coarse = float(jnp.linalg.norm(_fly(integrator, 0.1).position_ned - reference))
    fine = float(jnp.linalg.norm(_fly(integrator, 0.025).position_ned - reference))
    assert np.isfinite(coarse) and fine < coarse, (coarse, fine)


def test_an_unknown_integrator_is_a_value_error():
    with pytest.raises(ValueError, match="integrator must be one of"):
        dynamics.step(PARAMS, rest_state(), COMMAND, 0.1, integrator="leapfrog")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--blimps", "0"], "--blimps must be >= 1"),
        (["--reference-dt", "0.003"], "--reference-dt must divide 0.1 s"),
        (["--seconds", "0"], "--seconds must be in"),
    ],
)
def test_the_study_cli_rejects_bad_flags(argv, message):
    from train.common.launch import UsageError, parse

    with pytest.raises(UsageError, match=message):
        integrators.main(parse(integrators.Args, argv))
