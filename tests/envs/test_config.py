"""One source of truth: EnvConfig's defaults are the trainers' flag defaults, and EnvConfig() is the main
job's env."""

from __future__ import annotations

import dataclasses
import io
import re
import subprocess
import sys
from contextlib import redirect_stdout

import numpy as np
import pytest
import tyro

from blimpjax.envs.config import PRESETS, REWARDS, EnvConfig, make_config
from train.common import sweep
from train.ppo import trainer as ppo
from train.qrdqn import trainer as qrdqn


def _fields_equal(a: EnvConfig, b: EnvConfig, skip: tuple[str, ...] = ()) -> list[str]:
    """Names of the fields on which two configs differ."""
    differ = []
    for field in dataclasses.fields(EnvConfig):
        if field.name in skip:
            continue
        x, y = getattr(a, field.name), getattr(b, field.name)
        if not np.array_equal(
            np.asarray(x, np.float32) if not isinstance(x, str) else x,
            np.asarray(y, np.float32) if not isinstance(y, str) else y,
        ):
            differ.append(field.name)
    return differ


def _help(main) -> str:
    out = io.StringIO()
    with redirect_stdout(out), pytest.raises(SystemExit):
        main(["--help"])
    return re.sub(r"[\s│╭╮╰╯─]+", " ", out.getvalue())


def test_the_main_jobs_flags_build_envconfig_defaults():
    args = tyro.cli(qrdqn.Args, args=[])
    (config,) = sweep.env_configs(args.env)
    # The trainer's own training default: less observation noise than the task's, which it evaluates under;
    # its reward is `task` (the library's EnvConfig() keeps `ours`)
    assert _fields_equal(config, make_config(reward="task")) == ["obs_noise_std"]
    differ = sorted(k for k, v in REWARDS["task"].items() if v != getattr(EnvConfig(), k))
    assert sorted(_fields_equal(make_config(reward="task"), EnvConfig())) == differ
    assert float(config.obs_noise_std) == pytest.approx(0.02) and sweep.QRDQN_TRAINING_DEFAULTS == {
        "obs_noise_std": 0.02
    }
    assert args.run.eval_obs_noise == pytest.approx(float(EnvConfig().obs_noise_std)) == pytest.approx(0.05)
    # the library's default reward, ours: the paper's plus our progress term
    assert float(EnvConfig().w_progress) == 0.5


def test_ppo_flags_build_envconfig_defaults_with_continuous_actions():
    config = ppo.env_config(tyro.cli(ppo.Args, args=[]))
    assert config.continuous
    # the time-to-go shaping's discount is PPO's own (--discounting 0.97), not the task's 0.995
    assert float(config.shaping_gamma) == pytest.approx(ppo.Args().discounting)
    assert _fields_equal(config, EnvConfig(), skip=("continuous", "shaping_gamma")) == []


def test_every_env_field_has_a_flag_whose_default_is_envconfigs():
    flags = sweep.env_flags(sweep=True)
    default = EnvConfig()
    names = {f.name for f in dataclasses.fields(flags)}
    for field in dataclasses.fields(EnvConfig):
        if field.name in sweep.NOT_FLAGS:
            continue
        assert field.name in names, field.name
        flag_default = next(f.default for f in dataclasses.fields(flags) if f.name == field.name)
        want = np.asarray(getattr(default, field.name))
        if flag_default is None:  # the preset's or the reward's: make_config resolves it
            assert sweep.varying_defaults(field.name) is not None, field.name
        elif isinstance(flag_default, str):  # a choice (the integrator)
            assert flag_default == getattr(default, field.name), field.name
        else:
            np.testing.assert_allclose(
                np.asarray(flag_default, np.float64).reshape(want.shape), want, rtol=1e-6, err_msg=field.name
            )


