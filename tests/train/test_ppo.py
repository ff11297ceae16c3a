"""Tests of the PPO trainer (`train.ppo`), its policy export and the eval suite flying its policy.

Compilation dominates (brax's training epoch ~20-30 s, one evaluation or flight ~10 s on 2 CPU
cores), so the end-to-end run is one module-scoped fixture at tiny sizes whose evaluations all
share one compiled program, the numpy-vs-brax checks use freshly initialised networks (no env),
and the eval-suite CLI flight and the step-for-step comparison with `BlimpEnv.step` fly the same
program, which JAX's persistent compilation cache (tests/conftest.py) compiles once.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# Imported here so that import-time messages are not captured by the CLI tests
import blimpjax.envs.blimp  # noqa: F401
from blimpjax.control.controllers import PolicyController, load_controller
from blimpjax.envs.blimp import OBS_SIZE, BlimpEnv, command_limits, continuous_basis, idle_command, observe
from blimpjax.envs.config import make_config
from blimpjax.onboard.contract import FORMAT_VERSION, PPO_FORMAT_VERSION
from blimpjax.onboard.policy import NumpyPolicy
from blimpjax.physics import dynamics
from eval.score import tasks
from eval.score.tasks import FAR, Condition, fly_task, make_controllers
from train.common import export
from train.common.policy_file import export_ppo_policy
from train.ppo import brax_env as ppo_brax
from train.ppo import trainer as ppo
from train.ppo.trainer import Args, UsageError, check_args

TINY = "--num-envs 16 --batch-size 8 --num-minibatches 2 --unroll-length 4 --total-steps 64".split()
# --num-evals 3 asks for more evaluations than the 64 steps' one iteration gives: the run still ends at 64
TINY += ["--num-evals", "3", "--curve-episodes", "8", "--eval-episodes", "8", "--policy-hidden", "16", "16"]
TINY += ["--value-hidden", "16", "--name", "t"]
CSV_HEADER = (
    "member,seed,evaluation,env_steps,wall_s,steps_per_s,success_rate,return_mean,crash_rate,altitude_error_m,"
    "policy_loss,value_loss,entropy_loss,kl"
)


def _main_quietly(argv) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = ppo.main(argv)
    return rc, out.getvalue()


# ----------------------------------------------------------------------------------------------
# The command line, end to end
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ppo")
    rc, stdout = _main_quietly([*TINY, "--out-dir", str(root)])
    return SimpleNamespace(rc=rc, stdout=stdout, run_dir=root / "t")


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_tiny_run_writes_the_run_directory(tiny_run):
    assert tiny_run.rc == 0, tiny_run.stdout
    for name in ("config.json", "metrics.csv", "policy.npz", "results.json", "learning_curve.png"):
        assert (tiny_run.run_dir / name).exists(), name
    config = json.loads((tiny_run.run_dir / "config.json").read_text())
    assert config["algorithm"] == "ppo"
    assert config["num_envs"] == 16 and config["total_steps"] == 64 and config["policy_hidden"] == [16, 16]
    assert "[100.0%]" in tiny_run.stdout
    lines = [line for line in tiny_run.stdout.splitlines() if line.startswith("[")]
    shares = [float(line[1 : line.index("%")]) for line in lines]
    assert shares == [0.0, 100.0], tiny_run.stdout  # brax ran no epoch beyond the planned steps


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_tiny_run_metrics_csv(tiny_run):
    path = tiny_run.run_dir / "metrics.csv"
    assert path.read_text().splitlines()[0] == CSV_HEADER
    rows = list(csv.DictReader(path.open()))
    # The evaluation of the initial policy, then one after the single training epoch of 8 x 2 x 4 = 64 env
    # steps.
    assert [(r["evaluation"], r["env_steps"]) for r in rows] == [("0", "0"), ("1", "64")]
    for r in rows:
        assert 0.0 <= float(r["success_rate"]) <= 1.0
        assert math.isfinite(float(r["return_mean"]))
        assert 0.0 <= float(r["crash_rate"]) <= 1.0
    assert math.isnan(float(rows[0]["policy_loss"]))  # no training before the first evaluation
    assert math.isfinite(float(rows[1]["value_loss"])) and float(rows[1]["steps_per_s"]) > 0.0


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_tiny_run_tensorboard(tiny_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = EventAccumulator(str(tiny_run.run_dir / "tensorboard" / "member-0"))
    board.Reload()
    assert [e.step for e in board.Scalars("train/success_rate")] == [0, 64]
    assert board.PluginTagToContent("hparams")
    results = json.loads((tiny_run.run_dir / "results.json").read_text())["members"][0]
    assert [e.value for e in board.Scalars("hparam/success_rate")] == [pytest.approx(results["success_rate"])]


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_tiny_run_results(tiny_run):
    results = json.loads((tiny_run.run_dir / "results.json").read_text())
    assert results["algorithm"] == "ppo" and results["wall_s"] > 0.0
    (member,) = results["members"]
    assert member["env_steps"] == 64 and member["episodes"] == 8
    config = member["config"]
    assert (
        config["w_success"],
        config["w_track"],
        config["w_act"],
        config["w_progress"],
        config["success_radius_m"],
    ) == (
        1.0,
        0.95,
        0.05,
        0.5,
        10.0,
    )
    assert 0.0 <= member["success_rate"] <= 1.0
    # 8 episodes
    assert member["success_rate"] * 8 == pytest.approx(round(member["success_rate"] * 8))
    assert math.isfinite(member["return_mean"]) and member["success_by_target_altitude"]
    # --eval-episodes = --curve-episodes: the final evaluation is the last row of the curve.
    last = list(csv.DictReader((tiny_run.run_dir / "metrics.csv").open()))[-1]
    assert float(last["return_mean"]) == pytest.approx(member["return_mean"], abs=1e-3)


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_tiny_run_policy_reads_with_numpy(tiny_run):
    policy = NumpyPolicy.load(tiny_run.run_dir / "policy.npz")
    assert policy.algorithm == "ppo" and policy.continuous
    assert policy.metadata["format_version"] == PPO_FORMAT_VERSION
    assert policy.metadata["preset"] == "paper" and policy.num_actions == 3
    assert policy.metadata["action_names"] == ["THRUST", "NOSE_UP", "NOSE_LEFT"]
    assert policy.metadata["hidden_sizes"] == [16, 16] and policy.metadata["normalize_observations"] is True
    assert "obs_mean" in policy.weights and "obs_std" in policy.weights
    one = policy.act(np.zeros(OBS_SIZE, np.float32))
    assert one.shape == (3,) and one.dtype == np.float32 and np.all(np.abs(one) <= 1.0)
    assert policy.act(np.zeros((5, OBS_SIZE))).shape == (5, 3)
    assert policy.act(np.zeros((2, 5, OBS_SIZE))).shape == (2, 5, 3)
    with pytest.raises(ValueError, match=f"{OBS_SIZE} values"):
        policy.act(np.zeros(OBS_SIZE - 1))
    # The eval suite loads it onto the continuous-action config of its preset.
    controller = load_controller(str(tiny_run.run_dir / "policy.npz"))
    assert isinstance(controller, PolicyController)
    assert controller.config.continuous and controller.config.preset == "paper" and controller.name == "t"


@pytest.mark.slow  # a whole train.ppo run through main(): 1.5 min of compiling brax's trainer
def test_export_cli_points_a_ppo_run_to_its_policy(tiny_run, tmp_path, capsys):
    assert export.main([str(tiny_run.run_dir), "--out", str(tmp_path / "p.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "train.ppo run" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "p.npz").exists()


@pytest.mark.slow  # two train.ppo runs through main(): 3 min of compiling brax's trainer
def test_resume_extends_a_run_from_its_last_evaluation(tmp_path):
    """--resume continues from brax's checkpoint of the last evaluation, keeps the evaluations'
    interval, and logs on from there; --total-steps extends the run."""
    argv = [*TINY, "--num-evals", "2", "--out-dir", str(tmp_path)]
    rc, stdout = _main_quietly(argv)
    assert rc == 0, stdout
    run_dir = tmp_path / "t"
    assert sorted(p.name for p in (run_dir / ppo.CHECKPOINTS).iterdir()) == ["000000000000", "000000000001"]
    rc, stdout = _main_quietly(["--resume", str(run_dir), "--total-steps", "192"])
    assert rc == 0, stdout
    assert "resumed at 64" in stdout
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [(r["evaluation"], r["env_steps"]) for r in rows] == [
        ("0", "0"),
        ("1", "64"),
        ("2", "128"),
        ("3", "192"),
    ]
    results = json.loads((run_dir / "results.json").read_text())["members"][0]
    assert results["env_steps"] == 192
    assert json.loads((run_dir / "config.json").read_text())["total_steps"] == 192


def test_resume_sets_a_damaged_checkpoint_aside(tmp_path, capsys):
    damaged = tmp_path / ppo.CHECKPOINTS / "000000000003"
    damaged.mkdir(parents=True)
    (damaged / "garbage").write_text("not a checkpoint")
    assert ppo.last_checkpoint(tmp_path / ppo.CHECKPOINTS) == (0, None)
    assert "note: checkpoint 3 is damaged" in capsys.readouterr().out
    assert (tmp_path / f"{ppo.CHECKPOINTS}-damaged" / "000000000003" / "garbage").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        (
            ["--num-envs", "48", "--batch-size", "10", "--num-minibatches", "4"],
            "must be a multiple of --num-envs 48",
        ),
        (["--w-progress", "-1"], "--w-progress must be in"),
        (["--eps", "0"], "--success-radius-m must be in"),
        (["--discounting", "1.5"], "--discounting must be in [0, 1], got 1.5"),
        (["--learning-rate", "0"], "--learning-rate must be > 0"),
        (["--policy-hidden", "64", "0"], "--policy-hidden needs one or more widths >= 1"),
        (["--eval-episodes", "-1"], "--eval-episodes must be >= 0"),
        (["--num-evals", "0"], "--num-evals must be >= 1"),
    ],
)
def test_cli_usage_error_is_one_line_and_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert ppo.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ") and message in lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "checkpoints").exists()  # nothing was written


def test_cli_unknown_preset_is_one_line_and_exits_2(capsys):
    assert ppo.main(["--preset", "bogus"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice 'bogus'" in err


def test_check_args_raises_usage_error():
    with pytest.raises(UsageError, match="--gae-lambda"):
        check_args(Args(gae_lambda=-0.1))
    check_args(Args())  # the defaults are valid


def test_planned_steps_round_up_to_whole_iterations():
    args = Args(num_envs=16, batch_size=8, num_minibatches=2, unroll_length=4, total_steps=100, num_evals=3)
    assert ppo.iteration_steps(args) == 64
    # two epochs (after the step-0 evaluation) of one iteration each
    assert ppo.planned_steps(args) == 2 * 64
    assert ppo.planned_steps(Args(total_steps=20_000_000)) == 19 * 103 * 10_240  # 20,039,680


# ----------------------------------------------------------------------------------------------
# The exported policy against brax's own inference function
# ----------------------------------------------------------------------------------------------


def _brax_params(args: Args, seed: int = 0):
    """Freshly initialised brax PPO params for `args`' networks, with a non-trivial observation normaliser."""
    from brax.training.acme import running_statistics, specs

    action_size = make_config(args.preset, continuous=True).num_actions
    make_policy = ppo_brax.make_inference(args, action_size)
    network = ppo_brax.network_factory(args)(OBS_SIZE, action_size)
    k_policy, k_value, k_mean, k_std = jax.random.split(jax.random.PRNGKey(seed), 4)
    normalizer = running_statistics.init_state(specs.Array((OBS_SIZE,), jnp.dtype("float32")))
    normalizer = normalizer.replace(
        mean=0.3 * jax.random.normal(k_mean, (OBS_SIZE,)),
        std=jax.random.uniform(k_std, (OBS_SIZE,), minval=0.2, maxval=2.0),
    )
    params = (normalizer, network.policy_network.init(k_policy), network.value_network.init(k_value))
    return make_policy, params


