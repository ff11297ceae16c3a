"""Tests of the numpy PID (`blimpjax.onboard.numpy_pid`) against the JAX `PIDController` it restates.

Each (preset, gains) pair's JAX tick is compiled once (a module-scoped cache); the two controllers
then fly the same sequences of random states side by side, each carrying its own integrators.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.control.controllers import PIDController, PIDGains, PIDState
from blimpjax.control.teacher import TEACHER_GAINS
from blimpjax.envs.config import make_config
from blimpjax.envs.pid import SPHERE_TEACHER_GAINS
from blimpjax.onboard.loop import Actuation
from blimpjax.onboard.numpy_pid import DEFAULT_GAIN_VALUES, TEACHER_GAIN_VALUES, NumpyPID
from blimpjax.physics.dynamics import NUM_ACTUATORS, rest_state

PRESETS = ("paper", "full")
TICKS = 40
# Each mode's sequence: fresh random states every tick; "up" and "down" hold large errors of one sign
# on every loop, so that every integrator saturates at its anti-windup limit, high or low.
MODES = ("random", "near", "up", "down")


def _as_dict(gains: PIDGains) -> dict[str, float]:
    return {f.name: getattr(gains, f.name) for f in dataclasses.fields(gains)}


GAINS = {
    "default": (PIDGains(), DEFAULT_GAIN_VALUES),
    "teacher": (TEACHER_GAINS, TEACHER_GAIN_VALUES),
    # the trainer's teacher descending to the sphere's top: the aim above a target below
    "sphere": (SPHERE_TEACHER_GAINS, _as_dict(SPHERE_TEACHER_GAINS)),
}


def test_gain_values_equal_pid_gains():
    assert _as_dict(PIDGains()) == DEFAULT_GAIN_VALUES
    assert _as_dict(TEACHER_GAINS) == TEACHER_GAIN_VALUES
    assert all(type(v) is float for v in DEFAULT_GAIN_VALUES.values())
    assert all(type(v) is float for v in TEACHER_GAIN_VALUES.values())


@pytest.fixture(scope="module")
def jax_ticks():
    """(preset, gains name) -> (PIDController, its tick jitted once), made on first use."""
    cache: dict[tuple[str, str], tuple[PIDController, object]] = {}

    def get(preset: str, gains_name: str):
        if (preset, gains_name) not in cache:
            pid = PIDController(make_config(preset), GAINS[gains_name][0])

            def tick(carry, position, quaternion, velocity_body, rates, target):
                blimp = rest_state(position, 0.0).replace(
                    quaternion=quaternion, velocity_body=velocity_body, angular_velocity_body=rates
                )
                return pid.tick(carry, blimp, target, jnp.zeros(NUM_ACTUATORS, jnp.float32))

            cache[preset, gains_name] = pid, jax.jit(tick)
        return cache[preset, gains_name]

    return get


def _quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """frames.quat_from_euler in numpy: a unit quaternion [w, x, y, z], body -> NED."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _state(rng: np.random.Generator, mode: str) -> tuple[np.ndarray, ...]:
    """One random (position, quaternion, velocity_body, rates, target), float32, NED."""
    roll, pitch = rng.uniform(-0.4, 0.4, 2)
    if mode in ("random", "near"):
        position = np.array([*rng.uniform(-150, 150, 2), rng.uniform(-200, -5)])
        if mode == "random":
            target = np.array([*rng.uniform(-150, 150, 2), rng.uniform(-200, -5)])
        else:  # inside the slow-down radius and near the altitude: the other branches
            target = position + np.array([*rng.uniform(-20, 20, 2), rng.uniform(-10, 10)])
        q = _quaternion(roll, pitch, rng.uniform(-math.pi, math.pi))
        velocity_body = rng.uniform(-6, 6, 3)
        rates = rng.uniform(-0.5, 0.5, 3)
    else:
        sign = 1.0 if mode == "up" else -1.0
        bearing = rng.uniform(-math.pi, math.pi)
        if mode == "up":  # 100 m above and 80 m off: climb, speed up, turn right
            position = np.array([*rng.uniform(-50, 50, 2), rng.uniform(-90, -60)])
            offset = np.array([80 * math.cos(bearing), 80 * math.sin(bearing), -100.0])
            forward, climb = rng.uniform(-5, -3), rng.uniform(-5, -3)
        else:  # 4.5 m below and 2 m off (slowing down): descend, slow down, turn left
            position = np.array([*rng.uniform(-150, 150, 2), rng.uniform(-150, -50)])
            offset = np.array([2 * math.cos(bearing), 2 * math.sin(bearing), 4.5])
            forward, climb = rng.uniform(4, 6), rng.uniform(4, 6)
        target = position + offset
        yaw = bearing - sign * math.pi / 2 + rng.uniform(-0.2, 0.2)  # heading error ~ sign * 90 deg
        q = _quaternion(roll, pitch, yaw)
        lateral = rng.uniform(-1, 1)
        velocity_ned = np.array(
            [
                forward * math.cos(yaw) - lateral * math.sin(yaw),
                forward * math.sin(yaw) + lateral * math.cos(yaw),
                -climb,  # NED: climbing is negative
            ]
        )
        velocity_body = _rotation(q).T @ velocity_ned
        rates = np.array([*rng.uniform(-0.5, 0.5, 2), -sign * rng.uniform(0.3, 0.5)])
    return tuple(np.asarray(a, np.float32) for a in (position, q, velocity_body, rates, target))