def test_help_states_the_envconfig_defaults():
    text = _help(qrdqn.main)
    for flag, shown in [
        (
            "--w-track",
            "(default: --reward ours 0.95; --reward paper 0.95; --reward altitude 0.95; --reward task 0)",
        ),
        (
            "--navigate-z",
            "(default: --reward ours 0.1; --reward paper 0.1; --reward altitude 1; --reward task 0.1)",
        ),
        ("--success-radius-m", "(default: 10.0)"),
        (
            "--w-progress",
            "(default: --reward ours 0.5; --reward paper 0; --reward altitude 0.5; --reward task 0)",
        ),
        (
            "--w-time-to-go",
            "(default: --reward ours 0; --reward paper 0; --reward altitude 0; --reward task 0.1)",
        ),
        ("--buoyancy-range", "(default: --preset paper 1 1; --preset full 0.8 1.05)"),
    ]:
        start = text.index(flag)
        assert shown in text[start : start + 400], (flag, text[start : start + 400])


def test_reward_paper_is_the_papers_reward_and_one_switch_away():
    (ours,) = sweep.env_configs(tyro.cli(qrdqn.Args, args=["--reward", "ours"]).env)
    (paper,) = sweep.env_configs(tyro.cli(qrdqn.Args, args=["--reward", "paper"]).env)
    assert float(paper.w_progress) == 0.0 and float(paper.crash_penalty) == 0.0
    assert sorted(_fields_equal(ours, paper)) == sorted(
        k for k, v in REWARDS["paper"].items() if v != getattr(EnvConfig(), k)
    )
    (both,) = sweep.env_configs(tyro.cli(qrdqn.Args, args=["--reward", "paper", "--w-progress", "0.2"]).env)
    assert float(both.w_progress) == pytest.approx(0.2)  # a flag given on the command line wins
    assert _fields_equal(make_config(reward="paper", obs_noise_std=0.02), paper) == []


def test_old_flag_spellings_still_work():
    old = tyro.cli(
        qrdqn.Args,
        args=["--eps", "5", "--obs-noise", "0.1", "--trim-mass-range", "-0.1", "0.1", "--preset", "full"],
    )
    new = tyro.cli(
        qrdqn.Args,
        args="--success-radius-m 5 --obs-noise-std 0.1 --trim-mass-range-kg -0.1 0.1 --preset full".split(),
    )
    assert old == new
    (config,) = sweep.env_configs(old.env)
    assert float(config.success_radius_m) == 5.0
    np.testing.assert_allclose(np.asarray(config.trim_mass_range_kg), [-0.1, 0.1])
    np.testing.assert_allclose(np.asarray(config.buoyancy_range), [0.8, 1.05])  # the full preset's


def test_a_saved_config_with_old_names_loads():
    args = qrdqn.make_args(eps=[5.0, 20.0], obs_noise=[0.1], spawn_altitude_range=[50.0, 60.0], num_envs=16)
    assert args.env.success_radius_m == (5.0, 20.0) and args.env.obs_noise_std == (0.1,)
    assert args.env.spawn_altitude_range_m == (50.0, 60.0) and args.num_envs == 16


def test_any_reward_field_sweeps_by_its_own_name():
    args = tyro.cli(qrdqn.Args, args=["--hover-l", "0.5", "0.7", "--action-weight", "1", "2"])
    grid = sweep.sweep_grid(args.env)
    assert [(p["hover_l"], p["action_weight"]) for p in grid] == [
        (0.5, 1.0),
        (0.5, 2.0),
        (0.7, 1.0),
        (0.7, 2.0),
    ]
    configs = sweep.env_configs(args.env)
    assert [float(c.action_weight) for c in configs] == [1.0, 2.0, 1.0, 2.0]


def test_the_flags_defaults_are_the_configs_without_building_one():
    """train.common.sweep reads the defaults from the declarations (so that importing a trainer starts no
    JAX backend); they are what make_config builds, for every preset and reward."""
    for preset in PRESETS:
        for reward in REWARDS:
            config = make_config(preset, reward=reward)
            for field in dataclasses.fields(EnvConfig):
                assert sweep.declared_default(field.name, preset, reward) == sweep._value(config, field.name)


def test_importing_the_trainers_and_tools_starts_no_jax_backend():
    """`--devices N` on a CPU makes N host devices only if nothing ran on JAX before the flags are read."""
    code = (
        "import train.qrdqn.trainer, train.ppo.trainer, train.common.export;"
        "import eval.score.tasks, eval.score.success, eval.score.robustness;"
        "from jax._src import xla_bridge; assert not xla_bridge._backends, 'a backend started at import'"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