@pytest.mark.parametrize(
    "preset, activation, normalize",
    [("paper", "swish", True), ("full", "relu", False), ("paper", "tanh", True)],
)
def test_numpy_policy_matches_brax_deterministic_inference(tmp_path, preset, activation, normalize):
    args = ppo.make_args(
        preset=preset, activation=activation, normalize_observations=normalize, policy_hidden=(32, 24, 16)
    )
    make_policy, params = _brax_params(args)
    path = export_ppo_policy(
        tmp_path / "policy.npz", params, preset, activation, normalize, ppo.reward_config(args)
    )
    policy = NumpyPolicy.load(path)
    k = 3 if preset == "paper" else 4
    assert policy.num_actions == k and policy.metadata["policy_layers"] == 4
    assert (
        policy.metadata["normalize_observations"] is normalize and ("obs_mean" in policy.weights) is normalize
    )

    obs = np.random.default_rng(1).uniform(-1.0, 1.0, size=(4000, OBS_SIZE)).astype(np.float32)
    expected, extras = make_policy(params, deterministic=True)(jnp.asarray(obs), jax.random.PRNGKey(5))
    assert extras == {}
    expected = np.asarray(expected)
    got = policy.act(obs)
    assert got.shape == (4000, k) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=2e-6)
    # A meaningful comparison: the random network's actions vary over the observations and are not saturated.
    assert expected.std(axis=0).min() > 0.05 and np.abs(expected).max() < 0.9999

    # PolicyController flies the same actions in jax.numpy and through NumpyPolicy (numpy backend).
    for backend in ("jax", "numpy"):
        controller = PolicyController(policy, backend=backend)
        assert controller.config.continuous and controller.config.num_actions == k
        acted = np.asarray(jax.jit(controller.act)(jnp.asarray(obs[:256])))
        np.testing.assert_allclose(acted, expected[:256], rtol=0.0, atol=2e-6)


