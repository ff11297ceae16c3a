"""`eval.score.descent`: its turning table, the figure behind the 0-25 m band of the paper task
(docs/results.md, "The 0-25 m band of the paper preset"), and its command line, one sub-command per
investigation. Turning raises the nose, so the paper preset's strongest descent sinks slower the harder it
turns; a descent that circles (as the teacher's does) pays for it in time."""

from __future__ import annotations

import json

import pytest

from eval.score import descent
from eval.score.descent import TURN_RUDDERS, turning_descents


def test_the_strongest_descent_sinks_slower_the_harder_it_turns():
    rows = turning_descents(settle_s=100.0, measure_s=20.0)
    assert [r["rudder"] for r in rows] == list(TURN_RUDDERS)
    sink = [r["sink_rate_mps"] for r in rows]
    assert sink[0] > 0.8  # straight, at the flap stall and half thrust: about 1 m/s (docs/physics.md)
    assert all(a > b for a, b in zip(sink, sink[1:], strict=False))
    assert rows[0]["turn_radius_m"] is None
    radii = [r["turn_radius_m"] for r in rows[1:]]
    assert all(a > b for a, b in zip(radii, radii[1:], strict=False))  # more rudder, a tighter circle


# What each investigation's report returns (its part of the JSON), called with the flags it reads.
REPORTS = {
    "commands_report": lambda seconds: {"seconds": seconds, "constant_commands": [], "full_preset": []},
    "turning_report": lambda: {"turning_descents": []},
    "balance_report": lambda seconds: {"seconds": seconds, "force_balance": {}},
    "heuristic_report": lambda episodes: {"heuristic": {"episodes": episodes}},
    "low_targets_report": lambda policies, episodes, low_m: {
        "low_target_profile": {"policies": [str(p) for p in policies], "episodes": episodes, "low_m": low_m}
    },
}


@pytest.fixture
def reports(monkeypatch):
    """The reports replaced by REPORTS: the names of those called, in order."""
    called = []
    for name, report in REPORTS.items():

        def record(*args, name=name, report=report):
            called.append(name)
            return report(*args)

        monkeypatch.setattr(descent, name, record)
    return called


@pytest.mark.parametrize(
    "argv, called, keys",
    [
        (
            ["commands", "--seconds", "50"],
            ["commands_report"],
            ["seconds", "constant_commands", "full_preset"],
        ),
        (["turning"], ["turning_report"], ["turning_descents"]),
        (["balance"], ["balance_report"], ["seconds", "force_balance"]),
        (["heuristic", "--episodes", "7"], ["heuristic_report"], ["heuristic"]),
        (["low-targets", "--episodes", "7", "--low-m", "30"], ["low_targets_report"], ["low_target_profile"]),
        # the JSON of the whole study, as before the sub-commands (docs/eval/descent.json)
        (
            ["all", "--seconds", "50", "--episodes", "7", "--low-m", "30"],
            list(REPORTS),
            [
                "seconds",
                "constant_commands",
                "full_preset",
                "turning_descents",
                "force_balance",
                "heuristic",
                "low_target_profile",
            ],
        ),
    ],
)
def test_each_sub_command_runs_its_investigations_and_writes_them(reports, tmp_path, argv, called, keys):
    out = tmp_path / "descent.json"
    assert descent.cli([*argv, "--json", str(out)]) == 0
    assert reports == called
    written = json.loads(out.read_text())
    assert list(written) == keys
    if "seconds" in written:
        assert written["seconds"] == (50.0 if "--seconds" in argv else 200.0)
    if "heuristic" in written:
        assert written["heuristic"] == {"episodes": 7}
    if "low_target_profile" in written:
        assert written["low_target_profile"] == {"policies": [], "episodes": 7, "low_m": 30.0}


def test_low_targets_passes_its_policies(reports, tmp_path):
    policy = tmp_path / "policy.npz"
    policy.write_bytes(b"")
    assert descent.cli(["low-targets", "--policy", str(policy), "--json", str(tmp_path / "out.json")]) == 0
    profile = json.loads((tmp_path / "out.json").read_text())["low_target_profile"]
    assert profile == {"policies": [str(policy)], "episodes": 1000, "low_m": 60.0}


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "Expected one of {commands, turning, balance, heuristic, low-targets, heavy, all}"),
        (["descend"], "Unrecognized options: descend"),
        (["commands", "--seconds", "0"], "--seconds must be > 0 and finite, got 0.0"),
        (["commands", "--episodes", "3"], "Unrecognized or misplaced options: --episodes"),
        (["turning", "--seconds", "100"], "Unrecognized or misplaced options: --seconds"),
        (["balance", "--seconds", "inf"], "--seconds must be > 0 and finite, got inf"),
        (["balance", "--json", "/proc/x"], "--json /proc/x: cannot write there"),
        (["heuristic", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["heuristic", "--low-m", "30"], "Unrecognized or misplaced options: --low-m"),
        (["low-targets", "--low-m", "5"], "--low-m must be above the lowest target altitude, 5 m, got 5.0"),
        (["low-targets", "--policy", "missing.npz"], "--policy missing.npz does not exist"),
        (["all", "--episodes", "x"], "Error parsing --episodes"),
        (["all", "--seconds", "-1"], "--seconds must be > 0 and finite, got -1.0"),
    ],
)
def test_a_bad_flag_is_one_error_line_before_anything_flies(reports, capsys, argv, message):
    assert descent.cli(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and reports == []
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err


def test_the_heuristic_noses_down_toward_a_target_below():
    """Thrust at its 50 %, rudder on the bearing, elevator level, target 50 m below: the elevator is the
    channel furthest from the heuristic's goal (the flap's stall), so it moves: NOSE_DOWN (4)."""
    import jax.numpy as jnp

    from eval.score.descent import heuristic_action

    obs = jnp.zeros(10).at[0].set(0.5).at[7].set(0.5)  # m0 0.5; altitude difference +0.5 (50 m below)
    assert int(heuristic_action(obs)) == 4
    assert int(heuristic_action(obs.at[3].set(-0.49))) == 0  # at the stall already: IDLE
