"""Episodes drawn ahead: the auto-reset's fresh episodes come from each env's own stream, whenever they are
drawn, and a batch does the drawing only on the steps where some env needs it (`blimpjax.envs.lanes`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import make_config
from blimpjax.envs.lanes import any_lane, where_computed

N, STEPS, EPISODE = 12, 30, 5


def _flight(refill_every_steps: int):
    """N envs of 5-step episodes with staggered clocks, random actions; every step's obs, position, target,
    params and done."""
    env = BlimpEnv(make_config("full", episode_steps=EPISODE), refill_every_steps=refill_every_steps)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), N))
    state.info["steps"] = jnp.arange(N, dtype=jnp.int32) % EPISODE
    actions = jax.random.randint(jax.random.PRNGKey(1), (STEPS, N), 0, env.action_size)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.obs, s.pipeline_state.position_ned, s.info["target_ned"], s.info["params"], s.done)

    return env, state, jax.jit(lambda s: jax.lax.scan(body, s, actions))(state)


@pytest.fixture(scope="module")
def flights():
    return {r: _flight(r) for r in (1, 4, 1000)}


@pytest.mark.exact_codegen  # two programs compared bit for bit (tests/conftest.py)
def test_the_numbers_do_not_depend_on_when_the_episodes_are_drawn(flights):
    # 1000: no refill in the flight, so every episode after the first comes from the in-step draw
    reference = flights[1][2][1]
    assert float(reference[-1].sum()) >= 2 * N  # every env ended at least twice
    for r in (4, 1000):
        for a, b in zip(jax.tree.leaves(reference), jax.tree.leaves(flights[r][2][1]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.exact_codegen  # two programs compared bit for bit (tests/conftest.py)
def test_episode_k_of_an_env_comes_from_its_episode_key_folded_with_k(flights):
    env, start, (final, (_, _, targets, params, done)) = flights[4]
    done = np.asarray(done) > 0
    for i in range(N):
        ends = np.flatnonzero(done[:, i])
        assert len(ends) >= 2
        for k, step in enumerate(ends, start=1):
            _, drawn_params, drawn_target = env.sample_episode(
                jax.random.fold_in(start.info["episode_key"][i], k)
            )
            np.testing.assert_array_equal(np.asarray(targets[step, i]), np.asarray(drawn_target))
            assert float(params.buoyancy[step, i]) == float(drawn_params.buoyancy)
        assert int(final.info["episode_index"][i]) == len(ends)
    # the first episode is the reset's own draw, as without drawing ahead
    _, _, first_target = env.sample_episode(start.info["episode_key"][0])
    np.testing.assert_array_equal(np.asarray(start.info["target_ned"][0]), np.asarray(first_target))


def _counted(flags):
    """where_computed under vmap over `flags`, and how many times its computation ran."""
    calls = []

    def compute(x):
        jax.debug.callback(lambda: calls.append(1))
        return x + 1.0

    out = jax.jit(jax.vmap(lambda f, x: where_computed(f, lambda: compute(x), x)))(
        jnp.asarray(flags), jnp.zeros(len(flags))
    )
    jax.block_until_ready(out)
    jax.effects_barrier()
    return np.asarray(out), len(calls)


def test_a_batch_computes_only_when_some_lane_needs_it():
    out, calls = _counted([False, False, False])
    np.testing.assert_array_equal(out, 0.0)
    assert calls == 0
    out, calls = _counted([False, True, False])
    np.testing.assert_array_equal(out, [0.0, 1.0, 0.0])
    assert calls > 0


def test_any_lane_reduces_every_enclosing_vmap():
    flags = jnp.array([[False, False], [False, True]])
    nested = jax.vmap(jax.vmap(lambda f: where_computed(f, lambda: jnp.float32(1.0), jnp.float32(0.0))))
    np.testing.assert_array_equal(np.asarray(nested(flags)), [[0.0, 0.0], [0.0, 1.0]])
    assert "cond" in str(jax.make_jaxpr(nested)(flags))  # still a conditional, not a select of both
    assert bool(any_lane(jnp.bool_(True))) and not bool(any_lane(jnp.bool_(False)))


def test_refill_period_must_be_positive():
    with pytest.raises(ValueError, match="refill_every_steps"):
        BlimpEnv(refill_every_steps=0)
