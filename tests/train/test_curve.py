"""The greedy learning curve of train.qrdqn --num-evals (train/common/evaluate.py, train/common/logs.py):
which chunks evaluate, where a curve first reaches a threshold, the evaluation against the trainers' own,
and an older run's metrics.csv resumed under the newer header."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from blimpjax.control.controllers import load_controller
from train.common import logs
from train.common.evaluate import curve_evaluator, eval_chunks, evaluate_policy
from train.common.sharding import stack


def test_eval_chunks_are_spread_evenly_and_end_on_the_last_chunk():
    # the main job: 24 M steps in chunks of 4096 x 50
    chunks = eval_chunks(24, 117)
    assert len(chunks) == 24 and chunks[-1] == 117 and chunks[0] == 5
    gaps = {b - a for a, b in zip(chunks, chunks[1:], strict=False)}
    assert gaps <= {4, 5}
    assert eval_chunks(24, 2) == [1, 2]  # at most one per chunk
    assert eval_chunks(1, 7) == [7]
    assert eval_chunks(0, 7) == []


def _row(steps: int, wall: float, success: str, eval_s: str | None = "0.0") -> dict[str, str]:
    row = {"env_steps": str(steps), "wall_s": str(wall), "greedy_success_rate": success}
    if eval_s is not None:
        row["eval_s"] = eval_s
    return row


def test_first_reached_takes_the_first_row_at_or_over_each_threshold():
    rows = [
        _row(100, 10.0, "", "0.0"),  # a chunk without an evaluation
        _row(200, 20.0, "0.5000", "2.0"),  # exactly 0.5 counts
        _row(300, 30.0, "0.4000", "2.5"),
        _row(400, 40.0, "0.8500", "3.0"),
        _row(500, 50.0, "0.9100", "3.5"),
    ]
    first = logs.first_reached(rows, "greedy_success_rate")
    assert first == {
        "0.5": {"env_steps": 200, "wall_s": 20.0, "training_s": 18.0},
        "0.8": {"env_steps": 400, "wall_s": 40.0, "training_s": 37.0},
        "0.9": {"env_steps": 500, "wall_s": 50.0, "training_s": 46.5},
    }
    # never reached: None; a log without eval_s (train.ppo) has no training_s
    first = logs.first_reached([_row(100, 5.0, "0.6", None)], "greedy_success_rate", (0.5, 0.95))
    assert first == {"0.5": {"env_steps": 100, "wall_s": 5.0}, "0.95": None}


def test_the_curves_evaluation_is_the_trainers_on_the_same_episodes():
    """Every member of the vmapped curve evaluation flies what evaluate_policy flies alone, on the final
    evaluation's key and under the observation noise asked for."""
    controller = load_controller("checkpoints/main-qrdqn/policy.npz")
    configs = [controller.config.replace(obs_noise_std=0.0), controller.config.replace(w_success=2.0)]
    fly = curve_evaluator(lambda p: controller, stack(configs), 3, 16, 0.05)
    got = jax.tree.map(lambda x: x.tolist(), fly(jnp.zeros(2)))
    noisy = controller.config.replace(obs_noise_std=0.05)
    want = evaluate_policy(controller, noisy, jax.random.PRNGKey(10_003), 16)
    assert 0.5 < float(want["success_rate"]) < 1.0  # the check below can tell episodes apart
    for i in range(2):
        assert got["success_rate"][i] == pytest.approx(float(want["success_rate"]))
        assert got["held_rate"][i] == pytest.approx(float(want["held_rate"]), abs=1e-6)


def test_a_resumed_older_log_takes_the_newer_header(tmp_path):
    path = tmp_path / "metrics.csv"
    old_header = logs.CSV_HEADER.rsplit(",greedy_success_rate", 1)[0]
    path.write_text(old_header + "\n0,0,0,1,32\n0,0,0,2,64\n")
    logs.MetricsLog(path, logs.CSV_HEADER, chunk_column=3, resume_from=1)
    assert path.read_text() == logs.CSV_HEADER + "\n0,0,0,1,32\n"
    # a header that is not an older one of ours stays as it is
    path.write_text("a,b\n0,0,0,1\n")
    logs.MetricsLog(path, logs.CSV_HEADER, chunk_column=3, resume_from=1)
    assert path.read_text() == "a,b\n0,0,0,1\n"
