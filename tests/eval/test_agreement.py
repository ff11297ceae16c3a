"""eval.score.agreement: the share of demonstrated decisions a policy's greedy action matches, against a
count by hand on synthetic flights, and its errors for bad input."""

from __future__ import annotations

import numpy as np
import pytest

from eval.score.agreement import agreement, main

EPISODES, STEPS, ACTIONS = 2, 5, 7


def _flights(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    before = rng.normal(size=(EPISODES, STEPS, 10)).astype(np.float32)
    after = np.concatenate([before[:, 1:], rng.normal(size=(EPISODES, 1, 10))], axis=1).astype(np.float32)
    alive = np.ones((EPISODES, STEPS), np.float32)
    alive[1, 3:] = 0.0  # the second episode ended after 3 steps
    distance = rng.uniform(0.0, 30.0, size=(EPISODES, STEPS)).astype(np.float32)
    return {
        "obs_before": before,
        "obs": after,
        "action": rng.integers(0, ACTIONS, size=(EPISODES, STEPS)).astype(np.int32),
        "alive": alive,
        "distance_m": distance,
        "start_distance_m": rng.uniform(0.0, 30.0, size=EPISODES).astype(np.float32),
    }


class _ArgmaxOfNewest:
    """A policy whose greedy action is the argmax of the newest observation's first 7 values."""

    obs_stack, num_actions = 3, ACTIONS

    def quantiles(self, stacks: np.ndarray) -> np.ndarray:
        assert stacks.shape[-1] == 3 * 10 + 2 * ACTIONS  # the memory, as the policy reads it
        return np.repeat(stacks[..., :ACTIONS, None], 4, axis=-1)


def test_the_shares_are_counted_over_the_steps_flown():
    flights = _flights()
    radius = 15.0
    got = agreement(flights, _ArgmaxOfNewest(), radius)
    greedy = flights["obs_before"][..., :ACTIONS].argmax(-1)
    same = greedy == flights["action"]
    alive = flights["alive"] > 0
    before = np.concatenate([flights["start_distance_m"][:, None], flights["distance_m"][:, :-1]], axis=1)
    near = alive & (before <= radius)
    assert got["states"] == 8 and got["states_within_radius"] == int(near.sum())
    assert got["all"] == pytest.approx(same[alive].mean())
    assert got["within_radius"] == pytest.approx(same[near].mean())
    assert got["beyond_radius"] == pytest.approx(same[alive & ~near].mean())


def test_on_dagger_flights_the_label_is_the_planners_decision():
    """DAgger's flights hold the action flown and the planner's label; the policy's memory reads the
    actions flown, its greedy action is compared with the label."""
    flights = _flights()
    flights["label"] = (flights["action"] + 1) % ACTIONS
    got = agreement(flights, _ArgmaxOfNewest(), 15.0)
    greedy = flights["obs_before"][..., :ACTIONS].argmax(-1)
    alive = flights["alive"] > 0
    assert got["all"] == pytest.approx((greedy == flights["label"])[alive].mean())


def test_bad_input_is_one_error_line(tmp_path, capsys):
    assert main(["--flights", str(tmp_path / "none.npz"), "checkpoints/main-qrdqn/policy.npz"]) == 2
    assert "no demonstration flights" in capsys.readouterr().err
    partial = tmp_path / "partial.npz"
    np.savez(partial, action=np.zeros((1, 1), np.int32))
    assert main(["--flights", str(partial), "checkpoints/main-qrdqn/policy.npz"]) == 2
    assert "not a demonstration cache (no alive" in capsys.readouterr().err
    flights = tmp_path / "flights.npz"
    np.savez(flights, **_flights())
    assert main(["--flights", str(flights), "--radius-m", "0", "checkpoints/main-qrdqn/policy.npz"]) == 2
    assert "--radius-m 0.0: must be > 0" in capsys.readouterr().err
    assert main(["--flights", str(flights), "checkpoints/ppo-main/policy.npz"]) == 2
    assert "not a QR-DQN policy" in capsys.readouterr().err


def test_a_shipped_policy_reads_the_flights(tmp_path):
    flights = tmp_path / "flights.npz"
    np.savez(flights, **_flights())
    out = tmp_path / "agreement.json"
    assert main(["--flights", str(flights), "checkpoints/main-qrdqn/policy.npz", "--json", str(out)]) == 0
    import json

    row = json.loads(out.read_text())["policies"]["checkpoints/main-qrdqn/policy.npz"]
    assert 0.0 <= row["all"] <= 1.0 and row["states"] == 8
