"""Fixtures shared by the test modules."""

import jax
import pytest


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
