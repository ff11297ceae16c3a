"""Small files are written whole or not at all (blimpjax.onboard.files.atomic_write, used by results.json,
config.json, metrics.csv's rewrite on resume and policy.npz)."""

from __future__ import annotations

import numpy as np
import pytest

from blimpjax.onboard.files import atomic_write
from blimpjax.onboard.policy import NumpyPolicy
from train.common import rundir
from train.common.policy_file import export_policy


def test_a_write_that_fails_midway_leaves_the_old_file(tmp_path):
    path = tmp_path / "results.json"
    rundir.write_json(path, {"success_rate": 0.5})
    with pytest.raises(RuntimeError), atomic_write(path) as f:
        f.write('{"success_rate": 0.')
        raise RuntimeError("killed")
    assert path.read_text() == '{\n  "success_rate": 0.5\n}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary file left behind


def test_policy_export_replaces_the_file_whole(tmp_path, monkeypatch):
    import jax

    from train.qrdqn.networks import QuantileNetwork

    network = QuantileNetwork(num_actions=7, num_quantiles=3, hidden=4)
    params = network.init(jax.random.PRNGKey(0), np.zeros((1, 10), np.float32))
    path = export_policy(tmp_path / "policy.npz", params, "paper", 3)
    first = NumpyPolicy.load(path).act(np.full(10, 0.1, np.float32))

    def die(file, *args, **kwargs):  # killed inside np.savez, after its first bytes
        if hasattr(file, "write"):
            file.write(b"PK\x03")
        else:
            open(file, "wb").write(b"PK\x03")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", die)
    with pytest.raises(KeyboardInterrupt):
        export_policy(path, jax.tree.map(lambda x: x * 0.0, params), "paper", 3)
    assert NumpyPolicy.load(path).act(np.full(10, 0.1, np.float32)) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.npz"]
