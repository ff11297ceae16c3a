"""`eval.bench.startup.stages`: JAX's own events time a program's first call, and a second call costs none."""

import jax
import jax.numpy as jnp

from eval.bench.startup import stages


def test_a_first_call_is_traced_lowered_and_compiled_and_a_second_is_not():
    program = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cumsum(x))
    x = jnp.arange(7.0)
    first, second = stages(lambda: program(x)), stages(lambda: program(x))
    assert first["trace_s"] > 0.0 and first["lower_s"] > 0.0 and first["compile_s"] > 0.0, first
    assert first["wall_s"] >= first["trace_s"] + first["compile_s"] - 0.02
    assert second["trace_s"] == second["lower_s"] == second["compile_s"] == 0.0, second
