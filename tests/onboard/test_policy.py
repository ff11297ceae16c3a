"""Tests of the exported numpy policy (`blimpjax.onboard.policy.NumpyPolicy`) against the JAX quantile
network.

The policy runs on the blimp's onboard computer with numpy alone, so it must pick exactly the
action the trained Flax network picks, and importing it must not pull in JAX.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _no_jax import BLOCK_JAX

from blimpjax.envs.blimp import ACTION_NAMES
from blimpjax.onboard.contract import FORMAT_VERSION
from blimpjax.onboard.layout import OBS_NAMES, OBS_SIZE
from blimpjax.onboard.policy import NumpyPolicy
from train.common.policy_file import export_policy
from train.qrdqn.networks import QuantileNetwork, greedy_action

NUM_ACTIONS = 7  # the "paper" preset
NUM_QUANTILES = 13


@pytest.fixture(scope="module")
def network():
    return QuantileNetwork(NUM_ACTIONS, NUM_QUANTILES)


@pytest.fixture(scope="module")
def params(network):
    return network.init(jax.random.PRNGKey(42), jnp.zeros((1, OBS_SIZE)))


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory, params):
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    assert export_policy(path, params, "paper", NUM_QUANTILES, {"w_track": 0.95}) == path
    return path


@pytest.fixture(scope="module")
def policy(policy_path):
    return NumpyPolicy.load(policy_path)


@pytest.fixture(scope="module")
def observations():
    return np.random.default_rng(0).uniform(-1.0, 1.0, size=(5000, OBS_SIZE)).astype(np.float32)


def test_export_writes_weights_and_metadata(policy_path, params):
    with np.load(policy_path, allow_pickle=False) as data:
        metadata = json.loads(str(data["metadata"]))
        weights = {k: data[k] for k in data.files if k != "metadata"}
    assert metadata["format_version"] == FORMAT_VERSION
    assert metadata["preset"] == "paper"
    assert metadata["num_actions"] == NUM_ACTIONS
    assert metadata["num_quantiles"] == NUM_QUANTILES
    assert metadata["obs_size"] == OBS_SIZE
    assert metadata["obs_names"] == list(OBS_NAMES)
    assert metadata["action_names"] == list(ACTION_NAMES[:NUM_ACTIONS])
    assert metadata["reward_config"] == {"w_track": 0.95}
    expected = {
        f"{layer}/{name}": np.asarray(v)
        for layer, leaves in params["params"].items()
        for name, v in leaves.items()
    }
    assert sorted(weights) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(weights[key], value, err_msg=key)


def test_numpy_quantiles_match_jax_network(policy, network, params, observations):
    expected = np.asarray(network.apply(params, jnp.asarray(observations)))
    got = policy.quantiles(observations)
    assert got.shape == (5000, NUM_ACTIONS, NUM_QUANTILES)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-5)


def test_numpy_greedy_action_matches_jax_network(policy, network, params, observations):
    expected = np.asarray(greedy_action(network.apply(params, jnp.asarray(observations))))
    got = policy.act(observations)
    assert got.shape == (5000,)
    assert np.issubdtype(got.dtype, np.integer)
    np.testing.assert_array_equal(got, expected)
    # A meaningful comparison: the random network does not answer one action everywhere.
    assert len(np.unique(expected)) >= 3


def test_act_on_one_observation_returns_python_int(policy, observations):
    action = policy.act(observations[17])
    assert type(action) is int
    assert 0 <= action < NUM_ACTIONS
    assert action == int(policy.act(observations[:20])[17])
    # A list is accepted like an array.
    assert policy.act(observations[17].tolist()) == action


def test_act_on_a_batch_returns_int_array_of_shape_n(policy, observations):
    actions = policy.act(observations[:3])
    assert isinstance(actions, np.ndarray)
    assert actions.shape == (3,)
    assert np.issubdtype(actions.dtype, np.integer)
    assert policy.act(observations[:6].reshape(2, 3, OBS_SIZE)).shape == (2, 3)


@pytest.mark.parametrize("shape", [(OBS_SIZE - 1,), (OBS_SIZE + 1,), (4, OBS_SIZE - 1), (OBS_SIZE, 4)])
def test_wrong_observation_size_raises_value_error(policy, shape):
    with pytest.raises(ValueError, match=f"{OBS_SIZE} values"):
        policy.act(np.zeros(shape, np.float32))


def test_load_rejects_other_format_version(tmp_path, policy_path):
    with np.load(policy_path, allow_pickle=False) as data:
        contents = {k: data[k] for k in data.files}
    metadata = json.loads(str(contents.pop("metadata")))
    metadata["format_version"] = FORMAT_VERSION + 1
    path = tmp_path / "future.npz"
    np.savez(path, metadata=np.array(json.dumps(metadata)), **contents)
    with pytest.raises(ValueError, match="format"):
        NumpyPolicy.load(path)


# Runs in a fresh interpreter where JAX, Flax (and the rest of the training stack) cannot be imported.
_NO_JAX_SCRIPT = BLOCK_JAX + textwrap.dedent(
    """
    import numpy as np

    from blimpjax.onboard.policy import NumpyPolicy

    policy = NumpyPolicy.load(sys.argv[1])
    obs = np.load(sys.argv[2])
    one = policy.act(obs[0])
    assert type(one) is int, type(one)
    batch = policy.act(obs)
    import blimpjax

    assert blimpjax.NumpyPolicy is NumpyPolicy  # the lazy package attribute works without JAX too
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("ACTIONS", one, " ".join(str(int(a)) for a in batch))
    """
)


def test_numpy_policy_works_without_jax(tmp_path, policy_path, policy, observations):
    obs_path = tmp_path / "obs.npy"
    np.save(obs_path, observations[:50])
    script = tmp_path / "no_jax.py"
    script.write_text(_NO_JAX_SCRIPT)
    result = subprocess.run(
        [sys.executable, str(script), str(policy_path), str(obs_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith("ACTIONS")]
    assert len(lines) == 1, result.stdout
    values = [int(v) for v in lines[0].split()[1:]]
    expected = policy.act(observations[:50])
    assert values[0] == int(expected[0])
    assert values[1:] == expected.tolist()


def test_scalar_observation_raises_value_error(policy):
    with pytest.raises(ValueError, match=f"{OBS_SIZE} values"):
        policy.act(np.float32(0.5))
