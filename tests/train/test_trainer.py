"""Tests of the QR-DQN trainer: the quantile loss, seeds and sweeps of the vmapped update, the CLI,
an end-to-end run with export, and exact resume from a checkpoint.

Compilation dominates the runtime (a compiled `update` costs 10-30 s on a small CPU), so:
- every compiled program is built once per module (`scope="module"` fixtures) at tiny sizes;
- the module turns on JAX's persistent compilation cache (in a fresh temporary directory, so no
  state leaks between test sessions): `run()` builds new closures on every call, and the cache lets
  runs whose programs are identical (the end-to-end run, both resume runs and the resumed one) share one
  compilation;
- the end-to-end run and the resume runs are configured so that their compiled programs are
  identical: `total_steps` enters the program only through the epsilon decay length
  `epsilon_fraction * total_steps`, which is 12.8 env steps in both (0.2 x 64 and 0.1 x 128).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import math
import re
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
import tyro

# Imported here so that import-time messages are not captured by the CLI tests
import blimpjax.envs.blimp  # noqa: F401
from blimpjax.onboard.policy import NumpyPolicy
from train.common import export, sweep
from train.common.launch import UsageError
from train.common.sweep import env_configs as _env_configs
from train.common.sweep import point_values
from train.common.sweep import sweep_grid as _sweep_grid
from train.qrdqn import trainer as qrdqn
from train.qrdqn.losses import bootstrap_targets, quantile_huber_loss, quantile_midpoints
from train.qrdqn.trainer import Args, check_args, compile_train, make_args


def env_configs(args):
    return _env_configs(args.env)


def sweep_grid(args):
    return _sweep_grid(args.env)


def _tree_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(x, y) for x, y in zip(la, lb, strict=True)
    )


def _member(tree, i):
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def _npz(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _assert_same_npz(a, b):
    wa, wb = _npz(a), _npz(b)
    assert sorted(wa) == sorted(wb)
    for key in wa:
        if key == "metadata":
            assert json.loads(str(wa[key])) == json.loads(str(wb[key]))
        else:
            assert wa[key].dtype == wb[key].dtype == np.float32, key
            np.testing.assert_array_equal(wa[key], wb[key], err_msg=key)


# ----------------------------------------------------------------------------------------------
# The quantile-regression loss
# ----------------------------------------------------------------------------------------------


def test_quantile_midpoints():
    tau = quantile_midpoints(4)
    assert tau.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(tau), np.float32([0.125, 0.375, 0.625, 0.875]))
    np.testing.assert_allclose(np.asarray(quantile_midpoints(13)), (np.arange(13) + 0.5) / 13, rtol=1e-7)


# predicted (0, 1) at tau = (0.25, 0.75); targets (0.5, 3); u_ij = target_j - predicted_i.
HAND_PREDICTED = [[0.0, 1.0]]
HAND_TARGET = [[0.5, 3.0]]


def test_quantile_huber_loss_hand_computed_kappa_1():
    # kappa = 1: Huber(u) = u^2 / 2 if |u| <= 1 else |u| - 1/2; weight |tau_i - 1{u < 0}|; divided by kappa =
    # 1.
    # i = 0 (predicted 0, tau 0.25): u = 0.5 -> 0.25 * 0.125 = 0.03125
    #                                u = 3.0 -> 0.25 * (3 - 0.5) = 0.625        mean over j: 0.328125
    # i = 1 (predicted 1, tau 0.75): u = -0.5 -> |0.75 - 1| * 0.125 = 0.03125
    #                                u = 2.0 -> 0.75 * (2 - 0.5) = 1.125       mean over j: 0.578125
    # sum over i: 0.90625; mean over the batch of one: 0.90625.
    loss = quantile_huber_loss(jnp.float32(HAND_PREDICTED), jnp.float32(HAND_TARGET), kappa=1.0)
    assert loss.shape == ()
    assert float(loss) == pytest.approx(0.90625, rel=1e-6)


def test_quantile_huber_loss_hand_computed_kappa_2():
    # kappa = 2: Huber(u) = u^2 / 2 if |u| <= 2 else 2 * (|u| - 1); divided by kappa = 2.
    # i = 0: u = 0.5 -> 0.25 * 0.125 / 2 = 0.015625;  u = 3 -> 0.25 * 4 / 2 = 0.5      mean: 0.2578125
    # i = 1: u = -0.5 -> 0.25 * 0.125 / 2 = 0.015625; u = 2 -> 0.75 * 2 / 2 = 0.75     mean: 0.3828125
    # sum: 0.640625
    loss = quantile_huber_loss(jnp.float32(HAND_PREDICTED), jnp.float32(HAND_TARGET), kappa=2.0)
    assert float(loss) == pytest.approx(0.640625, rel=1e-6)


def test_quantile_huber_loss_is_a_mean_over_the_batch():
    # Row 0 is the hand case (0.90625); row 1 predicts its targets exactly (0): the mean is 0.453125.
    predicted = jnp.float32(HAND_PREDICTED + [[2.0, 2.0]])
    target = jnp.float32(HAND_TARGET + [[2.0, 2.0]])
    assert float(quantile_huber_loss(predicted, target)) == pytest.approx(0.453125, rel=1e-6)


def test_quantile_huber_loss_with_more_targets_than_quantiles():
    # N = 2 predicted (0, 1), N' = 3 targets (0, 0.5, 3): the mean over j now divides by 3.
    # i = 0 (tau 0.25): u = 0, 0.5, 3 -> 0, 0.03125, 0.625             sum 0.65625 / 3
    # i = 1 (tau 0.75): u = -1, -0.5, 2 -> 0.25 * 0.5 = 0.125, 0.03125, 1.125   sum 1.28125 / 3
    # total (0.65625 + 1.28125) / 3 = 0.6458333...
    loss = quantile_huber_loss(jnp.float32([[0.0, 1.0]]), jnp.float32([[0.0, 0.5, 3.0]]))
    assert float(loss) == pytest.approx(1.9375 / 3, rel=1e-6)


def test_quantile_huber_loss_is_zero_when_targets_equal_predictions():
    predicted = jnp.full((3, 5), 1.7, jnp.float32)
    assert float(quantile_huber_loss(predicted, jnp.full((3, 7), 1.7, jnp.float32))) == 0.0
    assert float(quantile_huber_loss(predicted, predicted)) == 0.0


def test_quantile_huber_loss_gradient_pushes_quantiles_toward_targets():
    predicted = jnp.float32([[-1.0, 0.2, 0.8, 2.0]])
    target = jnp.full((1, 6), 0.5, jnp.float32)
    grad_p, grad_t = jax.grad(quantile_huber_loss, argnums=(0, 1))(predicted, target)
    grad_p = np.asarray(grad_p)[0]
    assert np.all(grad_p[:2] < 0.0)  # below the target: a descent step raises them
    assert np.all(grad_p[2:] > 0.0)  # above the target: a descent step lowers them
    assert np.all(np.asarray(grad_t) == 0.0)  # no gradient flows into the (bootstrapped) targets
    stepped = predicted - 0.1 * grad_p
    assert np.all(np.abs(np.asarray(stepped) - 0.5) < np.abs(np.asarray(predicted) - 0.5))


def test_minimising_the_loss_recovers_the_target_quantiles():
    # Targets spread uniformly over [0, 10]; with a small kappa the minimiser is the tau-quantiles.
    target = jnp.linspace(0.0, 10.0, 1001, dtype=jnp.float32)[None]
    grad = jax.grad(lambda p: quantile_huber_loss(p, target, kappa=0.01))

    @jax.jit
    def descend(p):
        return jax.lax.fori_loop(0, 3000, lambda _, p: p - 0.5 * grad(p), p)

    fitted = np.asarray(descend(jnp.zeros((1, 4), jnp.float32)))[0]
    np.testing.assert_allclose(fitted, [1.25, 3.75, 6.25, 8.75], atol=0.05)


def test_bootstrap_targets_hand_computed():
    # Two actions, three quantiles at s'. Row 0: means 2 (action 0) and 1 (action 1) -> action 0;
    # r + d * Z = 1 + 0.5 * (1, 2, 3) = (1.5, 2, 2.5). Row 1: means 0 and 3 -> action 1; a crash
    # (discount 0) leaves the reward alone: (-50, -50, -50).
    next_q = jnp.float32([[[1, 2, 3], [0, 1, 2]], [[-1, 0, 1], [2, 3, 4]]])
    targets = bootstrap_targets(next_q, jnp.float32([1.0, -50.0]), jnp.float32([0.5, 0.0]))
    np.testing.assert_allclose(np.asarray(targets), [[1.5, 2.0, 2.5], [-50.0, -50.0, -50.0]])


def test_bootstrap_targets_over_every_step_at_once_equal_each_step_alone():
    # The trainer computes every gradient step's targets in one call over (steps, batch); each step's
    # slice must be what that step's batch alone gives, bit for bit.
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    next_q = jax.random.normal(k1, (4, 8, 7, 13))
    reward, discount = jax.random.normal(k2, (4, 8)), jax.random.uniform(k3, (4, 8))
    at_once = np.asarray(bootstrap_targets(next_q, reward, discount))
    assert at_once.shape == (4, 8, 13)
    for step in range(4):
        alone = bootstrap_targets(next_q[step], reward[step], discount[step])
        np.testing.assert_array_equal(at_once[step], np.asarray(alone))


# ----------------------------------------------------------------------------------------------
# Seeds and sweeps of the vmapped update (one compiled program, four members)
# ----------------------------------------------------------------------------------------------

TINY = dict(
    num_envs=16,
    log_every=2,
    batch_size=32,
    buffer_size=256,
    learning_starts=0,
    total_steps=16 * 2 * 4,
    eval_episodes=0,
)
# Pinned (not the defaults): one-step returns fill the buffer from the first iteration, and the
# target network and epsilon follow the schedules the assertions below are written for.
TINY |= dict(
    n_step=1, target_update_interval=100_000, epsilon_end=0.02, epsilon_fraction=0.2, gradient_steps=1
)
# The reward these mechanics were written for (w_track 0.95 by default), not the main job's `task`.
TINY |= dict(reward="ours")


def _stack(configs):
    return jax.tree.map(lambda *x: jnp.stack(x), *configs)


@pytest.fixture(scope="module")
def program():
    """The training program of a 2-point w_track sweep with 2 seeds, compiled once for 4 members."""
    args = make_args(**TINY, w_track=(0.5, 0.95), num_seeds=2)
    check_args(args)
    init, update, network = compile_train(args, jax.devices()[:1], donate=False)
    return SimpleNamespace(args=args, init=init, update=update, network=network)


# Member order as in run(): configs outer, seeds inner; a member's key is PRNGKey(seed + s).
KEYS = [0, 1, 0, 1]


def _keys(seeds):
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


@pytest.fixture(scope="module")
def seeds_result(program):
    """Four members on one config (w_track 0.95) with keys 0, 1, 0, 1."""
    (config,) = env_configs(make_args(**TINY))
    assert float(config.w_track) == pytest.approx(0.95)
    stacked = _stack([config] * 4)
    runner0 = program.init(stacked, _keys(KEYS))
    runner1, summary = program.update(stacked, runner0)
    return SimpleNamespace(stacked=stacked, runner0=runner0, runner1=runner1, summary=summary)


def test_update_runs_log_every_iterations_and_learns(seeds_result):
    r0, r1, summary = seeds_result.runner0, seeds_result.runner1, seeds_result.summary
    np.testing.assert_array_equal(np.asarray(r0.env_steps), [0, 0, 0, 0])
    # 16 envs x 2 iterations
    np.testing.assert_array_equal(np.asarray(r1.env_steps), [32, 32, 32, 32])
    np.testing.assert_array_equal(np.asarray(r1.buffer.size), [2, 2, 2, 2])  # slots of 16 transitions
    np.testing.assert_array_equal(np.asarray(r1.buffer.position), [2, 2, 2, 2])
    for k in ("loss", "epsilon", "episodes", "reward_mean"):
        assert summary[k].shape == (4,), k
    assert np.all(np.isfinite(np.asarray(summary["loss"]))) and np.all(np.asarray(summary["loss"]) > 0.0)
    # epsilon decays over 0.2 x 128 = 25.6 env steps, so it has reached its end value after 32.
    np.testing.assert_allclose(np.asarray(summary["epsilon"]), 0.02, atol=1e-6)
    for i in range(4):  # learning_starts = 0: both iterations took a gradient step
        before, after = _member(r0.params, i), _member(r1.params, i)
        assert all(
            not np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True)
        )
    # The target network has not been updated yet (target_update_interval 100,000 env steps).
    assert _tree_equal(jax.tree.map(np.asarray, r1.target_params), jax.tree.map(np.asarray, r0.params))


def test_different_seeds_give_different_params(seeds_result):
    p = seeds_result.runner1.params
    for a, b in zip(jax.tree.leaves(_member(p, 0)), jax.tree.leaves(_member(p, 1)), strict=True):
        assert not np.array_equal(a, b)


def test_same_seed_gives_bit_identical_state(program, seeds_result):
    first = jax.tree.map(np.asarray, seeds_result.runner1)
    runner1, _ = program.update(seeds_result.stacked, program.init(seeds_result.stacked, _keys(KEYS)))
    second = jax.tree.map(np.asarray, runner1)
    assert _tree_equal(first.params, second.params)
    assert _tree_equal(first, second)  # the whole state: buffer, envs, optimiser, key
    # Members 0 and 2 have the same key and config, within one call too.
    assert _tree_equal(_member(first, 0), _member(first, 2))
    assert _tree_equal(_member(first, 1), _member(first, 3))


def test_sweep_grid_is_the_cartesian_product():
    args = make_args(**TINY, w_track=(0.5, 0.95), num_seeds=2)
    grid = sweep_grid(args)
    assert [p["w_track"] for p in grid] == [0.5, 0.95]
    # w_progress and w_success: the reward's defaults (the altitude reward's differ), resolved by make_config
    assert all("w_success" not in p and "w_progress" not in p for p in grid)
    assert all(float(c.w_success) == 1.0 for c in env_configs(args))
    # --eps: the old spelling of --success-radius-m
    args = make_args(**TINY, w_track=(0.5, 0.95), eps=(5.0, 10.0, 20.0))
    grid = sweep_grid(args)
    assert [(p["w_track"], p["success_radius_m"]) for p in grid] == [
        (w, e) for w in (0.5, 0.95) for e in (5.0, 10.0, 20.0)
    ]
    configs = env_configs(args)
    np.testing.assert_allclose([float(c.w_track) for c in configs], [p["w_track"] for p in grid], rtol=1e-6)
    np.testing.assert_allclose(
        [float(c.success_radius_m) for c in configs], [p["success_radius_m"] for p in grid], rtol=1e-6
    )
    assert sweep.labels(grid)[1] == "w_track 0.5, success_radius_m 10, "


@pytest.fixture(scope="module")
def sweep_result(program):
    configs = env_configs(program.args)
    assert len(configs) == 2
    stacked = _stack([c for c in configs for _ in range(program.args.num_seeds)])
    np.testing.assert_allclose(np.asarray(stacked.w_track), [0.5, 0.5, 0.95, 0.95])
    runner0 = program.init(stacked, _keys(KEYS))
    runner1, summary = program.update(stacked, runner0)
    return SimpleNamespace(
        runner0=jax.tree.map(np.asarray, runner0), runner1=jax.tree.map(np.asarray, runner1), summary=summary
    )


def test_sweep_trains_four_members(sweep_result):
    assert len(sweep_grid(make_args(**TINY, w_track=(0.5, 0.95), num_seeds=2))) == 2
    np.testing.assert_array_equal(sweep_result.runner1.env_steps, [32, 32, 32, 32])
    assert np.all(np.isfinite(np.asarray(sweep_result.summary["loss"])))
    # Rewards depend on w_track: the two configurations see different mean rewards.
    reward = np.asarray(sweep_result.summary["reward_mean"])
    assert reward[0] != reward[2] and reward[1] != reward[3]


def test_sweep_configs_with_the_same_seed_start_paired_and_then_differ(sweep_result):
    r0, r1 = sweep_result.runner0, sweep_result.runner1
    for same_seed in ((0, 2), (1, 3)):
        i, j = same_seed
        # same seed: same initial network
        assert _tree_equal(_member(r0.params, i), _member(r0.params, j))
        for a, b in zip(
            jax.tree.leaves(_member(r1.params, i)), jax.tree.leaves(_member(r1.params, j)), strict=True
        ):
            assert not np.array_equal(a, b)  # different w_track: different training


def test_sweep_member_does_not_depend_on_the_other_members(sweep_result, seeds_result):
    # Member 2 of the sweep (w_track 0.95, seed 0) is member 0 of the single-config batch.
    single = jax.tree.map(np.asarray, seeds_result.runner1)
    assert _tree_equal(_member(sweep_result.runner1, 2), _member(single, 0))
    assert _tree_equal(_member(sweep_result.runner1, 3), _member(single, 1))


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        (["--w-track", "-1"], "--w-track must be in"),
        (["--w-track", "0.5", "-1"], "--w-track must be in"),
        (["--w-track"], "--w-track needs at least one value"),
        (["--total-steps", "10"], "--total-steps 10 < one chunk"),
        (["--gamma", "2"], "--gamma must be in [0, 1], got 2.0"),
        (["--learning-rate", "0"], "--learning-rate must be > 0"),
        (
            ["--num-envs", "64", "--buffer-size", "32", "--total-steps", "100000"],
            "--buffer-size must hold one iteration",
        ),
        (
            ["--num-envs", "64", "--buffer-size", "128", "--batch-size", "256"],
            "--buffer-size must hold one iteration and one batch",
        ),
        (["--eval-episodes", "-1"], "--eval-episodes must be >= 0"),
        (["--learning-starts", "-1"], "--learning-starts must be >= 0"),
        (["--eval-obs-noise", "1.5"], "--eval-obs-noise must be in [0, 1]"),
        (["--gradient-steps", "0"], "--gradient-steps must be >= 1"),
        (["--buoyancy-range", "1.1", "0.9"], "--buoyancy-range must be [low, high]"),
        (["--spawn-altitude-range", "120", "40"], "--spawn-altitude-range-m must be [low, high]"),
        (["--target-altitude-range-m", "0", "50"], "--target-altitude-range-m must be in"),
        (["--crash-penalty", "-5"], "--crash-penalty must be in"),
        (["--on-target-share", "1.5"], "--on-target-share must be in"),
        (["--resume", "no/such/run"], "--resume no/such/run: no config.json there"),
    ],
)
def test_cli_usage_error_is_one_line_and_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert qrdqn.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ")
    assert message in lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "checkpoints").exists()  # nothing was written


def test_spawn_and_target_altitude_flags_reach_the_env_config():
    (config,) = env_configs(make_args(**TINY, preset="full", spawn_altitude_range=(40.0, 60.0)))
    np.testing.assert_array_equal(np.asarray(config.spawn_altitude_range_m), [40.0, 60.0])
    # the full preset's
    np.testing.assert_array_equal(np.asarray(config.target_altitude_range_m), [20.0, 150.0])
    (paper,) = env_configs(make_args(**TINY, target_altitude_range=(50.0, 50.0)))
    assert float(paper.crash_penalty) == 0.0  # the paper's reward unless asked
    np.testing.assert_array_equal(np.asarray(paper.spawn_altitude_range_m), [100.0, 100.0])
    np.testing.assert_array_equal(np.asarray(paper.target_altitude_range_m), [50.0, 50.0])


def test_check_args_raises_usage_error():
    with pytest.raises(UsageError, match="--gamma"):
        check_args(make_args(**TINY, gamma=1.5))
    assert issubclass(UsageError, ValueError)
    check_args(make_args(**TINY))  # the tiny configuration itself is valid


def test_cli_unknown_preset_is_one_line_and_exit_2(capsys):
    assert qrdqn.main(["--preset", "bogus"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: invalid choice 'bogus' for argument '--preset'"), (
        err
    )


# ----------------------------------------------------------------------------------------------
# An end-to-end run through main(), then export
# ----------------------------------------------------------------------------------------------

BASE_FLAGS = "--num-envs 16 --log-every 2 --batch-size 32 --buffer-size 256 --learning-starts 0".split()
BASE_FLAGS += "--checkpoint-every 1 --target-update-interval 48 --n-step 2 --epsilon-end 0.02".split()
BASE_FLAGS += ["--num-evals", "0"]  # the runs below resume and compare; the tiny run has the curve
E2E_FLAGS = [*BASE_FLAGS[:-2], "--num-evals", "2", "--curve-episodes", "8"] + [
    "--total-steps",
    str(16 * 2 * 2),
    "--epsilon-fraction",
    "0.2",
    "--eval-episodes",
    "8",
    "--name",
    "t",
]
CSV_HEADER = (
    "member,config,seed,chunk,env_steps,wall_s,steps_per_s,episodes,success_rate,held_rate,return_mean,"
    "crashes,loss,epsilon,greedy_success_rate,greedy_held_rate,eval_s"
)


def _main_quietly(argv) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = qrdqn.main(argv)
    return rc, out.getvalue()


def _rows(path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        rc, stdout = _main_quietly(E2E_FLAGS)
    return SimpleNamespace(rc=rc, stdout=stdout, root=root, run_dir=root / "checkpoints" / "runs" / "t")


def test_tiny_run_writes_the_run_directory(tiny_run):
    assert tiny_run.rc == 0
    for name in ("config.json", "metrics.csv", "policy.npz", "results.json", "orbax"):
        assert (tiny_run.run_dir / name).exists(), name
    # The saved config is the CLI's Args, and it loads back to the same Args.
    config = json.loads((tiny_run.run_dir / "config.json").read_text())
    assert (
        config["total_steps"] == 64
        and config["num_envs"] == 16
        and config["name"] == "t"
        and config["resume"] is None
    )
    cli_args = tyro.cli(Args, args=E2E_FLAGS)
    loaded = qrdqn.load_args(tiny_run.run_dir)
    assert loaded.run.resume == tiny_run.run_dir
    assert dataclasses.replace(loaded, run=dataclasses.replace(loaded.run, resume=None)) == cli_args
    # max_to_keep = 2: both chunk checkpoints are there.
    assert ocp.CheckpointManager(tiny_run.run_dir / "orbax").all_steps() == [1, 2]
    assert "[100.0%]" in tiny_run.stdout


def test_tiny_run_metrics_csv(tiny_run):
    path = tiny_run.run_dir / "metrics.csv"
    assert path.read_text().splitlines()[0] == CSV_HEADER
    rows = _rows(path)
    assert len(rows) == 2
    assert [(r["member"], r["config"], r["seed"], r["chunk"], r["env_steps"]) for r in rows] == [
        ("0", "0", "0", "1", "32"),
        ("0", "0", "0", "2", "64"),
    ]
    for r in rows:
        assert math.isfinite(float(r["loss"])) and float(r["loss"]) > 0.0
        assert float(r["epsilon"]) == pytest.approx(0.02)  # decayed over 12.8 env steps
        assert 0.0 <= float(r["held_rate"]) <= float(r["success_rate"]) <= 1.0  # held implies reached
        assert int(r["episodes"]) >= 0 and int(r["crashes"]) >= 0
        # --num-evals 2 over 2 chunks: a greedy evaluation after each, its time counted apart
        assert 0.0 <= float(r["greedy_held_rate"]) <= float(r["greedy_success_rate"]) <= 1.0
        assert 0.0 < float(r["eval_s"]) < float(r["wall_s"])
        # 8 curve episodes
        greedy = float(r["greedy_success_rate"])
        assert greedy * 8 == pytest.approx(round(greedy * 8))
    assert float(rows[1]["eval_s"]) > float(rows[0]["eval_s"])


def test_tiny_run_results_and_policy(tiny_run):
    results = json.loads((tiny_run.run_dir / "results.json").read_text())
    (member,) = results["members"]
    args = tyro.cli(Args, args=E2E_FLAGS)
    assert member["member"] == 0 and member["seed"] == 0
    assert member["config"] == point_values(env_configs(args)[0])
    # the main job's default reward, `task`: no progress term, the time-to-go shaping at the learner's gamma
    assert member["config"]["w_progress"] == 0.0 and member["config"]["success_radius_m"] == 10.0
    assert member["config"]["w_time_to_go"] == pytest.approx(0.1)
    assert member["config"]["shaping_gamma"] == 0.995
    assert 0.0 <= member["success_rate"] <= 1.0
    # 8 evaluation episodes
    assert member["success_rate"] * 8 == pytest.approx(round(member["success_rate"] * 8))
    assert math.isfinite(member["return_mean"])
    assert results["wall_s"] > 0.0
    # where the greedy curve first reached 50 / 80 / 90 % (a tiny run: nowhere, or at one of its 2 chunks)
    first = member["greedy_success_first"]
    assert set(first) == {"0.5", "0.8", "0.9"}
    assert all(hit is None or hit["env_steps"] in (32, 64) for hit in first.values())
    # Trained with the trainer's observation noise, evaluated under the task's.
    assert member["config"]["obs_noise_std"] == 0.02 and results["eval_obs_noise_std"] == 0.05
    policy = NumpyPolicy.load(tiny_run.run_dir / "policy.npz")
    assert policy.metadata["reward_config"] == member["config"]
    assert policy.metadata["preset"] == "paper" and policy.num_actions == 7
    assert 0 <= policy.act(np.zeros(10, np.float32)) < 7


def test_the_greedy_curve_leaves_the_training_as_it_is(tiny_run, tmp_path, monkeypatch):
    """--num-evals draws nothing from the training: without it the run ends on the same weights, with
    the same training columns in metrics.csv."""
    monkeypatch.chdir(tmp_path)
    flags = list(E2E_FLAGS)
    flags[flags.index("--name") + 1], flags[flags.index("--num-evals") + 1] = "plain", "0"
    rc, _ = _main_quietly(flags)
    assert rc == 0
    plain = tmp_path / "checkpoints" / "runs" / "plain"
    _assert_same_npz(plain / "policy.npz", tiny_run.run_dir / "policy.npz")
    training = ("chunk", "env_steps", "episodes", "success_rate", "held_rate", "return_mean", "loss")
    with_curve, without = _rows(tiny_run.run_dir / "metrics.csv"), _rows(plain / "metrics.csv")
    assert [[r[k] for k in training] for r in without] == [[r[k] for k in training] for r in with_curve]
    assert all(r["greedy_success_rate"] == "" and r["eval_s"] == "0.0" for r in without)
    assert "greedy_success_first" not in json.loads((plain / "results.json").read_text())["members"][0]


def test_export_writes_the_runs_final_policy(tiny_run, tmp_path, capsys):
    out = tmp_path / "p.npz"
    assert export.main([str(tiny_run.run_dir), "--out", str(out)]) == 0
    assert "checkpoint 2" in capsys.readouterr().out
    _assert_same_npz(out, tiny_run.run_dir / "policy.npz")


def test_export_errors(tiny_run, tmp_path, capsys):
    assert export.main([str(tiny_run.run_dir), "--out", str(tmp_path / "p.npz"), "--member", "1"]) == 2
    assert capsys.readouterr().err.strip() == "error: --member must be in [0, 0]"
    assert export.main([str(tmp_path), "--out", str(tmp_path / "p.npz")]) == 2
    assert "is not a training run" in capsys.readouterr().err
    assert not (tmp_path / "p.npz").exists()


# ----------------------------------------------------------------------------------------------
# Resume: an interrupted and resumed run ends bit-identical to an uninterrupted one
# ----------------------------------------------------------------------------------------------

# Four chunks; epsilon_fraction 0.1 keeps the compiled program that of the end-to-end run.
RESUME_FLAGS = BASE_FLAGS + [
    "--total-steps",
    str(16 * 2 * 4),
    "--epsilon-fraction",
    "0.1",
    "--eval-episodes",
    "0",
]


@pytest.fixture(scope="module")
# after tiny_run: reuses its compilation through the cache
def resume_runs(tmp_path_factory, tiny_run):
    root = tmp_path_factory.mktemp("resume")
    runs = root / "checkpoints" / "runs"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        rc_a, _ = _main_quietly(RESUME_FLAGS + ["--name", "a"])
        assert rc_a == 0

        # Run B dies after chunk 3 is computed and logged, before its checkpoint is written (as a
        # SIGKILL there would); checkpoint 2 is complete on disk.
        real_save = ocp.CheckpointManager.save

        def save_or_die(self, step, *args, **kwargs):
            if step >= 3:
                self.wait_until_finished()
                raise KeyboardInterrupt
            return real_save(self, step, *args, **kwargs)

        with pytest.MonkeyPatch.context() as kill:
            kill.setattr(ocp.CheckpointManager, "save", save_or_die)
            with pytest.raises(KeyboardInterrupt):
                _main_quietly(RESUME_FLAGS + ["--name", "b"])
        interrupted = SimpleNamespace(
            steps=ocp.CheckpointManager(runs / "b" / "orbax").all_steps(),
            files=sorted(p.name for p in (runs / "b").iterdir()),
            chunks=[r["chunk"] for r in _rows(runs / "b" / "metrics.csv")],
        )
        rc_b, stdout_b = _main_quietly(["--resume", "checkpoints/runs/b"])
    return SimpleNamespace(
        a=runs / "a", b=(runs / "b").resolve(), rc_b=rc_b, stdout_b=stdout_b, interrupted=interrupted
    )


def test_interrupted_run_left_checkpoint_2(resume_runs):
    assert resume_runs.interrupted.steps == [1, 2]
    assert resume_runs.interrupted.files == ["config.json", "metrics.csv", "orbax", "tensorboard"]
    assert resume_runs.interrupted.chunks == ["1", "2", "3"]


def test_resume_continues_from_the_last_checkpoint(resume_runs):
    assert resume_runs.rc_b == 0
    assert f"resumed {resume_runs.b} at chunk 2 / 4" in resume_runs.stdout_b
    progress = re.findall(r"^\[\s*([\d.]+)%\]", resume_runs.stdout_b, flags=re.M)
    assert progress == ["75.0", "100.0"]  # only chunks 3 and 4 were trained again
    assert ocp.CheckpointManager(resume_runs.b / "orbax").all_steps() == [3, 4]
    config = json.loads((resume_runs.b / "config.json").read_text())
    assert config["total_steps"] == 128 and config["name"] == "b"


def test_resume_is_bit_exact(resume_runs):
    _assert_same_npz(resume_runs.a / "policy.npz", resume_runs.b / "policy.npz")
    # The whole training state of the last checkpoint too: buffer, envs, optimiser, key, target network.
    state_a = ocp.CheckpointManager(resume_runs.a / "orbax").restore(4, args=ocp.args.StandardRestore())
    state_b = ocp.CheckpointManager(resume_runs.b / "orbax").restore(4, args=ocp.args.StandardRestore())
    assert _tree_equal(state_a, state_b)


def test_resumed_log_rows_match_the_uninterrupted_run(resume_runs):
    timing = ("wall_s", "steps_per_s", "eval_s")
    rows_a = {
        r["chunk"]: {k: v for k, v in r.items() if k not in timing}
        for r in _rows(resume_runs.a / "metrics.csv")
    }
    rows_b = {
        r["chunk"]: {k: v for k, v in r.items() if k not in timing}
        for r in _rows(resume_runs.b / "metrics.csv")
    }
    assert list(rows_a) == ["1", "2", "3", "4"]
    assert rows_b == rows_a  # the last row written for each chunk


def test_resumed_log_has_each_chunk_once(resume_runs):
    assert [r["chunk"] for r in _rows(resume_runs.b / "metrics.csv")] == ["1", "2", "3", "4"]


# ----------------------------------------------------------------------------------------------
# Reliability: a diverging run stops, a damaged checkpoint is skipped, a run can be extended,
# a name is never reused silently, and TensorBoard sees every run
# ----------------------------------------------------------------------------------------------


def _main_captured(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = qrdqn.main(argv)
    return rc, out.getvalue(), err.getvalue()


def _all_finite(tree) -> bool:
    return all(
        np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree) if np.asarray(x).dtype.kind == "f"
    )


@pytest.fixture(scope="module")
def diverged_run(tmp_path_factory):
    """The issue's report: a learning rate of 1e30 makes the loss NaN within a few chunks."""
    root = tmp_path_factory.mktemp("nan")
    flags = RESUME_FLAGS + ["--total-steps", str(16 * 2 * 8), "--learning-rate", "1e30", "--name", "nan"]
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        rc, out, err = _main_captured(flags)
    return SimpleNamespace(rc=rc, out=out, err=err, run_dir=root / "checkpoints" / "runs" / "nan")