def test_ppo_and_qrdqn_formats_are_told_apart(tmp_path):
    # The shipped QR-DQN policy (format 1, written before PPO existed) loads as before.
    shipped = NumpyPolicy.load(
        tasks.__file__.replace("eval/score/tasks.py", "checkpoints/main-qrdqn/policy.npz")
    )
    assert (
        shipped.algorithm == "qrdqn"
        and not shipped.continuous
        and shipped.metadata["format_version"] == FORMAT_VERSION
    )
    assert type(shipped.act(np.zeros(OBS_SIZE, np.float32))) is int
    # A PPO file is format 2: a format-1 (QR-DQN-only) reader refuses it; one labelled format 1 is refused
    # here.
    args = Args()
    _, params = _brax_params(args)
    path = export_ppo_policy(
        tmp_path / "ppo.npz", params, args.preset, args.activation, args.normalize_observations
    )
    with np.load(path, allow_pickle=False) as data:
        contents = {k: data[k] for k in data.files}
    metadata = json.loads(str(contents.pop("metadata")))
    assert metadata["format_version"] == PPO_FORMAT_VERSION == 2 and metadata["algorithm"] == "ppo"
    metadata["format_version"] = FORMAT_VERSION
    np.savez(tmp_path / "mislabelled.npz", metadata=np.array(json.dumps(metadata)), **contents)
    with pytest.raises(ValueError, match="format 1 holds 'qrdqn'"):
        NumpyPolicy.load(tmp_path / "mislabelled.npz")
    with pytest.raises(ValueError, match="no quantiles"):
        NumpyPolicy.load(path).quantiles(np.zeros(OBS_SIZE))
    # A PPO policy does not fly a discrete config, nor a QR-DQN policy a continuous one.
    with pytest.raises(ValueError, match="continuous"):
        PolicyController(path, config=make_config("paper"))
    with pytest.raises(ValueError, match="continuous"):
        PolicyController(shipped, config=make_config("paper", continuous=True))


