"""Fixtures shared by the test modules, and the XLA setting of the suite.

The suite is bound by compilation, not by running: most tests compile a program (a vmapped env
step, a task flight, a training chunk) and run it briefly. XLA's CPU backend at optimisation
level 0 compiles those programs in about half the time, so the suite runs with it unless the
caller's XLA_FLAGS choose a level (subprocesses inherit it). The HLO, and so the operations and
their order, are the same; only LLVM's code generation is cheaper. One program gives the same
bits run after run, but two different programs of the same arithmetic (the gym env's packed step
and `BlimpEnv.step`) can differ in the last float32 bit at level 0, where at the default level
they agree exactly (tests/integrations/test_gym.py). Timings belong in `python -m eval.bench`, which runs at
XLA's default level.
"""

import os

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="module")
def compilation_cache(tmp_path_factory):
    """JAX's persistent compilation cache in a fresh directory for one module, so a program the
    module compiles twice (a resumed run, a repeated same-seed flight) is compiled once."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax-cache")))
    cc.reset_cache()
    yield
    jax.config.update("jax_compilation_cache_dir", previous)
    cc.reset_cache()


# The modules that take longest (compile-bound), first: with `-n 2 --dist loadfile` (pyproject's
# addopts) each module runs whole on one worker, so the longest ones must not start last.
LONGEST_FIRST = (
    "test_trainer.py",
    "test_controllers.py",
    "test_learning.py",
    "test_ppo.py",
    "test_planner.py",
    "test_residual.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))
