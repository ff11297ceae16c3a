"""`eval.bench.noise`: the step without its normal draws runs, and the zeros do not outlive its tracing."""

import jax

from eval.bench.noise import draws_per_second, steps_per_second


def test_the_step_without_draws_runs_and_leaves_jax_random_normal_as_it_was():
    normal = jax.random.normal
    assert steps_per_second(num_envs=4, steps=2, repeats=1, draws=False) > 0.0
    assert jax.random.normal is normal
    assert float(jax.numpy.abs(jax.random.normal(jax.random.PRNGKey(0), (64,))).sum()) > 0.0


def test_the_draws_alone_run():
    assert draws_per_second(num_envs=4, steps=2, repeats=1) > 0.0
