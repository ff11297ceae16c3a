"""One meaning per controller name in every eval tool: a bare name flies the paper preset, `-full` the
full one; eval.score.success takes --no-noise and --backend like the other eval tools."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from blimpjax.control.controllers import PIDController, load_controller
from blimpjax.control.names import (
    CONTROLLER_NAMES,
    LAZY_PRESETS,
    PID_PRESETS,
    PLANNER_PRESETS,
    TEACHER_PID_PRESETS,
    TEACHERS,
)
from eval.score import success
from eval.score.tasks import make_controllers

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "main-qrdqn" / "policy.npz"
PRESETS = {"pid": "paper", "pid-full": "full", "teacher-pid": "paper", "teacher-pid-full": "full"}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_eval_tasks_flies_each_pid_name_on_its_preset(name):
    (controller,) = make_controllers((name,), noise=True)
    assert isinstance(controller, PIDController)
    assert controller.config.preset == PRESETS[name] and controller.name == name


def test_the_tools_list_every_name_there_is():
    every = {*PID_PRESETS, *TEACHER_PID_PRESETS, *PLANNER_PRESETS, *LAZY_PRESETS, *TEACHERS}
    assert set(CONTROLLER_NAMES) == every and len(CONTROLLER_NAMES) == len(every)


def test_every_teacher_gain_set_has_one_name_in_the_tools_and_one_in_the_trainers_flag():
    """The gain sets are listed three times (`blimpjax.envs.pid.TEACHER_GAIN_SETS`, the JAX-free
    `TEACHERS` of the tools, the choices of `train.qrdqn --teacher-gains`): the three agree."""
    import typing

    from blimpjax.envs.pid import TEACHER_GAIN_SETS
    from train.qrdqn.config import QRDQNConfig

    flag = typing.get_type_hints(QRDQNConfig)["teacher_gains"]
    assert sorted(TEACHERS.values()) == sorted(TEACHER_GAIN_SETS) == sorted(typing.get_args(flag))


def test_load_controller_knows_the_same_pid_names():
    assert load_controller("pid").config.preset == "paper"
    assert load_controller("pid-full").config.preset == "full"
    with pytest.raises(ValueError, match="pid-full"):
        load_controller("pid-paper")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_eval_success_flies_the_same_names_on_the_same_presets(name):
    config, act, _ = success.resolve(name, success.Args(policy=()), {}, None)
    assert isinstance(act, PIDController) and config.preset == PRESETS[name]
    assert float(config.obs_noise_std) == pytest.approx(0.05) and float(
        config.action_noise_std
    ) == pytest.approx(0.05)


def test_eval_success_no_noise_and_backend_reach_the_policy():
    args = success.Args(policy=(POLICY,), noise=False, backend="numpy")
    config, act, _ = success.resolve(str(POLICY), args, {}, None)
    assert float(config.obs_noise_std) == 0.0 and float(config.action_noise_std) == 0.0
    assert act.__self__.backend == "numpy"
    assert success.main([str(POLICY), "--no-noise", "--obs-noise", "0.02"]) == 2


@pytest.mark.slow
def test_eval_success_numpy_backend_takes_the_jax_decisions(tmp_path):
    """--backend numpy runs the exported numpy code: noise-free, the same decisions as JAX on the same
    episodes (the rows record --no-noise and the backend)."""
    rows = {}
    for backend in ("jax", "numpy"):
        out = tmp_path / f"{backend}.json"
        argv = [str(POLICY), "--episodes", "2", "--episode-steps", "6", "--no-noise", "--backend", backend]
        assert success.main([*argv, "--json", str(out)]) == 0
        (rows[backend],) = json.loads(out.read_text())
    assert rows["jax"]["noise"] is False and rows["jax"]["obs_noise_std"] == 0.0
    assert rows["numpy"]["backend"] == "numpy" and "backend" not in rows["jax"]
    assert rows["numpy"]["return_mean"] == pytest.approx(rows["jax"]["return_mean"], abs=1e-3)
