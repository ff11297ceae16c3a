"""A retrace is a test failure: the env step and the trainer's compiled chunk are traced once, and
then called again and again on their own outputs (`chex.assert_max_traces`).

A program that retraces on its own output (a weak type that becomes strong, an int that becomes a
float, a pytree whose structure changes after a step) compiles anew on every call: on the trainer's
chunk that is a compilation every 50 iterations, on the gym env's step one per step.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import pytest

from blimpjax import BlimpEnv, make_config
from train.common import sweep
from train.common.sharding import stack
from train.qrdqn import trainer as qrdqn
from train.qrdqn.trainer import compile_train, make_args

TINY = dict(num_envs=16, log_every=2, batch_size=32, buffer_size=256, learning_starts=0)
TINY |= dict(total_steps=16 * 2 * 2, eval_episodes=0, gradient_steps=1, n_step=2)


@pytest.fixture
def counted_train(monkeypatch):
    """compile_train whose `update` counts its traces: a second trace raises AssertionError."""
    chex.clear_trace_counter()
    make_train = qrdqn.make_train

    def counted(*args, **kwargs):
        init, update, network = make_train(*args, **kwargs)
        return init, chex.assert_max_traces(update, n=1), network

    monkeypatch.setattr(qrdqn, "make_train", counted)
    args = make_args(**TINY)
    start, chunk, _ = compile_train(args, jax.devices()[:1], donate=False)
    configs = stack(sweep.env_configs(args.env))
    runner = start(configs, jnp.stack([jax.random.PRNGKey(0)]))
    yield configs, runner, chunk
    chex.clear_trace_counter()


def test_the_training_chunk_is_traced_once_over_many_chunks(counted_train):
    configs, runner, chunk = counted_train
    for _ in range(3):
        runner, summary = chunk(configs, runner)
    chex.assert_tree_all_finite(summary["loss"])
    # The guard is live: a runner of another dtype is another program, and so a second trace.
    with pytest.raises(AssertionError, match="traced > 1 times"):
        chunk(configs, runner.replace(loss=runner.loss.astype(jnp.float16)))


@pytest.mark.parametrize("preset", ["paper", "full"])
def test_the_env_step_is_traced_once_on_its_own_outputs(preset):
    chex.clear_trace_counter()
    env = BlimpEnv(make_config(preset))
    step = jax.jit(jax.vmap(chex.assert_max_traces(env.step, n=1)))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
    actions = jnp.arange(8, dtype=jnp.int32) % env.action_size
    for _ in range(3):  # the reset's state, then the step's own, twice
        state = step(state, actions)
    chex.assert_shape(state.obs, (8, env.observation_size))
    chex.assert_tree_all_finite(state.metrics)
    chex.clear_trace_counter()
