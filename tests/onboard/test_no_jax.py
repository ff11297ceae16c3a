"""blimpjax/onboard/ runs on a robot's computer with numpy alone: in a fresh interpreter where jax,
flax, brax, optax (and the rest of the training stack) cannot be imported, every module of the folder
imports, and every shipped policy file flies a short closed loop through `OnboardController`, with
the same actions and commands as in this process."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from _no_jax import BLOCK_JAX

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "checkpoints").glob("*/policy.npz"))

_FLIGHT = textwrap.dedent(
    """
    import numpy as np

    from blimpjax.onboard.loop import OnboardController


    def fly(path, steps=12):
        # a blimp drifting north-east and sinking: the decisions see a changing state
        controller = OnboardController.from_npz(path)
        controller.reset()
        command = controller.idle_command()
        target = np.array([60.0, 40.0, -80.0])
        out = []
        for k in range(steps):
            position = np.array([0.4 * k, 0.2 * k, -50.0 + 0.3 * k])
            velocity = np.array([0.8, 0.4, 0.6])
            angle = 0.05 * k
            quaternion = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])
            decision = controller.step(position, velocity, quaternion, command, target)
            sent = decision.tick_commands
            if controller.residual:
                rates = np.zeros(3)
                sent = np.stack(
                    [controller.tick_command(c, position, velocity, quaternion, rates, target) for c in sent]
                )
            command = decision.command
            action = np.asarray(decision.action, np.float64).ravel().tolist()
            out.append({"action": action, "sent": sent.astype(np.float64).tolist()})
        return out
    """
)

_SCRIPT = (
    BLOCK_JAX
    + textwrap.dedent(
        """
    import json
    import pkgutil

    import blimpjax.onboard

    modules = [m.name for m in pkgutil.iter_modules(blimpjax.onboard.__path__, "blimpjax.onboard.")]
    for name in modules:
        importlib.import_module(name)
    """
    )
    + _FLIGHT
    + textwrap.dedent(
        """
    flights = {path: fly(path) for path in sys.argv[1:]}
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print(json.dumps({"modules": modules, "flights": flights}))
    """
    )
)


@pytest.fixture(scope="module")
def without_jax(tmp_path_factory):
    script = tmp_path_factory.mktemp("no-jax") / "fly.py"
    script.write_text(_SCRIPT)
    done = subprocess.run(
        [sys.executable, str(script), *map(str, SHIPPED)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_every_onboard_module_imports_without_jax(without_jax):
    folder = ROOT / "blimpjax" / "onboard"
    expected = sorted(f"blimpjax.onboard.{p.stem}" for p in folder.glob("*.py") if p.stem != "__init__")
    assert sorted(without_jax["modules"]) == expected


@pytest.mark.parametrize("path", SHIPPED, ids=[p.parent.name for p in SHIPPED])
def test_a_shipped_policy_flies_without_jax_as_it_does_here(without_jax, path):
    scope: dict = {}
    exec(compile(_FLIGHT, "flight", "exec"), scope)
    here = scope["fly"](path)
    there = without_jax["flights"][str(path)]
    assert len(there) == len(here) == 12
    for k, (a, b) in enumerate(zip(there, here, strict=True)):
        assert a["action"] == b["action"], k
        np.testing.assert_allclose(a["sent"], b["sent"], atol=1e-7, err_msg=f"step {k}")
    sent = np.array([s["sent"] for s in there])
    assert np.all(np.isfinite(sent)) and np.abs(sent).max() <= 1.0 + 1e-6


def test_the_shipped_policies_include_each_kind():
    names = {p.parent.name for p in SHIPPED}
    assert {"main-qrdqn", "ppo-main", "residual-qrdqn", "robust-qrdqn"} <= names
