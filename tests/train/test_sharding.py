"""Training sharded over devices: 4 host CPU devices agree with 1, each holding only its shard.

The 4-device runs happen in a fresh process (XLA fixes the number of host devices when jax
starts), by tests/train/_sharded_runs.py; the slow test trains across 2 processes with jax.distributed.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from train.qrdqn.trainer import main

ROOT = Path(__file__).resolve().parents[2]


def _python(args: list[str], devices: int, cwd: Path = ROOT) -> subprocess.Popen:
    env = dict(
        os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}"
    )
    pipe = subprocess.PIPE
    return subprocess.Popen([sys.executable, *args], cwd=cwd, env=env, stdout=pipe, stderr=pipe, text=True)


@pytest.fixture(scope="module")
def report() -> dict:
    process = _python([str(ROOT / "tests" / "train" / "_sharded_runs.py")], devices=4)
    out, err = process.communicate(timeout=600)
    assert process.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow  # training on 1 and on 4 host devices in a subprocess: 2 min
def test_four_devices_agree_with_one(report):
    # The same envs with the same keys and the same actions: equal up to XLA's per-shape codegen.
    assert report["env_state_max_diff"] < 1e-6
    assert report["buffer_max_diff"] < 1e-6
    assert report["keys_equal"]
    assert report["episodes"][0] == report["episodes"][1]
    # Gradients: the mean of 4 shards' means instead of one mean, so float reduction order differs.
    assert report["params_changed"] > 1e-3  # learning moved the parameters ...
    assert report["params_max_diff"] < 1e-5  # ... the same way on 1 and on 4 devices
    assert report["target_params_max_diff"] < 1e-5 and report["opt_state_max_diff"] < 1e-5
    np.testing.assert_allclose(report["loss"][0], report["loss"][1], rtol=1e-5)


@pytest.mark.slow  # training on 1 and on 4 host devices in a subprocess: 2 min
def test_each_device_holds_only_its_shard(report):
    # 2 members x 16 envs over 4 devices: 4 envs each; the buffer is (members, slots, envs, obs).
    assert report["env_obs_shards"] == [[d, [2, 4, 10]] for d in range(4)]
    assert report["buffer_obs_shards"] == [[d, [2, 16, 4, 10]] for d in range(4)]
    assert report["window_shards"] == [[d, [2, 2, 4]] for d in range(4)]
    assert report["params_replicated"] and report["params_shards"] == [[d, [2, 64]] for d in range(4)]


@pytest.mark.slow  # training on 1 and on 4 host devices in a subprocess: 2 min
def test_sizes_must_divide_by_the_device_count(report):
    assert report["errors"] == [
        "--num-envs 18 must divide by the number of devices, 4",
        "--batch-size 30 must divide by the number of devices, 4",
    ]


@pytest.mark.parametrize("trainer", ["train.qrdqn", "train.ppo"])
def test_devices_n_makes_n_host_devices_on_a_cpu(trainer):
    """In a fresh process `--devices 3` makes 3 XLA host devices (shown by the size check against them)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    flags = ["--devices", "3", "--num-envs", "16", "--name", "x", "--runs-dir", "/nonexistent/never-written"]
    done = subprocess.run(
        [sys.executable, "-m", trainer, *flags],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=env,
    )
    assert done.returncode == 2 and "--num-envs 16 must divide by the number of devices, 3" in done.stderr, (
        done.stderr[-2000:]
    )


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--devices", "9"], "--devices 9: process 0 has only 1 cpu device(s)"),
        (["--devices", "-1"], "--devices must be >= 0"),
    ],
)
def test_bad_device_flags_are_one_line_errors(flags, message, capsys):
    import jax

    jax.devices()  # JAX is running (as after any earlier test): --devices can no longer add host devices
    assert main(["--num-envs", "16", "--total-steps", "10000", *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("error: ") and len(err.strip().splitlines()) == 1


TINY_FLAGS = "--num-envs 16 --log-every 3 --batch-size 32 --buffer-size 256 --learning-starts 0".split()
TINY_FLAGS += ["--total-steps", "96", "--eval-episodes", "20", "--checkpoint-every", "1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_like_one_with_all_devices(tmp_path):
    """`jax.distributed` across 2 processes of 2 CPU devices each equals 1 process of 4 devices."""
    coordinator = ["--coordinator-address", f"127.0.0.1:{_free_port()}", "--num-processes", "2"]
    host_flags = [*TINY_FLAGS, "--name", "mh", "--devices", "2", *coordinator]
    hosts = [
        _python(["-m", "train.qrdqn", *host_flags, "--process-id", str(i)], 2, tmp_path) for i in range(2)
    ]
    single = _python(["-m", "train.qrdqn", *TINY_FLAGS, "--name", "one", "--devices", "4"], 4, tmp_path)
    for process in [*hosts, single]:
        _, err = process.communicate(timeout=600)
        assert process.returncode == 0, err[-3000:]
    runs = tmp_path / "checkpoints" / "runs"
    assert sorted(p.name for p in (runs / "mh").iterdir()) == sorted(p.name for p in (runs / "one").iterdir())
    with np.load(runs / "mh" / "policy.npz") as a, np.load(runs / "one" / "policy.npz") as b:
        for name in a.files:
            if name != "metadata":
                np.testing.assert_allclose(a[name], b[name], atol=1e-5)
    rows = [(runs / r / "metrics.csv").read_text().splitlines() for r in ("mh", "one")]
    assert len(rows[0]) == len(rows[1]) == 3  # a header and one row per chunk, written once
