"""eval.score.faults: the fault grammar, the fault model on a hand-made history, the onboard flight without
faults equal to the env's, and a 5 s GPS dropout in the middle of the square that main-qrdqn still
completes with finite commands."""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from eval.score import faults
from eval.score.faults import Fault, Measurement, measure, parse_fault
from eval.score.tasks import Condition
from train.common.launch import UsageError

ROOT = Path(__file__).resolve().parents[2]
MAIN = ROOT / "checkpoints" / "main-qrdqn" / "policy.npz"
RESIDUAL = ROOT / "checkpoints" / "residual-qrdqn" / "policy.npz"


@pytest.mark.parametrize(
    "spec, fault",
    [
        ("gps-dropout:5@60", Fault("gps-dropout", 60.0, 5.0)),
        ("nan:attitude:1.5@10", Fault("nan", 10.0, 1.5, what="attitude")),
        ("position-step:10@60", Fault("position-step", 60.0, math.inf, value=10.0)),
        ("position-step:-3:20", Fault("position-step", 0.0, 20.0, value=-3.0)),
        ("delay:0.3", Fault("delay", 0.0, math.inf, value=0.3)),
        ("imu-freeze:4@100", Fault("imu-freeze", 100.0, 4.0)),
    ],
)
def test_the_grammar_reads_every_kind(spec, fault):
    assert parse_fault(spec) == fault


@pytest.mark.parametrize(
    "spec",
    [
        "gps-dropout",
        "gps-dropout:0@5",
        "nan:speed:1@2",
        "nan:position@2",
        "delay:20",
        "wind:3",
        "delay:x",
        "imu-freeze:2@-1",
        "gps-dropout:nan@3",
        "position-step:1:2:3",
    ],
)
def test_a_bad_spec_is_one_usage_error_with_the_grammar(spec):
    with pytest.raises(UsageError) as error:
        parse_fault(spec)
    message = str(error.value)
    assert message.startswith(f"--fault {spec!r}") and "gps-dropout:D@T" in message and "\n" not in message


@given(st.text(max_size=30))
def test_any_text_parses_or_is_a_usage_error(spec):
    try:
        parse_fault(spec)
    except UsageError:
        pass


def _history(ticks: int) -> list[Measurement]:
    """A blimp moving 1 m north per tick of 0.1 s, its attitude turning with time."""
    return [
        Measurement(
            np.array([float(i), 0.0, -50.0]),
            np.array([10.0, 0.0, 0.0]),
            np.array([1.0, 0.0, 0.0, 0.001 * i]),
            np.array([100.0, 0.0, -50.0]),
            np.zeros(8),
        )
        for i in range(ticks)
    ]


def test_the_fault_model_on_a_hand_made_history():
    history = _history(101)  # 0 to 10 s
    now = measure(history, 0.1, 10.0, [])
    assert now.position_ned_m[0] == 100.0
    late = measure(history, 0.1, 10.0, [parse_fault("delay:0.3")])
    assert late.position_ned_m[0] == 97.0 and late.attitude[3] == pytest.approx(0.097)
    assert measure(history, 0.1, 10.0, [parse_fault("delay:0.3@11")]).position_ned_m[0] == 100.0
    gone = measure(history, 0.1, 10.0, [parse_fault("gps-dropout:5@8")])
    assert gone.position_ned_m is None and gone.velocity_ned_mps is None
    assert measure(history, 0.1, 10.0, [parse_fault("gps-dropout:2@8")]).position_ned_m is not None  # over
    stepped = measure(history, 0.1, 10.0, [parse_fault("position-step:10@5")])
    np.testing.assert_array_equal(stepped.position_ned_m, [110.0, 0.0, -50.0])
    frozen = measure(history, 0.1, 10.0, [parse_fault("imu-freeze:5@6")])
    np.testing.assert_array_equal(frozen.attitude, history[60].attitude)
    nan = measure(history, 0.1, 10.0, [parse_fault("nan:target:1@10")])
    assert np.all(np.isnan(nan.target_ned_m)) and nan.position_ned_m[0] == 100.0


@pytest.fixture(scope="module")
def calm_flight():
    """120 s of the square, no fault."""
    return faults.fly(str(MAIN), "square", [], Condition(), seed=0, duration_s=120.0)


def test_without_faults_the_onboard_flight_is_the_envs(calm_flight):
    assert calm_flight["modes"] == ["policy"] * 240 and calm_flight["non_finite_commands"] == 0
    # Positions are float32 at ~100 m (7.6e-6 m a bit), and numpy and XLA round apart over 240 steps: the
    # shipped agent's two flights differ by 3.2e-5 m at XLA's default level and 1.4e-4 m at the suite's
    # level 0 (tests/conftest.py). An agent whose onboard flight took another action at a near-tie ended
    # 5.8 m from its env flight.
    difference = faults.env_difference_m(str(MAIN), "square", calm_flight, Condition(), 0)
    assert difference < 1e-3
    # Meaningful: the blimp flew (the first waypoint, 70 m away, registered within 120 s)
    assert calm_flight["run"]["waypoint_index"][-1] >= 1


def test_a_gps_dropout_mid_square_dead_reckons_and_the_square_completes():
    flight = faults.fly(str(MAIN), "square", [parse_fault("gps-dropout:5@60")], Condition())
    summary = faults.failsafe_summary(flight)
    assert summary["seconds_in_mode"]["dead-reckoning"] == 5.0 and summary["longest_failsafe_s"] == 0.0
    assert summary["faults_seen"] == {
        "position_ned_m missing: dead-reckoned": 10,
        "velocity_ned_mps missing: dead-reckoned": 10,
    }
    assert summary["non_finite_commands"] == 0
    metrics = faults.task_metrics(faults.TASKS["square"], flight["run"])
    assert metrics["completed"] and not metrics["crashed"]


def test_a_nan_burst_is_held_then_flown_safe():
    flight = faults.fly(str(MAIN), "hover", [parse_fault("nan:position:4@10")], Condition(), duration_s=20.0)
    modes = flight["modes"]
    assert modes[20:28] == ["hold"] * 4 + ["safe"] * 4 and modes[28:] == ["policy"] * 12
    assert faults.failsafe_summary(flight)["longest_failsafe_s"] == 4.0


def _cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = faults.main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.parametrize(
    "argv, message",
    [
        ([str(MAIN), "--fault", "gps-dropout"], "gps-dropout takes one duration"),
        ([str(RESIDUAL)], "a residual policy sends a PID command every tick"),
        (["nowhere.npz"], "nowhere.npz: no such policy file"),
        ([str(MAIN), "--hold-s", "-1"], "--hold-s must be finite and >= 0 s"),
    ],
)
def test_the_cli_says_what_is_wrong_in_one_line(argv, message):
    rc, out, err = _cli(argv)
    lines = err.strip().splitlines()
    assert rc == 2 and lines[-1].startswith("error: ") and message in lines[-1], err
    assert "Traceback" not in out + err
