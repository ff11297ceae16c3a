"""Tests of the controllers (`blimpjax.control.controllers`) flown through the paper's tasks
(`eval.score.tasks`).

Compilation dominates the runtime: every `fly_task` call compiles its own program (a few seconds
on a small CPU), so each flight is made once per module by a `scope="module"` fixture, and the
short flights last 60 s of simulated time. The nominal 3-lap square (2400 s) is the one long run.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.control.controllers import PIDController, PolicyController, load_controller
from blimpjax.envs.blimp import ACTION_NAMES, OBS_SIZE, action_table, command_limits, idle_command, observe
from blimpjax.envs.config import PAPER_SERVO, make_config
from blimpjax.onboard.contract import FORMAT_VERSION
from blimpjax.onboard.policy import NumpyPolicy
from blimpjax.physics import dynamics
from blimpjax.physics.frames import enu_to_ned
from eval.score import robustness, tasks
from eval.score.tasks import (
    FAR,
    HOVER,
    SQUARE,
    Condition,
    fly_task,
    make_controllers,
    stack_params,
    task_metrics,
)
from train.common.launch import UsageError
from train.common.policy_file import export_policy
from train.qrdqn.networks import QuantileNetwork

SHORT_S = 60.0  # simulated seconds of the short flights: 120 policy steps, 600 physics ticks


def _same(a: dict, b: dict) -> bool:
    """Bit-identical runs: every array of the two dicts equal."""
    return sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)


# ----------------------------------------------------------------------------------------------
# The PID on the nominal square
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pid():
    (controller,) = make_controllers(("pid-full",), noise=True)
    return controller


@pytest.fixture(scope="module")
def nominal_square(pid):
    (run,) = fly_task(pid, SQUARE, [Condition()], seed=0)
    return run, task_metrics(SQUARE, run)


def test_pid_flies_the_full_preset_with_noise(pid):
    assert isinstance(pid, PIDController)
    assert pid.config.preset == "full"
    assert pid.vectoring
    assert float(pid.config.obs_noise_std) == pytest.approx(0.05)
    assert float(pid.config.action_noise_std) == pytest.approx(0.05)


def test_rollout_samples_every_policy_step(nominal_square):
    run, _ = nominal_square
    steps = round(SQUARE.duration_s / 0.5)
    np.testing.assert_allclose(run["time_s"], 0.5 * np.arange(1, steps + 1), rtol=1e-12)
    assert run["position_enu"].shape == (steps, 3)
    assert run["actuators"].shape == (steps, 8)
    assert run["waypoint_index"].shape == (steps,)
    assert run["crashed"].dtype == bool


def test_pid_completes_the_nominal_square(nominal_square):
    run, m = nominal_square
    assert m["completed"] is True
    assert m["crashed"] is False
    assert m["registrations"] == 12
    assert len(m["lap_times_s"]) == 3
    # At the 3 m/s speed reference a 400 m square plus the turns takes 100..300 s (measured: 139 s).
    assert 100.0 < m["time_per_square_s"] < 300.0
    assert all(100.0 < t < 300.0 for t in m["lap_times_s"])
    assert m["time_s"] == pytest.approx(sum(m["lap_times_s"]))
    assert abs(m["mean_altitude_error_m"]) < 2.0
    assert m["max_altitude_error_m"] < 10.0
    # The registrations only ever count up, one lap after another.
    assert np.all(np.diff(run["waypoint_index"]) >= 0)
    assert run["waypoint_index"][-1] == 12


def test_pid_commands_stay_in_the_full_presets_limits(nominal_square):
    run, _ = nominal_square
    command = run["command"]
    assert np.all(command >= -1.0) and np.all(command <= 1.0)
    assert np.any(command[:, dynamics.SERVO] != 0.0)  # the full preset vectors the thrust


# ----------------------------------------------------------------------------------------------
# The PID on the paper preset (50 % thrust cap, servo fixed 10 deg down): altitude from the
# elevators alone. The targets: the square in calm air and in 2 m/s of wind, hover
# within +-2 m of mean altitude error, and the far-start target within 10 m.
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_pid_runs():
    (controller,) = make_controllers(("pid",), noise=True)
    assert not controller.vectoring
    squares = fly_task(controller, SQUARE, [Condition(), Condition(wind_enu_mps=(2.0, 0.0, 0.0))], seed=0)
    (hover,) = fly_task(controller, HOVER, [Condition()], seed=0)
    (far,) = fly_task(controller, FAR, [Condition()], seed=0)
    return {
        "square": task_metrics(SQUARE, squares[0]),
        "square_wind": task_metrics(SQUARE, squares[1]),
        "hover": task_metrics(HOVER, hover),
        "far": task_metrics(FAR, far),
    }


@pytest.mark.parametrize("name", ["square", "square_wind"])
def test_paper_preset_pid_completes_the_square_in_calm_air_and_2_mps_wind(paper_pid_runs, name):
    m = paper_pid_runs[name]
    assert m["completed"] is True and m["registrations"] == 12 and not m["crashed"]
    assert abs(m["mean_altitude_error_m"]) < 2.0


def test_paper_preset_pid_hovers_within_2_m_of_altitude(paper_pid_runs):
    m = paper_pid_runs["hover"]
    assert abs(m["mean_altitude_error_m"]) <= 2.0
    assert not m["crashed"]


def test_paper_preset_pid_reaches_the_far_start_target(paper_pid_runs):
    m = paper_pid_runs["far"]
    assert m["time_to_reach_s"] is not None  # within 10 m of (50, 50, 70) m within 400 s
    assert not m["crashed"]


# ----------------------------------------------------------------------------------------------
# Determinism
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_runs(pid):
    """Short square flights: seed 0 twice, seed 1, and noise-free with seeds 0 and 1."""
    (quiet,) = make_controllers(("pid-full",), noise=False)

    def fly(controller, seed):
        return fly_task(controller, SQUARE, [Condition()], seed=seed, duration_s=SHORT_S)[0]

    return SimpleNamespace(
        a=fly(pid, 0),
        b=fly(pid, 0),
        other_seed=fly(pid, 1),
        quiet_0=fly(quiet, 0),
        quiet_1=fly(quiet, 1),
        quiet=quiet,
    )


def test_same_seed_gives_bit_identical_trajectories(short_runs):
    assert _same(short_runs.a, short_runs.b)


def test_a_flight_of_another_seed_is_neither_traced_nor_compiled_again(pid, short_runs):
    """`fly_task` keeps its jitted flight by (controller, task, steps): a new seed reuses it."""
    events = []

    def listen(event, duration, **_):
        events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        run = fly_task(pid, SQUARE, [Condition()], seed=5, duration_s=SHORT_S)[0]
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert not [e for e in events if e.endswith(("jaxpr_trace_duration", "backend_compile_duration"))], events
    assert not _same(run, short_runs.a)  # and it is the other seed's flight


def test_different_seed_gives_a_different_trajectory_with_noise(short_runs):
    difference = np.abs(short_runs.a["position_enu"] - short_runs.other_seed["position_enu"]).max()
    assert difference > 1e-2  # measured: 0.45 m after 60 s


def test_without_noise_the_seed_does_not_matter(short_runs):
    assert float(short_runs.quiet.config.obs_noise_std) == 0.0
    assert float(short_runs.quiet.config.action_noise_std) == 0.0
    assert _same(short_runs.quiet_0, short_runs.quiet_1)
    # ... and the noise does change the flight: the noisy run is not the noise-free one.
    assert np.abs(short_runs.a["position_enu"] - short_runs.quiet_0["position_enu"]).max() > 1e-2


# ----------------------------------------------------------------------------------------------
# A robustness cell is the single-task run
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cell_runs(pid):
    batch = fly_task(pid, SQUARE, [Condition(), Condition(buoyancy=0.9)], seed=0, duration_s=SHORT_S)
    (alone,) = fly_task(pid, SQUARE, [Condition(buoyancy=0.9)], seed=0, duration_s=SHORT_S)
    return batch, alone


def _assert_same_flight(batched: dict, alone: dict):
    # vmap over a batch of 2 instead of 1 lets XLA vectorise differently, which changes the float
    # rounding, and the trajectories drift apart slowly (measured after 60 s: 2e-5 m in position on
    # ~50 m, 4e-6 rad in attitude; ~1e-4 m after 2400 s). States: within 1e-5 relative and absolute
    # (~100 float32 ulps). Commands: 5e-4, since the pitch loop (gain 10 per rad, and the pitch-rate
    # term) turns those rounding differences into elevator command: on the calibrated physics
    # (statically unstable hull) up to 1.7e-4 after 55 s. A mixed-up condition differs by metres.
    for key in ("position_enu", "euler_rad", "reward"):
        np.testing.assert_allclose(batched[key], alone[key], rtol=1e-5, atol=1e-5, err_msg=key)
    for key in ("actuators", "command"):
        np.testing.assert_allclose(batched[key], alone[key], rtol=0, atol=5e-4, err_msg=key)
    for key in ("waypoint_index", "crashed", "target_enu", "time_s"):
        np.testing.assert_array_equal(batched[key], alone[key], err_msg=key)


def test_robustness_cell_equals_the_single_task_run(cell_runs, short_runs):
    (nominal, light), alone = cell_runs
    _assert_same_flight(light, alone)
    _assert_same_flight(nominal, short_runs.a)  # the batch's first row is the nominal single run
    # The two rows are different flights (so the comparison above could tell them apart).
    assert np.abs(nominal["position_enu"] - light["position_enu"]).max() > 1.0


# ----------------------------------------------------------------------------------------------
# The policy controller
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    network = QuantileNetwork(7, 13)  # the paper preset's 7 actions
    params = network.init(jax.random.PRNGKey(3), jnp.zeros((1, OBS_SIZE)))
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    return export_policy(path, params, "paper", 13)


@pytest.fixture(scope="module")
def backend_runs(policy_path):
    conditions = [Condition(), Condition(buoyancy=0.95, wind_enu_mps=(1.0, 0.0, 0.0))]
    runs = {}
    for backend in ("jax", "numpy"):
        controller = PolicyController(policy_path, backend=backend)
        runs[backend] = fly_task(controller, HOVER, conditions, seed=0, duration_s=20.0)
    return runs


@pytest.mark.exact_codegen  # two programs compared bit for bit (tests/conftest.py)
def test_policy_backends_fly_identical_trajectories(backend_runs):
    for jax_run, numpy_run in zip(backend_runs["jax"], backend_runs["numpy"], strict=True):
        assert _same(jax_run, numpy_run)
    # A meaningful comparison: the random policy moves the commands, differently in the two conditions.
    first, second = backend_runs["jax"]
    assert first["time_s"].shape == (40,)
    assert np.abs(first["command"]).max() > 0.0
    assert not np.array_equal(first["command"], second["command"])


def test_policy_controller_reads_its_preset_and_rejects_another(policy_path):
    controller = PolicyController(policy_path)
    assert controller.config.preset == "paper"
    assert controller.name == policy_path.parent.name  # the directory holding policy.npz
    with pytest.raises(ValueError, match="preset"):
        PolicyController(policy_path, config=make_config("full"))
    with pytest.raises(ValueError, match="backend"):
        PolicyController(policy_path, backend="torch")


def test_policies_from_directories_of_the_same_name_stay_apart(policy_path, tmp_path):
    paths = []
    for parent in ("a", "b"):
        path = tmp_path / parent / "run" / "policy.npz"
        path.parent.mkdir(parents=True)
        path.write_bytes(policy_path.read_bytes())
        paths.append(str(path))
    names = [c.name for c in make_controllers(("pid", *paths), noise=True)]
    assert names == ["pid", "run-1", "run-2"]


def test_conditions_become_ned_physics_params():
    params = stack_params(
        [Condition(), Condition(buoyancy=0.9, trim_mass_kg=0.1, wind_enu_mps=(1.0, 2.0, 3.0))]
    )
    np.testing.assert_allclose(np.asarray(params.buoyancy), [1.0, 0.9], rtol=1e-7)
    np.testing.assert_allclose(np.asarray(params.trim_mass), [0.0, 0.1], rtol=1e-7)
    # ENU (east 1, north 2, up 3) -> NED (north 2, east 1, down -3).
    np.testing.assert_array_equal(np.asarray(params.wind), [[0.0, 0.0, 0.0], [2.0, 1.0, -3.0]])


def test_load_controller_rejects_other_files(tmp_path):
    with pytest.raises(ValueError, match="npz"):
        load_controller(str(tmp_path / "policy.pt"))
    with pytest.raises(ValueError, match="does not exist"):
        load_controller(str(tmp_path / "missing.npz"))
    assert isinstance(load_controller("pid"), PIDController)


def test_every_controller_flies_the_presets_noise_unless_told(tmp_path):
    network = QuantileNetwork(7, 13)
    params = network.init(jax.random.PRNGKey(3), jnp.zeros((1, OBS_SIZE)))
    trained = {"obs_noise_std": 0.02, "action_noise_std": 0.03}
    quiet = str(export_policy(tmp_path / "quiet" / "policy.npz", params, "paper", 13, reward_config=trained))
    # Trained with less noise, it is still evaluated under the preset's 5 %, like every controller.
    config = load_controller(quiet).config
    assert (float(config.obs_noise_std), float(config.action_noise_std)) == pytest.approx((0.05, 0.05))
    # --obs-noise replaces the observation noise only; --no-noise removes both.
    for spec in (quiet, "pid"):
        config = load_controller(spec, obs_noise_std=0.02).config
        assert (float(config.obs_noise_std), float(config.action_noise_std)) == pytest.approx((0.02, 0.05))
    config = load_controller(quiet, noise=False, obs_noise_std=0.1).config
    assert (float(config.obs_noise_std), float(config.action_noise_std)) == (0.0, 0.0)
    teacher = make_controllers(("teacher",), noise=True, obs_noise=0.01)[0]
    assert float(teacher.config.obs_noise_std) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="noise"):
        load_controller("pid", obs_noise_std=2.0)
    with pytest.raises(UsageError, match="--obs-noise"):
        make_controllers(("pid",), noise=True, obs_noise=-0.1)


def _always(action: int, hidden: int = 4, quantiles: int = 2) -> NumpyPolicy:
    """A hand-made paper-preset policy whose quantiles are the output bias: it always picks `action`."""
    num_actions = 7
    bias = np.zeros((num_actions, quantiles), np.float32)
    bias[action] = 1.0
    weights = {
        "dense_0/kernel": np.zeros((OBS_SIZE, hidden)),
        "dense_0/bias": np.zeros(hidden),
        "dense_1/kernel": np.zeros((hidden, hidden)),
        "dense_1/bias": np.zeros(hidden),
        "layer_norm/scale": np.ones(hidden),
        "layer_norm/bias": np.zeros(hidden),
        "dense_2/kernel": np.zeros((hidden, num_actions * quantiles)),
        "dense_2/bias": bias.ravel(),
    }
    metadata = {
        "format_version": FORMAT_VERSION,
        "preset": "paper",
        "obs_size": OBS_SIZE,
        "num_actions": num_actions,
        "num_quantiles": quantiles,
        "layer_norm_epsilon": 1e-5,
    }
    return NumpyPolicy(weights, metadata)


THRUST_UP = ACTION_NAMES.index("THRUST+")
THRUST_DOWN = ACTION_NAMES.index("THRUST-")


def _one_step(controller, ticks: int, command=None):
    """decide once, then `ticks` physics ticks, from a blimp at rest at 50 m with `command`,
    clipping each tick's command to the preset as `BlimpEnv.step_with` does."""
    blimp = dynamics.rest_state(enu_to_ned(jnp.array([0.0, 0.0, 50.0])))
    target = enu_to_ned(jnp.array([30.0, 40.0, 50.0]))
    low, high = command_limits(controller.config)
    command = (
        idle_command(controller.config)
        if command is None
        else jnp.clip(jnp.asarray(command, jnp.float32), low, high)
    )
    carry = controller.decide(controller.init(blimp), observe(blimp, target), blimp, target)
    commands = []
    for _ in range(ticks):
        carry, command = controller.tick(carry, blimp, target, command)
        command = jnp.clip(command, low, high)
        commands.append(np.asarray(command))
    return np.stack(commands)