def _limits(gains: dict[str, float]) -> np.ndarray:
    """The integrators' anti-windup limits: each PI's integral term limit over its integral gain."""
    return np.array(
        [
            0.5 / gains["yaw_rate_i"],
            gains["pitch_max_rad"] / gains["climb_rate_i"],
            0.6 / gains["speed_i"],
            1.0 / gains["lift_i"],
        ]
    )


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("gains_name", list(GAINS))
@pytest.mark.parametrize("preset", PRESETS)
def test_tick_equals_pid_controller(jax_ticks, preset, gains_name, mode):
    pid, jax_tick = jax_ticks(preset, gains_name)
    numpy_pid = NumpyPID(Actuation.for_preset(preset), GAINS[gains_name][1])
    assert numpy_pid.vectoring == pid.vectoring
    assert numpy_pid.dt == pytest.approx(float(pid.config.dt))
    low, high = Actuation.for_preset(preset).limits()
    seed = 1000 * PRESETS.index(preset) + 100 * list(GAINS).index(gains_name) + MODES.index(mode)
    rng = np.random.default_rng(seed)
    carry = pid.init(None)
    limits = _limits(numpy_pid.gains)
    saturated = np.zeros(4, bool)
    for tick in range(TICKS):
        position, q, velocity_body, rates, target = _state(rng, mode)
        carry, expected = jax_tick(carry, position, q, velocity_body, rates, target)
        command = numpy_pid.tick(position, velocity_body, q, rates, target)
        assert command.shape == (NUM_ACTUATORS,) and command.dtype == np.float32
        assert np.all(command >= low) and np.all(command <= high)
        np.testing.assert_allclose(command, np.asarray(expected), rtol=0, atol=1e-5, err_msg=f"tick {tick}")
        integrators = numpy_pid.integrators
        np.testing.assert_allclose(
            integrators,
            [float(getattr(carry, f.name)) for f in dataclasses.fields(PIDState)],
            rtol=1e-5,
            atol=1e-5,
            err_msg=f"tick {tick}",
        )
        saturated |= np.isclose(np.abs(integrators), limits, rtol=1e-9, atol=0)
    if mode in ("up", "down"):
        # Every PI wound up to its limit, with the sign of the errors; lift only where the servo vectors.
        active = [True, True, True, numpy_pid.vectoring]
        assert saturated[:3].all() and saturated[3] == numpy_pid.vectoring, saturated
        sign = 1.0 if mode == "up" else -1.0
        np.testing.assert_allclose(
            numpy_pid.integrators[active], sign * limits[active], rtol=1e-9, err_msg="end"
        )
    if not numpy_pid.vectoring:
        assert numpy_pid.integrators[3] == 0.0


def test_unknown_gain_is_a_value_error():
    with pytest.raises(ValueError, match="speed_pp"):
        NumpyPID(gains={"speed_pp": 0.3, "lift_q": 1.0})
    with pytest.raises(ValueError, match="lift_q"):
        NumpyPID(gains={"speed_pp": 0.3, "lift_q": 1.0})


def test_gains_default_to_the_teacher_and_fill_in_pid_gains_defaults():
    assert NumpyPID().gains == TEACHER_GAIN_VALUES
    assert NumpyPID().actuation == Actuation.for_preset("paper")
    partial = NumpyPID(gains={"speed_mps": 2})
    assert partial.gains == DEFAULT_GAIN_VALUES | {"speed_mps": 2.0}
    assert type(partial.gains["speed_mps"]) is float


def test_reset_zeroes_the_integrators():
    pid = NumpyPID(Actuation.for_preset("full"))
    rng = np.random.default_rng(7)
    for _ in range(5):
        position, q, velocity_body, rates, target = _state(rng, "up")
        first = pid.tick(position, velocity_body, q, rates, target)
    assert np.all(pid.integrators != 0.0)
    held = pid.integrators
    held[:] = 0.0  # a copy: the controller's own stay
    assert np.all(pid.integrators != 0.0)
    pid.reset()
    assert pid.integrators.shape == (4,)
    np.testing.assert_array_equal(pid.integrators, np.zeros(4))
    # After the reset it flies as a fresh controller.
    fresh = NumpyPID(Actuation.for_preset("full"))
    np.testing.assert_array_equal(
        pid.tick(position, velocity_body, q, rates, target),
        fresh.tick(position, velocity_body, q, rates, target),
    )
    assert first.shape == (NUM_ACTUATORS,)


def test_tick_rejects_a_wrong_shape():
    with pytest.raises(ValueError, match="quaternion_wxyz"):
        NumpyPID().tick([0, 0, -50], [1, 0, 0], [1, 0, 0], [0, 0, 0], [10, 0, -50])


_NO_JAX_SCRIPT = textwrap.dedent(
    """
    import sys

    import blimpjax.onboard.numpy_pid
    from blimpjax.onboard.numpy_pid import NumpyPID
    from blimpjax.onboard.loop import Actuation

    HEAVY = {"jax", "jaxlib", "flax", "optax", "orbax", "brax", "chex", "mujoco"}
    pid = NumpyPID(Actuation.for_preset("full"))
    command = pid.tick([0, 0, -50], [1, 0, 0.2], [1, 0, 0, 0], [0, 0, 0.1], [80, 30, -70])
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in HEAVY)
    assert not loaded, loaded
    print("COMMAND", " ".join(f"{c:.7f}" for c in command))
    """
)


def test_numpy_pid_imports_no_jax(tmp_path):
    script = tmp_path / "no_jax.py"
    script.write_text(_NO_JAX_SCRIPT)
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    line = [line for line in result.stdout.splitlines() if line.startswith("COMMAND")]
    assert len(line) == 1, result.stdout
    expected = NumpyPID(Actuation.for_preset("full")).tick(
        [0, 0, -50], [1, 0, 0.2], [1, 0, 0, 0], [0, 0, 0.1], [80, 30, -70]
    )
    np.testing.assert_allclose([float(v) for v in line[0].split()[1:]], expected, atol=1e-6)
