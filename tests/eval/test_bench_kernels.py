"""`eval.bench.kernels`' alternating timer: the runs in turn each round, and the paired ratio by hand."""

import jax
import jax.numpy as jnp
import pytest

from eval.bench.kernels import alternate, paired_ratio, timed


def test_alternate_runs_each_in_turn_every_round():
    calls = []

    def run(name, seconds):
        def once():
            calls.append(name)
            return seconds

        return once

    rounds = alternate([run("physics", 2.0), run("env", 3.0)], rounds=3)
    assert calls == ["physics", "env"] * 3
    assert rounds == [[2.0, 3.0]] * 3
    with pytest.raises(ValueError, match="rounds"):
        alternate([run("physics", 1.0)], rounds=0)


def test_paired_ratio_is_each_rounds_own_ratio():
    # run 0 does 100 units, run 1 does 50; rounds where both slow down together keep their ratio
    rounds = [[1.0, 1.0], [2.0, 2.0], [1.0, 0.25]]
    # rates of run 1 over run 0: (50 / 1) / (100 / 1) = 0.5, 0.5, (50 / 0.25) / 100 = 2
    assert paired_ratio(rounds, [100.0, 50.0], over=1, under=0) == {"median": 0.5, "min": 0.5, "max": 2.0}
    # the ratio of the bests (200 / 100 = 2) is what a drift between two runs can give; the median is not


def test_timed_compiles_once_and_times_a_run():
    traced = []

    @jax.jit
    def double(x):
        traced.append(1)
        return 2.0 * x

    once = timed(double, (jnp.ones(8),))
    seconds = [once() for _ in range(3)]
    assert len(traced) == 1  # compiled before the first timed run, not again
    assert all(s > 0.0 for s in seconds)