def test_tick_moves_the_command_by_the_actions_increment():
    controller = PolicyController(_always(THRUST_UP))
    delta = action_table(controller.config)[THRUST_UP]
    idle = idle_command(controller.config)
    carry = controller.init(None).replace(delta=delta, pending=jnp.bool_(True))
    _, command = controller.tick(carry, None, None, idle)
    # m0 and m1 by the thrust increment; the paper preset's servo command sits at its fixed angle.
    expected = np.array([0.01, 0.01, 0, PAPER_SERVO, 0, 0, 0, 0], np.float32)
    np.testing.assert_array_equal(np.asarray(command), expected)


@pytest.mark.parametrize("backend", ["jax", "numpy"])
def test_thrust_up_raises_m0_by_0_01_per_tick(backend):
    controller = PolicyController(_always(THRUST_UP), backend=backend)
    assert bool(controller.config.increment_per_tick)
    commands = _one_step(controller, ticks=5)
    np.testing.assert_allclose(commands[:, dynamics.M0], [0.01, 0.02, 0.03, 0.04, 0.05], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(commands[:, dynamics.M0], commands[:, dynamics.M1])
    # tail motor, fins untouched
    assert np.all(commands[:, dynamics.M2] == 0.0) and np.all(commands[:, dynamics.F0 :] == 0.0)
    np.testing.assert_allclose(commands[:, dynamics.SERVO], PAPER_SERVO)  # the paper's fixed servo


def test_thrust_stays_in_the_paper_presets_range():
    # The paper preset's thrust is in [0, 0.5]: no reverse thrust, 50 % cap.
    up = _one_step(PolicyController(_always(THRUST_UP)), ticks=3, command=[0.495, 0.495, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(up[:, dynamics.M0], [0.5, 0.5, 0.5], rtol=0, atol=1e-7)
    down = _one_step(PolicyController(_always(THRUST_DOWN)), ticks=3)
    np.testing.assert_array_equal(down[:, dynamics.M0], [0.0, 0.0, 0.0])


def test_increment_once_per_policy_step_when_configured():
    # The paper's text (not its code): one increment per policy step, held for the step's ticks.
    controller = PolicyController(_always(THRUST_UP), config=make_config("paper", increment_per_tick=False))
    commands = _one_step(controller, ticks=5)
    np.testing.assert_allclose(commands[:, dynamics.M0], [0.01] * 5, rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error:"), err
    return lines[0]


def test_cli_missing_controller_file_is_one_error_line(capsys):
    assert tasks.main(["--controller", "nonexistent.npz"]) == 2
    assert "nonexistent.npz" in _one_error_line(capsys)


def test_cli_negative_buoyancy_names_the_condition(capsys):
    assert tasks.main(["--buoyancy", "-1"]) == 2
    line = _one_error_line(capsys)
    assert "condition buoyancy" in line
    assert "-1" in line


@pytest.mark.parametrize("kept", [0.0, 0.5], ids=["empty", "truncated"])
def test_cli_cut_off_policy_file_is_one_error_line(kept, policy_path, capsys, tmp_path):
    # An interrupted copy of policy.npz (nothing, or its first half) is "not a readable policy file", like
    # any other bad file.
    data = policy_path.read_bytes()
    path = tmp_path / "policy.npz"
    path.write_bytes(data[: int(kept * len(data))])
    assert tasks.main(["--controller", str(path)]) == 2
    assert "not a readable policy file" in _one_error_line(capsys)


def test_cli_file_that_is_not_an_npz_archive_is_one_error_line(capsys, tmp_path):
    path = tmp_path / "policy.npz"
    path.write_text("hello")
    assert tasks.main(["--controller", str(path)]) == 2
    assert "not a readable policy file" in _one_error_line(capsys)


def test_robustness_cli_rejects_a_short_time_limit(capsys, tmp_path):
    out = tmp_path / "robustness"
    assert robustness.main(["--time-limit", "5", "--out", str(out)]) == 2
    assert "--time-limit" in _one_error_line(capsys)
    assert not out.exists()


@pytest.fixture(scope="module")
def far_cli(tmp_path_factory):
    path = tmp_path_factory.mktemp("far") / "m.json"
    argv = ["--controller", "pid-full", "--task", "far", "--duration", "60", "--json", str(path)]
    status = tasks.main(argv)
    return status, json.loads(path.read_text())


def test_cli_flies_the_trainers_teacher_from_the_far_start(tmp_path):
    """`--controller teacher` is the PID with the teacher's own gains in the paper preset's 7 actions."""
    path = tmp_path / "teacher.json"
    assert (
        tasks.main(["--controller", "teacher", "--task", "far", "--duration", "150", "--json", str(path)])
        == 0
    )
    m = json.loads(path.read_text())
    assert m["controller"] == "teacher" and m["completed"] is True
    # Measured at noise seed 0: within 10 m after 115.5 s, 2.7 m of undershoot (the paper-preset PID: 120.5 s,
    # 1.2 m).
    assert 90.0 < m["time_to_reach_s"] < 140.0
    assert m["max_altitude_undershoot_m"] < 5.0 and m["crashed"] is False


def test_cli_far_start_writes_its_metrics(far_cli):
    status, m = far_cli
    assert status == 0
    assert m["controller"] == "pid-full" and m["task"] == "far"
    assert isinstance(m["completed"], bool)
    assert m["completed"] is True  # measured: reached in 35.5 s
    # From (0, 0, 100) to within 10 m of (50, 50, 70), 76.8 m away: at about 2 m/s, 25..60 s.
    assert 25.0 < m["time_s"] < 60.0
    assert m["time_to_reach_s"] == m["time_s"]
    assert 0.0 <= m["max_altitude_undershoot_m"] < 5.0
    assert 0.0 < m["mean_altitude_error_m"] < 30.0  # it starts 30 m above the target
    assert 0.0 < m["energy"] <= 60.0 * np.sqrt(3.0)  # |(m0, m1, m2)| <= sqrt(3) for 60 s
    assert m["crashed"] is False