# ----------------------------------------------------------------------------------------------
# The eval suite flies a PPO policy, exactly as BlimpEnv.step does
# ----------------------------------------------------------------------------------------------

FLIGHT_S = 30.0  # 60 policy steps


@pytest.fixture(scope="module")
def flying_policy(tmp_path_factory):
    """A random-init PPO policy whose thrust channel leans to +1, so the blimp really flies."""
    args = Args(policy_hidden=(32, 32))
    _, (normalizer, policy, value) = _brax_params(args, seed=3)
    last = policy["params"]["hidden_2"]
    policy = {"params": {**policy["params"], "hidden_2": {**last, "bias": last["bias"].at[0].set(2.0)}}}
    path = tmp_path_factory.mktemp("flying") / "run" / "policy.npz"
    return export_ppo_policy(
        path, (normalizer, policy, value), args.preset, args.activation, args.normalize_observations
    )


def test_continuous_action_moves_the_command_at_its_rate_each_tick(flying_policy):
    controller = PolicyController(flying_policy)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0)
    target = jnp.array([40.0, 30.0, -50.0])
    key = jax.random.PRNGKey(0)
    # a noisy observation
    obs = jnp.clip(observe(blimp, target) + 0.05 * jax.random.normal(key, (OBS_SIZE,)), -1.0, 1.0)
    carry = controller.decide(controller.init(blimp), obs, blimp, target)
    action = np.asarray(controller.act(obs))
    delta = np.clip(action, -1, 1) @ np.asarray(continuous_basis(controller.config))
    np.testing.assert_allclose(np.asarray(carry.delta), delta, rtol=0, atol=1e-7)
    assert 0.009 < delta[dynamics.M0] <= 0.01  # thrust rate ~ +0.96 x 1 % per tick
    command = np.zeros(8, np.float32)
    sent = jnp.zeros(8)
    for _ in range(5):
        carry, sent = controller.tick(carry, blimp, target, sent)
        # as BlimpEnv.step_with clips every tick
        sent = jnp.clip(sent, *command_limits(controller.config))
        command = np.clip(command + delta, *map(np.asarray, command_limits(controller.config)))
        np.testing.assert_allclose(np.asarray(sent), command, rtol=0, atol=1e-6)
    assert np.asarray(sent)[dynamics.M0] > 0.04


