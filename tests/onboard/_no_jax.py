"""The head of a script run in a fresh interpreter where JAX, Flax, brax, Optax and the rest of the
training stack cannot be imported (the onboard tests' robot without JAX)."""

import textwrap

BLOCKED = ("jax", "jaxlib", "flax", "optax", "orbax", "brax", "chex", "mujoco")

BLOCK_JAX = textwrap.dedent(
    f"""
    import importlib
    import importlib.abc
    import sys

    BLOCKED = {set(BLOCKED)!r}


    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{{name}} cannot be imported here")
            return None


    sys.meta_path.insert(0, Block())
    for name in ("jax", "flax", "brax", "optax"):
        try:
            importlib.import_module(name)
        except ImportError:
            continue
        raise SystemExit(f"the blocker let {{name}} through")
    """
)