def test_a_diverging_run_stops_with_one_line_and_keeps_its_finite_checkpoints(diverged_run):
    assert diverged_run.rc == 1, diverged_run.out + diverged_run.err
    (line,) = diverged_run.err.strip().splitlines()
    chunk = int(re.search(r"training diverged in chunk (\d+)", line).group(1))
    assert "Traceback" not in diverged_run.out + diverged_run.err
    assert (
        not (diverged_run.run_dir / "policy.npz").exists()
        and not (diverged_run.run_dir / "results.json").exists()
    )
    manager = ocp.CheckpointManager(diverged_run.run_dir / "orbax")
    steps = manager.all_steps()
    assert steps and max(steps) == chunk - 1 and f"checkpoint {chunk - 1} in" in line
    for step in steps:  # every kept checkpoint is finite: the divergence was never saved over them
        assert _all_finite(manager.restore(step, args=ocp.args.StandardRestore())), step
    rows = _rows(diverged_run.run_dir / "metrics.csv")
    assert rows[-1]["chunk"] == str(chunk) and not math.isfinite(float(rows[-1]["loss"]))


def _damage_latest(run_dir) -> int:
    step = max(ocp.CheckpointManager(run_dir / "orbax").all_steps())
    data = sorted((run_dir / "orbax" / str(step)).rglob("d/*"), key=lambda p: p.stat().st_size)[-1]
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])  # cut short, as a full disk would
    return step


