"""Every bad command line of the five entry points is one `error:` line on stderr and exit status 2,
before any work starts (nothing compiles, nothing is written): parse errors, bad values, unsafe or
unwritable output paths, and resume flags that cannot change."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

import blimpjax.envs.blimp  # noqa: F401  (import-time work happens here, outside the captured calls)
from eval.bench import commits as bench_commits
from eval.bench import noise as bench_noise
from eval.bench import ratios as bench
from eval.bench import startup as bench_startup
from eval.score import robustness, success, tasks
from train.common import export, rundir
from train.ppo import trainer as ppo
from train.qrdqn import trainer as qrdqn

ROOT = Path(__file__).resolve().parents[2]
# a run directory with a config.json and no checkpoint (made by the fixture)
OLD = "checkpoints/runs/old"

CASES = [
    (qrdqn, ["--num-envs", "abc"], "Error parsing --num-envs"),
    (qrdqn, ["--bogus", "1"], "Unrecognized options: --bogus"),
    (qrdqn, ["--w-tr", "1"], "perhaps you meant --w-track"),
    (qrdqn, ["--preset", "bogus"], "invalid choice 'bogus'"),
    (qrdqn, ["--num-envs", "0"], "--num-envs must be >= 1"),
    (qrdqn, ["--gamma", "2"], "--gamma must be in [0, 1]"),
    (qrdqn, ["--learning-rate", "0"], "--learning-rate must be > 0"),
    (qrdqn, ["--total-steps", "10"], "< one chunk"),
    (qrdqn, ["--num-envs", "64", "--buffer-size", "128", "--batch-size", "256"], "(>= 64 envs, 256 samples)"),
    (qrdqn, ["--name", "../../etc"], "must be a single directory name"),
    (qrdqn, ["--name", "/abs/path"], "must be a single directory name"),
    (qrdqn, ["--name", "old"], "exists: --resume"),
    (qrdqn, ["--runs-dir", "/proc/x"], "cannot write there"),
    (qrdqn, ["--resume", "no/such/run"], "no config.json there"),
    (
        qrdqn,
        ["--resume", OLD, "--hidden", "128"],
        "--hidden cannot change on --resume (the run has 64, given 128)",
    ),
    (qrdqn, ["--resume", OLD, "--total-steps", "10"], "--total-steps on --resume extends a run"),
    (qrdqn, ["--resume", OLD, "--name", "other"], "--name cannot change on --resume"),
    (qrdqn, ["--resume", OLD, "--overwrite"], "--overwrite cannot be given with --resume"),
    (qrdqn, ["--resume", OLD, "--w-track", "0.5"], "--w-track cannot change on --resume"),
    (qrdqn, ["--w-track", "-1"], "--w-track must be in"),
    (qrdqn, ["--crash-penalty", "-5"], "--crash-penalty must be in"),
    (qrdqn, ["--buoyancy-range", "1.1", "0.9"], "must be [low, high]"),
    (qrdqn, ["--devices", "-1"], "--devices must be >= 0"),
    (qrdqn, ["--explore-repeat", "0"], "--explore-repeat must be >= 1"),
    (qrdqn, ["--teacher-share", "2"], "--teacher-share must be in [0, 1]"),
    (
        qrdqn,
        ["--teacher-share", "0.3", "--preset", "full"],
        "--teacher-share (the PID in the paper's 7 actions) needs",
    ),
    (qrdqn, ["--teacher-share", "1"], "and a share < 1"),
    (qrdqn, ["--teacher-margin", "-1"], "--teacher-margin must be >= 0"),
    (qrdqn, ["--teacher-decay", "2"], "--teacher-decay must be in [0, 1]"),
    (qrdqn, ["--teacher-radius-m", "0.5"], "--teacher-radius-m must be in [1, 100] m"),
    (qrdqn, ["--planner-envs", "3000"], "--planner-envs 3000: the planner flies some of the teacher's envs"),
    (qrdqn, ["--planner-envs", "8", "--demo-planner-every", "0"], "--demo-planner-every must be an integer"),
    (qrdqn, ["--residual", "lqr"], "'--residual'. Expected one of ('none', 'pid')"),
    (qrdqn, ["--correction-limit", "3"], "--correction-limit must be in"),
    (ppo, ["--residual", "lqr"], "invalid choice 'lqr' for argument '--residual'"),
    (ppo, ["--num-envs", "abc"], "Error parsing --num-envs"),
    (ppo, ["--out-dir", "/proc/x"], "cannot write there"),
    (ppo, ["--runs-dir", "/proc/x"], "cannot write there"),
    (ppo, ["--name", "../x"], "must be a single directory name"),
    (ppo, ["--name", "old"], "exists: --resume"),
    (ppo, ["--resume", "no/such/run"], "no config.json there"),
    (ppo, ["--devices", "-1"], "--devices must be >= 0"),
    (ppo, ["--learning-rate", "-1"], "--learning-rate must be > 0"),
    (ppo, ["--preset", "bogus"], "invalid choice 'bogus'"),
    (export, ["no/such/run"], "is not a training run"),
    (export, [OLD], "has no checkpoint yet"),
    (export, [OLD, "--member", "5"], "--member must be in [0, 0]"),
    (export, [OLD, "--out", "/proc/x/p.npz"], "--out /proc/x/p.npz: cannot write there"),
    (export, [OLD, "--bogus"], "Unrecognized options: --bogus"),
    (tasks, ["--task", "bogus"], "invalid choice 'bogus' for argument '--task'"),
    (tasks, ["--controller", "no/such.npz"], "no such file"),
    (tasks, ["--json", "/proc/x/o.json"], "--json /proc/x/o.json: cannot write there"),
    (tasks, ["--plot", "/proc/x/p.png"], "--plot /proc/x/p.png: cannot write there"),
    (tasks, ["--duration", "0"], "--duration must be in"),
    (tasks, ["--buoyancy", "-1"], "buoyancy must be in"),
    (tasks, ["--controller", "planner", "--planner-every", "0"], "--planner-every must be an integer in [1,"),
    (tasks, ["--controller", "planner", "--planner-every", "50"], "--planner-every (50) must not exceed"),
    (tasks, ["--controller", "planner", "--planner-centre-s", "-1"], "--planner-centre-s must be >= 0"),
    (tasks, ["--controller", "planner", "--planner-horizon", "abc"], "Error parsing --planner-horizon"),
    (robustness, ["--out", "/proc/x"], "--out /proc/x: cannot write there"),
    (robustness, ["--time-limit", "5"], "--time-limit must be in"),
    (robustness, ["--controller", "missing.npz"], "no such file"),
    (robustness, ["--wind", "abc"], "Error parsing --wind"),
    (robustness, ["--buoyancy", "-0.5"], "buoyancy must be in"),
    (success, ["no/such.npz"], "does not exist"),
    (success, [], "give at least one policy"),
    (success, ["planner", "--planner-samples", "1"], "--planner-samples must be an integer in [2,"),
    (success, ["planner", "--planner-horizon", "0"], "--planner-horizon must be an integer in [1,"),
    (robustness, ["--controller", "planner", "--planner-samples", "0"], "--planner-samples must be"),
    (bench_commits, ["no-such-revision"], "git rev-parse --verify no-such-revision"),
    (bench, ["--residual", "lqr"], "--residual must be one of ('none', 'pid'), got 'lqr'"),
    (bench, ["--sizes", "0"], "--sizes must be positive integers"),
    (bench_startup, ["--only", "bogus"], "--only must be one of ('env_step'"),
    (bench_startup, ["--num-envs", "0"], "--num-envs and --log-every must be >= 1"),
    (bench_noise, ["--only", "bogus"], "--only must be one of ('threefry2x32'"),
    (bench_noise, ["--repeats", "0"], "--num-envs, --steps and --repeats must be >= 1"),
    (bench_commits, ["HEAD", "--rounds", "0"], "--rounds, --blimps and --devices must be >= 1"),
    (
        success,
        [str(ROOT / "checkpoints/main-qrdqn/policy.npz"), "--episodes", "0"],
        "--episodes must be >= 1",
    ),
    (
        success,
        [str(ROOT / "checkpoints/main-qrdqn/policy.npz"), "--json", "/proc/x/o.json"],
        "cannot write there",
    ),
    (success, ["pid", "--episode-steps", "0"], "EnvConfig.episode_steps must be >= 1"),
    (
        success,
        ["pid", "--target-altitude-range-m", "30", "10"],
        "target_altitude_range_m must be [low, high] with low <= high",
    ),
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-input")
    old = root / OLD
    old.mkdir(parents=True)
    (old / "config.json").write_text(
        json.dumps(rundir.flat_fields(qrdqn.make_args(), skip=rundir.NOT_SAVED), default=str)
    )
    return root


@pytest.mark.parametrize(
    "module, argv, message", CASES, ids=[f"{m.__name__}:{' '.join(a)}" for m, a, _ in CASES]
)
def test_bad_input_is_one_error_line_and_exit_2(module, argv, message, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    before = sorted(p.relative_to(workdir) for p in workdir.rglob("*"))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = module.main(argv)
    assert rc == 2, out.getvalue() + err.getvalue()
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err.getvalue()
    assert message in lines[0]
    assert "Traceback" not in out.getvalue() + err.getvalue()
    assert sorted(p.relative_to(workdir) for p in workdir.rglob("*")) == before  # nothing written


def test_at_least_30_cases_over_the_five_entry_points():
    assert len(CASES) >= 30
    assert {m for m, _, _ in CASES} >= {qrdqn, ppo, export, tasks, robustness}


def test_start_up_is_quiet():
    """No "Failed to import warp" (brax's env registry) or any other line before a command's own output."""
    code = (
        "import train.qrdqn.trainer, train.ppo.trainer, train.common.export, eval.score.tasks,"
        " eval.score.robustness, blimpjax.envs.rollout"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == "", done.stdout + done.stderr


def test_help_still_prints_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_info:
        qrdqn.main(["--help"])
    assert exit_info.value.code == 0
    assert "--num-envs" in capsys.readouterr().out