@pytest.fixture(scope="module")
def cli_far(flying_policy, tmp_path_factory):
    out = tmp_path_factory.mktemp("far") / "far.json"
    argv = [
        "--controller",
        str(flying_policy),
        "--task",
        "far",
        "--no-noise",
        "--duration",
        str(FLIGHT_S),
        "--json",
        str(out),
    ]
    with contextlib.redirect_stdout(io.StringIO()):
        status = tasks.main(argv)
    return status, json.loads(out.read_text())


def test_eval_tasks_cli_flies_a_ppo_policy(cli_far):
    status, m = cli_far
    assert status == 0
    assert m["controller"] == "run" and m["task"] == "far"
    assert isinstance(m["completed"], bool) and m["crashed"] is False
    assert m["energy"] > 0.0  # the thrust went up


def test_ppo_policy_in_a_task_follows_the_env_step_for_step(flying_policy, cli_far):
    # Same flight as the CLI's above (same program, compiled once), then BlimpEnv.step from the same start.
    (controller,) = make_controllers((str(flying_policy),), noise=False)
    assert controller.config.continuous
    flown = fly_task(controller, FAR, [Condition()], seed=0, duration_s=FLIGHT_S)[0]

    env = BlimpEnv(controller.config.replace(auto_reset=False))
    target_ned = jnp.array([50.0, 50.0, -70.0])  # ENU (50, 50, 70)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -100.0]), 0.0).replace(
        actuators=idle_command(controller.config)
    )
    state = env.reset(jax.random.PRNGKey(0))
    info = {**state.info, "target_ned": target_ned, "params": state.info["params"].replace(buoyancy=1.0)}
    state = state.replace(pipeline_state=blimp, obs=observe(blimp, target_ned), info=info)
    step = jax.jit(lambda s: env.step(s, controller.act(s.obs)))
    positions, commands = [], []
    for _ in range(len(flown["time_s"])):
        state = step(state)
        positions.append(np.asarray(state.pipeline_state.position_ned))
        commands.append(np.asarray(state.info["command"]))
    ned = np.array(positions)
    enu = np.stack([ned[:, 1], ned[:, 0], -ned[:, 2]], axis=1)

    assert np.abs(enu[-1] - enu[0]).max() > 5.0  # it really flew somewhere
    np.testing.assert_allclose(flown["command"], np.array(commands), atol=1e-5)
    # Same operations in the same order; 1 mm allows for XLA fusing the scan differently.
    np.testing.assert_allclose(flown["position_enu"], enu, atol=1e-3)


# ----------------------------------------------------------------------------------------------
# Learning (slow: python -m pytest -m slow)
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ppo_learns_to_approach_the_target(tmp_path):
    """About 3 minutes of PPO with the default settings, as a user runs it (a fresh process, one XLA
    device per core): the deterministic policy's return rises well above the initial one.

    Measured on the 2-core machine: -231 at step 0 and -120 / -128 after 2 M env steps in two
    2-device runs, then oscillating between -120 and -190. The onset depends on the random
    stream: in this test's own process (1 device) the same flags were still at -231 after 3 M.
    """
    argv = "--total-steps 3000000 --num-evals 4 --eval-episodes 256 --name learn".split() + [
        "--out-dir",
        str(tmp_path),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "train.ppo", *argv], capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stdout + done.stderr
    rows = list(csv.DictReader((tmp_path / "learn" / "metrics.csv").open()))
    returns = [float(r["return_mean"]) for r in rows]
    assert len(returns) == 4 and max(returns[1:]) > returns[0] + 40.0, returns


@pytest.mark.slow  # a whole train.ppo run through main(), as the tiny run
def test_a_diverging_run_stops_with_one_line_and_leaves_no_policy(tmp_path):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc, stdout = _main_quietly(
            [*TINY, "--num-evals", "2", "--learning-rate", "1e30", "--out-dir", str(tmp_path)]
        )
    lines = [line for line in err.getvalue().splitlines() if line.startswith("error: ")]
    assert rc == 1, stdout + err.getvalue()
    assert len(lines) == 1 and "training diverged" in lines[0] and "the last finite state is" in lines[0], (
        err.getvalue()
    )
    assert "Traceback" not in err.getvalue()
    assert not (tmp_path / "t" / "policy.npz").exists()