@pytest.fixture(scope="module")
def damaged_run(tmp_path_factory, resume_runs):
    """Run A (4 chunks, finished) with its checkpoint 4 cut short, exported, then resumed and extended to 6
    chunks."""
    import shutil

    root = tmp_path_factory.mktemp("damaged")
    run_dir = root / "checkpoints" / "runs" / "a"
    shutil.copytree(resume_runs.a, run_dir)
    damaged = _damage_latest(run_dir)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc_export = export.main([str(run_dir), "--out", str(root / "exported.npz")])
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        rc, stdout, err = _main_captured(["--resume", "checkpoints/runs/a", "--total-steps", str(16 * 2 * 6)])
    return SimpleNamespace(
        root=root,
        run_dir=run_dir.resolve(),
        damaged=damaged,
        rc_export=rc_export,
        export_out=out.getvalue(),
        rc=rc,
        out=stdout,
        err=err,
    )


def test_export_falls_back_to_the_newest_intact_checkpoint(damaged_run):
    assert damaged_run.damaged == 4 and damaged_run.rc_export == 0
    assert "note: checkpoint 4 is damaged" in damaged_run.export_out
    assert "checkpoint 3)" in damaged_run.export_out
    assert (damaged_run.run_dir / "orbax-damaged" / "4").is_dir()  # set aside, not deleted


