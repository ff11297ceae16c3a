"""A policy file is a contract: every reader refuses a damaged `policy.npz` with one line naming the file
and its first problem (`blimpjax.onboard.contract`), and the CLIs turn that line into exit status 2.

Before the check existed, these files loaded or failed deep inside numpy, zipfile or JAX: a truncated
or empty file raised BadZipFile / EOFError, a missing bias a KeyError, a short kernel a broadcast
error, and NaN or inf weights, an extra array, an integer kernel or metadata that contradicts the
preset loaded and flew: run against the code before the check, 15 of the 16 reader cases and the 3 CLI
cases fail (only an unknown format version was refused before; the transposed kernel and the obs stack
not the kernel's were added after that run, and load there too)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from blimpjax.onboard.policy import NumpyPolicy

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "main-qrdqn" / "policy.npz"
# a shipped file written before the actuation was recorded
UNRECORDED = SHIPPED.parents[1] / "paper-qrdqn" / "policy.npz"


def _parts() -> tuple[dict, dict]:
    with np.load(SHIPPED, allow_pickle=False) as data:
        return json.loads(str(data["metadata"])), {k: data[k] for k in data.files if k != "metadata"}


def _write(path: Path, metadata: dict | str | None, weights: dict) -> Path:
    extra = (
        {}
        if metadata is None
        else {"metadata": np.array(metadata if isinstance(metadata, str) else json.dumps(metadata))}
    )
    np.savez(path, **extra, **weights)
    return path


def _damaged(kind: str, path: Path) -> Path:
    metadata, weights = _parts()
    if kind == "truncated":
        path.write_bytes(SHIPPED.read_bytes()[: SHIPPED.stat().st_size // 2])
        return path
    if kind == "empty":
        path.write_bytes(b"")
        return path
    if kind == "missing bias":
        del weights["dense_0/bias"]
    elif kind == "kernel a column short":
        weights["dense_0/kernel"] = weights["dense_0/kernel"][:, :-1]
    elif kind == "every weight NaN":
        weights = {k: np.full_like(v, np.nan) for k, v in weights.items()}
    elif kind == "inf biases":
        weights = {k: np.full_like(v, np.inf) if k.endswith("bias") else v for k, v in weights.items()}
    elif kind == "an extra array":
        weights["extra"] = np.zeros(3, np.float32)
    elif kind == "an integer kernel":
        weights["dense_1/kernel"] = weights["dense_1/kernel"].astype(np.int32)
    elif kind == "a transposed kernel":
        weights["dense_2/kernel"] = weights["dense_2/kernel"].T
    elif kind == "obs stack not the kernel's":
        metadata["obs_stack"] = 2
    elif kind == "unknown preset":
        metadata["preset"] = "zeppelin"
    elif kind == "actions not the preset's":
        metadata["num_actions"] = 9
    elif kind == "obs stack 0":
        metadata["obs_stack"] = 0
    elif kind == "unknown core":
        metadata["core"] = "lstm"
    elif kind == "quantiles not the network's":
        metadata["num_quantiles"] = 12
    elif kind == "no metadata":
        metadata = None
    elif kind == "metadata not JSON":
        metadata = "{not json"
    elif kind == "unknown format":
        metadata["format_version"] = 9
    return _write(path, metadata, weights)


# kind -> a fragment of the one-line error; the shipped main job reads 61 inputs (4 observations of 10 and
# 3 actions of 7)
CASES = {
    "truncated": "not a readable policy file",
    "empty": "not a readable policy file",
    "missing bias": "dense_0/bias is missing",
    "kernel a column short": "dense_0/kernel is (61, 63), the metadata implies (61, 64)",
    "every weight NaN": "dense_0/kernel has 3904 non-finite values",
    "inf biases": "dense_0/bias has 64 non-finite values",
    "an extra array": "extra is not an array this policy uses",
    "an integer kernel": "dense_1/kernel is int32, not a float array",
    "a transposed kernel": "dense_2/kernel is (91, 64), the metadata implies (64, 91)",
    "obs stack not the kernel's": "dense_0/kernel is (61, 64), the metadata implies (27, 64)",
    "unknown preset": "unknown preset 'zeppelin'",
    "actions not the preset's": "num_actions is 9; the paper preset has 7 actions",
    "obs stack 0": "obs_stack is 0, not a positive integer",
    "unknown core": "unknown network core 'lstm'",
    "quantiles not the network's": "dense_2/kernel is (64, 91), the metadata implies (64, 84)",
    "no metadata": "not a readable policy file (no metadata)",
    "metadata not JSON": "not a readable policy file",
    "unknown format": "policy format 9 is not one this reader knows",
}


@pytest.mark.parametrize("kind", list(CASES))
def test_every_reader_refuses_a_damaged_file_with_one_line(kind, tmp_path):
    from blimpjax.control.controllers import load_controller
    from blimpjax.onboard.loop import OnboardController

    path = _damaged(kind, tmp_path / "policy.npz")
    for read in (NumpyPolicy.load, OnboardController.from_npz, lambda p: load_controller(str(p))):
        with pytest.raises(ValueError) as error:
            read(path)
        message = str(error.value)
        assert message.startswith(str(path)) and "\n" not in message, message
        assert CASES[kind] in message, message


@pytest.mark.parametrize("kind", ["kernel a column short", "every weight NaN", "an extra array"])
def test_the_cli_says_it_in_one_line_and_exits_2(kind, tmp_path):
    from eval.score import success

    path = _damaged(kind, tmp_path / "policy.npz")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = success.main([str(path), "--episodes", "1"])
    lines = err.getvalue().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err.getvalue()
    assert CASES[kind] in lines[0] and "Traceback" not in out.getvalue() + err.getvalue()


def test_every_shipped_policy_passes():
    shipped = sorted(SHIPPED.parents[1].glob("*/policy.npz"))
    assert len(shipped) >= 4
    for path in shipped:
        NumpyPolicy.load(path)


def test_a_policy_flies_the_actuation_it_was_trained_with(tmp_path, monkeypatch, capsys):
    """A tiny run at non-default increments and ticks per step: the file records them, and the onboard
    loop and the JAX controller fly them; a file from before the record keeps its preset's, with a note."""
    from blimpjax.control.controllers import load_controller
    from blimpjax.onboard.loop import OnboardController
    from train.qrdqn import trainer as qrdqn

    flags = (
        "--num-envs 16 --log-every 2 --batch-size 32 --buffer-size 256 --learning-starts 0 --total-steps 64"
    )
    flags += " --eval-episodes 4 --thrust-increment 0.02 --fin-increment 0.05 --ticks-per-step 4 --name a"
    flags += " --num-evals 0"  # no greedy curve: its 128-episode flights are not what this test reads
    monkeypatch.chdir(tmp_path)
    with contextlib.redirect_stdout(io.StringIO()):
        assert qrdqn.main(flags.split()) == 0
    path = tmp_path / "checkpoints" / "runs" / "a" / "policy.npz"
    trained = {"thrust_increment": 0.02, "fin_increment": 0.05, "ticks_per_step": 4}
    recorded = NumpyPolicy.load(path).metadata["actuation"]
    onboard = OnboardController.from_npz(path).actuation
    config = load_controller(str(path)).config
    for name, value in trained.items():
        assert recorded[name] == pytest.approx(value), name
        assert getattr(onboard, name) == pytest.approx(value), name
        assert float(getattr(config, name)) == pytest.approx(value), name
    assert tuple(onboard.thrust_range) == (0.0, 0.5) and onboard.dt == 0.1 and onboard.increment_per_tick
    assert "records no actuation" not in capsys.readouterr().err
    old = OnboardController.from_npz(UNRECORDED).actuation
    assert old.ticks_per_step == 5 and old.thrust_increment == pytest.approx(0.01)
    assert (
        capsys.readouterr().err.strip()
        == f"note: {UNRECORDED} records no actuation: its preset's, with its increments"
    )


def test_weights_of_another_float_width_are_cast_not_refused(tmp_path):
    metadata, weights = _parts()
    wide = _write(tmp_path / "wide.npz", metadata, {k: v.astype(np.float64) for k, v in weights.items()})
    obs = np.linspace(-1, 1, 10, dtype=np.float32)
    assert NumpyPolicy.load(wide).act(obs) == NumpyPolicy.load(SHIPPED).act(obs)
