"""The onboard loop's measurement checks and failsafe (`blimpjax.onboard.checks`, `OnboardController.step`):
a wrong shape or type is one ValueError naming the argument; a bad or missing value is a reported fault
whose commands are the failsafe's (the last good command for `hold_s`, then the safe command); a missing
position is dead-reckoned first; no decision, for any measurements, holds a non-finite command. numpy only:
the shipped policy files, no JAX."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blimpjax.onboard.checks import Failsafe
from blimpjax.onboard.loop import OnboardController

ROOT = Path(__file__).resolve().parents[2]
MAIN = ROOT / "checkpoints" / "main-qrdqn" / "policy.npz"
ROBUST = ROOT / "checkpoints" / "robust-qrdqn" / "policy.npz"  # obs_stack 4: a memory
RESIDUAL = ROOT / "checkpoints" / "residual-qrdqn" / "policy.npz"

POSITION = np.array([0.0, 0.0, -50.0])
VELOCITY = np.array([1.0, 0.5, 0.1])
QUATERNION = np.array([math.cos(0.2), 0.0, 0.0, math.sin(0.2)])
TARGET = np.array([60.0, 40.0, -80.0])


@pytest.fixture()
def controller() -> OnboardController:
    c = OnboardController.from_npz(MAIN)
    c.reset()
    return c


def good_step(c: OnboardController, held, k: int = 0, **changes):
    """A step at a blimp drifting north-east (k: the step's index) from the command `held`, with `changes`
    replacing measurements."""
    values = {
        "position_ned_m": POSITION + VELOCITY * 0.5 * k,
        "velocity_ned_mps": VELOCITY,
        "attitude": QUATERNION,
        "command": held,
        "target_ned_m": TARGET,
    } | changes
    return c.step(**values)


def fly_good(c: OnboardController, steps: int):
    command = c.idle_command()
    for k in range(steps):
        decision = good_step(c, command, k)
        assert decision.fault is None and decision.mode == "policy"
        command = decision.command
    return command


# ----- the probe table: every row a one-line ValueError or a reported fault with a safe command -----

FAULTS = {
    "position with a NaN": ({"position_ned_m": [np.nan, 0.0, -50.0]}, "position_ned_m holds NaN"),
    "velocity with an inf": ({"velocity_ned_mps": [np.inf, 0.0, 0.0]}, "velocity_ned_mps holds inf"),
    "quaternion all zeros": ({"attitude": [0.0, 0.0, 0.0, 0.0]}, "attitude not of unit norm (norm 0"),
    "target with a NaN": ({"target_ned_m": [np.nan, 0.0, -50.0]}, "target_ned_m holds NaN"),
    "command with a NaN": ({"command": [np.nan] * 8}, "command holds NaN"),
    "position 1e30 m away": (
        {"position_ned_m": [1e30, 0.0, -50.0]},
        "position_ned_m too far from the target (1e+30 m > 2000 m)",
    ),
    "a speed of 100 m/s": (
        {"velocity_ned_mps": [100.0, 0.0, 0.0]},
        "velocity_ned_mps too fast (100 m/s > 30 m/s)",
    ),
    "command out of range": ({"command": [0.9, 0, 0, 0, 0, 0, 0, 0]}, "command outside its range"),
}


@pytest.mark.parametrize("case", list(FAULTS))
def test_every_bad_value_is_a_reported_fault_with_the_failsafes_finite_command(case, controller):
    changes, reason = FAULTS[case]
    last_good = fly_good(controller, 4)
    decision = good_step(controller, last_good, 4, **changes)
    assert decision.fault is not None and reason in decision.fault, decision.fault
    assert "\n" not in decision.fault
    assert decision.mode == "hold" and decision.action is None and decision.observation is None
    # the hold flies the last good command, on every tick
    np.testing.assert_array_equal(decision.tick_commands, np.repeat(last_good[None], 5, 0))
    assert np.all(np.isfinite(decision.tick_commands))


@pytest.mark.parametrize("case", list(FAULTS))
def test_a_fault_at_the_first_call_flies_the_safe_command(case, controller):
    changes, _ = FAULTS[case]
    decision = good_step(controller, controller.idle_command(), **changes)
    assert decision.mode == "safe"
    np.testing.assert_array_equal(decision.command, controller.safe_command())


PROGRAMMING_ERRORS = {
    "position of 2 values": (
        {"position_ned_m": [0.0, 1.0]},
        "position_ned_m must be shape (3,), got shape (2,)",
    ),
    "a 4x1 quaternion": ({"attitude": np.ones((4, 1))}, "attitude must be shape (4,) or shape (3,)"),
    "7 commands": ({"command": np.zeros(7)}, "command must be shape (8,), got shape (7,)"),
    "a target as text": ({"target_ned_m": "north"}, "target_ned_m must be shape (3,)"),
    "no target": ({"target_ned_m": None}, "target_ned_m is None"),
}


@pytest.mark.parametrize("case", list(PROGRAMMING_ERRORS))
def test_a_wrong_shape_or_type_is_one_value_error_naming_the_argument(case, controller):
    changes, message = PROGRAMMING_ERRORS[case]
    with pytest.raises(ValueError) as error:
        good_step(controller, controller.idle_command(), **changes)
    assert message in str(error.value) and "\n" not in str(error.value), str(error.value)


def test_a_quaternion_near_unit_norm_is_renormalised(controller):
    c2 = OnboardController.from_npz(MAIN)
    a = good_step(controller, controller.idle_command())
    b = good_step(c2, c2.idle_command(), attitude=QUATERNION * 1.05)
    assert b.fault is None
    np.testing.assert_allclose(b.observation, a.observation, atol=1e-6)


# ----- the failsafe's timeline -----


def test_hold_then_safe_then_the_policy_again(controller):
    last_good = fly_good(controller, 4)
    hold_steps = round(controller.failsafe.hold_s / controller.step_s)  # 2 s of 0.5 s steps: 4
    modes, commands = [], []
    command = last_good
    for k in range(4, 4 + 10):
        decision = good_step(controller, command, k, position_ned_m=[np.nan] * 3)
        modes.append(decision.mode)
        commands.append(decision.command)
        command = decision.command
    assert modes == ["hold"] * hold_steps + ["safe"] * (10 - hold_steps)
    np.testing.assert_array_equal(commands[0], last_good)
    np.testing.assert_array_equal(commands[-1], controller.safe_command())
    # motors idle, fins neutral
    assert np.all(controller.safe_command()[[0, 1, 2, 4, 5, 6, 7]] == 0.0)
    decision = good_step(controller, command, 14)
    assert decision.mode == "policy" and decision.fault is None and decision.action is not None
    # the command ramps on from the safe command, as the policy's action moves it
    np.testing.assert_array_equal(decision.command, controller.command_after(command, decision.action))


def test_a_missing_position_is_dead_reckoned_then_a_fault(controller):
    fly_good(controller, 4)
    since = controller.clock_s - controller.step_s  # the last good position's time
    last = POSITION + VELOCITY * 0.5 * 3
    reference = OnboardController.from_npz(MAIN)
    command = controller.idle_command()
    modes, faults = [], []
    for k in range(4, 4 + 14):
        decision = good_step(controller, command, k, position_ned_m=None, velocity_ned_mps=None)
        modes.append(decision.mode)
        faults.append(decision.fault)
        if decision.mode == "dead-reckoning":
            assert "position_ned_m missing: dead-reckoned" in decision.fault
            # the observation of the last good position moved on with the last good velocity
            estimate = last + VELOCITY * (controller.clock_s - controller.step_s - since)
            expected = reference.observation(estimate, VELOCITY, QUATERNION, command, TARGET)
            np.testing.assert_allclose(decision.observation, expected, atol=1e-6)
        command = decision.command
    reckoned = round(controller.failsafe.dead_reckoning_s / controller.step_s)  # 5 s: 10 steps
    assert modes[:reckoned] == ["dead-reckoning"] * reckoned
    assert modes[reckoned:] == ["hold"] * 4, modes
    # the first step past 5 s (5.5 s after the last good position), and the velocity too
    assert faults[reckoned] == "position_ned_m missing (for 5.5 s); velocity_ned_mps missing (for 5.5 s)"


def test_a_missing_position_at_the_start_is_a_fault(controller):
    decision = good_step(controller, controller.idle_command(), position_ned_m=None)
    assert decision.mode == "safe" and decision.fault == "position_ned_m missing"


def test_a_policy_with_memory_starts_afresh_when_the_failsafe_hands_back():
    c = OnboardController.from_npz(ROBUST)
    c.reset()
    assert c.policy.metadata["obs_stack"] == 4
    command = fly_good(c, 6)
    for k in range(6, 9):
        command = good_step(c, command, k, velocity_ned_mps=[np.nan] * 3).command
    resumed = good_step(c, command, 9)
    fresh = OnboardController.from_npz(ROBUST)
    fresh.reset()
    expected = good_step(fresh, command, 9)
    assert resumed.action == expected.action
    np.testing.assert_array_equal(resumed.command, expected.command)


def test_a_residual_pid_does_not_integrate_through_a_fault():
    c = OnboardController.from_npz(RESIDUAL)
    c.reset()
    body_velocity, rates = np.array([1.0, 0.0, 0.2]), np.zeros(3)
    correction = c.idle_command()
    for k in range(6):
        decision = good_step(c, correction, k)
        for tick in decision.tick_commands:
            sent = c.tick_command(tick, POSITION + 3.0 * k, body_velocity, QUATERNION, rates, TARGET)
            assert c.tick_fault is None
        correction = decision.command
    integrators = c.pid.integrators.copy()
    assert np.any(integrators != 0.0)
    decision = good_step(c, correction, 6, target_ned_m=[np.nan, 0, 0])
    assert decision.mode == "hold"
    for tick in decision.tick_commands:
        held = c.tick_command(tick, POSITION, body_velocity, QUATERNION, rates, TARGET)
        np.testing.assert_array_equal(held, sent)  # the last good tick's command
    # a tick's own bad measurement: the PID is not run either
    bad = c.tick_command(correction, [np.nan] * 3, body_velocity, QUATERNION, rates, TARGET)
    assert "position_ned_m holds NaN" in c.tick_fault and np.all(np.isfinite(bad))
    np.testing.assert_array_equal(c.pid.integrators, integrators)


def test_a_frozen_imu_is_a_fault_when_asked_for():
    c = OnboardController.from_npz(MAIN, failsafe=Failsafe(frozen_s=2.0))
    c.reset()
    command = c.idle_command()
    decisions = []
    for k in range(8):
        decisions.append(good_step(c, command, k))  # the same quaternion, bit for bit, every step
        command = decisions[-1].command
    assert [d.mode for d in decisions] == ["policy"] * 4 + ["hold"] * 4
    assert decisions[4].fault == "attitude frozen (unchanged for 2.0 s)"
    # an attitude that moves by one bit is a live IMU
    moved = good_step(c, command, 8, attitude=np.nextafter(QUATERNION, 2.0))
    assert moved.mode == "policy"


@pytest.mark.parametrize(
    "field, value",
    [("hold_s", -1.0), ("dead_reckoning_s", math.nan), ("max_speed_mps", 0.0), ("frozen_s", 0.0)],
)
def test_failsafe_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=f"Failsafe.{field}"):
        Failsafe(**{field: value})


# ----- no decision ever holds a non-finite command (property test) -----

_special = st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1e-300])
_number = st.one_of(st.floats(-300.0, 300.0), _special)


def _vector(n: int, missing: bool = False):
    values = st.lists(_number, min_size=n, max_size=n).map(np.asarray)
    return st.one_of(st.none(), values) if missing else values


_measurements = st.fixed_dictionaries(
    {
        "position_ned_m": _vector(3, missing=True),
        "velocity_ned_mps": _vector(3, missing=True),
        "attitude": st.one_of(_vector(4), _vector(3), st.just(QUATERNION)),
        "target_ned_m": st.one_of(_vector(3), st.just(TARGET)),
        "command_noise": _vector(8),
        "use_own_command": st.booleans(),
    }
)


@pytest.fixture(scope="module")
def controllers():
    return {name: OnboardController.from_npz(path) for name, path in (("main", MAIN), ("residual", RESIDUAL))}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flight=st.lists(_measurements, min_size=1, max_size=30), which=st.sampled_from(["main", "residual"]))
def test_no_decision_holds_a_non_finite_command(controllers, flight, which):
    c = controllers[which]
    c.reset()
    low, high = c.actuation.limits()
    command = c.idle_command()
    for m in flight:
        # the command held so far: the last decision's, or anything at all
        given_command = command if m["use_own_command"] else m["command_noise"]
        decision = c.step(
            m["position_ned_m"], m["velocity_ned_mps"], m["attitude"], given_command, m["target_ned_m"]
        )
        for commands in (decision.tick_commands, decision.command[None]):
            assert np.all(np.isfinite(commands)), decision
        if c.residual:
            for tick in decision.tick_commands:
                sent = c.tick_command(
                    tick,
                    m["position_ned_m"],
                    m["velocity_ned_mps"],
                    m["attitude"][:4] if len(m["attitude"]) == 4 else QUATERNION,
                    np.zeros(3),
                    m["target_ned_m"],
                )
                assert np.all(np.isfinite(sent)) and np.all(sent >= low) and np.all(sent <= high)
        else:
            assert np.all(decision.tick_commands >= low) and np.all(decision.tick_commands <= high)
        command = decision.command