def test_resume_extends_a_run_from_its_newest_intact_checkpoint(damaged_run, resume_runs):
    assert damaged_run.rc == 0, damaged_run.err
    assert damaged_run.err == ""  # no absl or orbax warnings on a resume
    assert f"resumed {damaged_run.run_dir} at chunk 3 / 6" in damaged_run.out
    assert json.loads((damaged_run.run_dir / "config.json").read_text())["total_steps"] == 16 * 2 * 6
    assert ocp.CheckpointManager(damaged_run.run_dir / "orbax").all_steps() == [5, 6]
    rows = _rows(damaged_run.run_dir / "metrics.csv")
    assert [r["chunk"] for r in rows] == ["1", "2", "3", "4", "5", "6"]
    # Chunk 4 trained again from checkpoint 3 is the uninterrupted run's chunk 4 (epsilon has decayed in
    # both).
    timing = ("wall_s", "steps_per_s", "eval_s")
    again = {k: v for k, v in rows[3].items() if k not in timing}
    assert again == {k: v for k, v in _rows(resume_runs.a / "metrics.csv")[3].items() if k not in timing}


def test_after_a_failed_restore_asyncio_drops_only_the_abandoned_reads_reports(damaged_run, caplog):
    """CI once printed "ERROR:asyncio:_GatheringFuture exception was never retrieved" for a damaged
    checkpoint's abandoned read, garbage-collected after the silenced window: now filtered for good,
    deterministically here (a future with that exception, collected), while other asyncio errors pass."""
    import asyncio
    import gc

    def collected_future(message: str) -> None:
        loop = asyncio.new_event_loop()
        future = loop.create_future()
        future.set_exception(ValueError(message))
        del future
        gc.collect()
        loop.close()

    assert damaged_run.rc_export == 0  # the failed restore of checkpoint 4 happened in this process
    with caplog.at_level(logging.ERROR, logger="asyncio"):
        collected_future(
            'OUT_OF_RANGE: Error reading "window.next_obs/0.0.0.0" in OCDBT database at local file'
        )
        assert not [r for r in caplog.records if r.name == "asyncio"]
        collected_future("an error of someone else's")
        assert [r for r in caplog.records if r.name == "asyncio" and "never retrieved" in r.getMessage()]


def test_tensorboard_has_the_scalars_and_hparams_of_a_run(tiny_run, damaged_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = EventAccumulator(str(tiny_run.run_dir / "tensorboard" / "member-0"))
    board.Reload()
    assert {"train/success_rate", "train/loss", "train/return_mean", "train/epsilon"} <= set(
        board.Tags()["scalars"]
    )
    losses = [(e.step, e.value) for e in board.Scalars("train/loss")]
    csv_losses = [(int(r["env_steps"]), float(r["loss"])) for r in _rows(tiny_run.run_dir / "metrics.csv")]
    assert [s for s, _ in losses] == [s for s, _ in csv_losses]
    np.testing.assert_allclose([v for _, v in losses], [v for _, v in csv_losses], rtol=1e-4)
    hparams = board.PluginTagToContent("hparams")
    assert hparams, "no HParams entry"
    results = json.loads((tiny_run.run_dir / "results.json").read_text())["members"][0]
    assert [e.value for e in board.Scalars("hparam/success_rate")] == [pytest.approx(results["success_rate"])]
    # A resumed run's events after its checkpoint replace the earlier ones (TensorBoard's purge step):
    # run A logged 32 .. 128, the resume from checkpoint 3 (96 steps) logged 128 .. 192.
    resumed = EventAccumulator(str(damaged_run.run_dir / "tensorboard" / "member-0"))
    resumed.Reload()
    assert [e.step for e in resumed.Scalars("train/loss")] == [32, 64, 96, 128, 160, 192]


def test_eval_success_reproduces_the_trainers_evaluation(tiny_run, tmp_path):
    """From the exported file alone, eval.score.success flies the trainer's final evaluation again: the same
    episodes under the same (task's) noise, though the policy trained with less."""
    from eval.score import success

    (member,) = json.loads((tiny_run.run_dir / "results.json").read_text())["members"]
    out = tmp_path / "again.json"
    assert success.main([str(tiny_run.run_dir / "policy.npz"), "--episodes", "8", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["return_mean"] == pytest.approx(member["return_mean"], rel=1e-5)
    assert (row["success_rate"], row["held_rate"]) == pytest.approx(
        (member["success_rate"], member["held_rate"])
    )
    assert (
        success.main(
            [
                str(tiny_run.run_dir / "policy.npz"),
                "--episodes",
                "8",
                "--obs-noise",
                "0.02",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())[0]["return_mean"] != pytest.approx(member["return_mean"], rel=1e-5)


def test_a_reused_name_is_refused_and_overwrite_replaces_it(tiny_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tiny_run.root)
    before = (tiny_run.run_dir / "metrics.csv").read_text()
    rc, out, err = _main_captured(E2E_FLAGS)
    assert rc == 2 and err.count("\n") == 1 and "exists: --resume" in err and "--overwrite replaces it" in err
    assert (tiny_run.run_dir / "metrics.csv").read_text() == before  # nothing of the old run touched
    from train.common import rundir

    old = tmp_path / "runs" / "x"
    old.mkdir(parents=True)
    (old / "metrics.csv").write_text("old")
    assert rundir.run_directory("x", "qrdqn", tmp_path / "runs", overwrite=True) == old.resolve()
    assert list(old.iterdir()) == []


def test_resume_refuses_a_checkpoint_of_another_network_size(resume_runs, tmp_path, monkeypatch):
    import shutil

    run_dir = tmp_path / "checkpoints" / "runs" / "a"
    shutil.copytree(resume_runs.a, run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    # the checkpoints hold 64
    (run_dir / "config.json").write_text(json.dumps({**config, "hidden": 8}))
    monkeypatch.chdir(tmp_path)
    rc, out, err = _main_captured(["--resume", "checkpoints/runs/a"])
    assert rc == 2 and "Traceback" not in out + err
    (line,) = err.strip().splitlines()
    assert (
        "does not fit this run's settings: params/params/dense_0/bias is (1, 64) there and (1, 8) here"
        in line
    )


def test_a_damaged_checkpoint_costs_one_note_and_no_noise(resume_runs, tmp_path):
    """In a process of its own (as a user runs it): orbax's abandoned reads of the damaged
    checkpoint printed thousands of "Event loop is closed" lines to stderr before the fix."""
    import shutil
    import subprocess
    import sys

    run_dir = tmp_path / "a"
    shutil.copytree(resume_runs.a, run_dir)
    _damage_latest(run_dir)
    command = [sys.executable, "-m", "train.common.export", str(run_dir), "--out", str(tmp_path / "p.npz")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stderr == "", done.stderr[-2000:]
    assert "note: checkpoint 4 is damaged" in done.stdout and "(member 0, checkpoint 3)" in done.stdout
