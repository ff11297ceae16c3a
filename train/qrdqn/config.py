"""The flags of `python -m train.qrdqn`, and their checks: the algorithm (`QRDQNConfig`), the run
(`RunConfig`), the env and reward (`blimpjax.envs.config.EnvConfig`, through `train.common.sweep`) and the
devices (`train.common.launch.Placement`). Every field is a documented flag; `Args` reads them flat
(`args.num_envs`), as config.json stores them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from train.common import launch, rundir, sweep
from train.common.launch import UsageError, check_flags
from train.qrdqn import explore


@dataclasses.dataclass
class QRDQNConfig:
    """The algorithm (massively parallel defaults; the paper's single-env values in brackets)."""

    num_envs: int = 4096
    """Blimps simulated in parallel per agent; one iteration steps each of them once (0.5 s)."""
    total_steps: int = 24_000_000
    """Environment steps per agent (all envs together). The paper used 1,209,600 (7 days)."""
    log_every: int = 50
    """Iterations per compiled chunk: one progress line and one CSV row per chunk."""
    learning_rate: float = 3e-4
    """Adam step size [1e-4]."""
    adam_eps: float = 3.125e-4
    """Adam epsilon [3.9e-5]."""
    batch_size: int = 256
    """Transitions per gradient step [256]."""
    replay_ratio: float = 2.0
    """Sampled transitions per env step: gradient_steps = replay_ratio * num_envs / batch_size, rounded
    [64]."""
    gradient_steps: int | None = None
    """Gradient steps per iteration, overriding --replay-ratio."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions, per agent [1e6]."""
    learning_starts: int = 100_000
    """Env steps collected before learning starts [3e4]."""
    gamma: float = 0.995
    """Discount per 0.5 s step: a 100 s horizon, under which the teacher's descents pay (0.98 before the
    teacher) [0.999]."""
    n_step: int = 5
    """Steps summed in each return before bootstrapping [1]; an episode end stops the sum."""
    num_quantiles: int = 13
    """Quantiles per action [13]."""
    kappa: float = 1.0
    """Huber threshold of the quantile loss [1]."""
    target_update_interval: int = 4096
    """Env steps between target-network updates [500 env steps]."""
    target_tau: float = 0.05
    """Target update: target <- tau * online + (1 - tau) * target [0.95]."""
    epsilon_start: float = 1.0
    """Initial exploration rate [1.0]."""
    epsilon_end: float = 0.02
    """Final exploration rate [0.01]."""
    epsilon_fraction: float = 0.05
    """Share of total_steps over which epsilon decays linearly [0.1]."""
    explore_repeat: int = 1
    """ez-greedy: a random action is repeated for n ~ zeta(2) steps, n <= this (train/qrdqn/explore.py) [1,
    epsilon-greedy]."""
    teacher_share: float | None = None
    """Share of the envs the PID flies in the agent's actions, learnt from (default: the preset's: paper 0.5,
    full 0) [0]."""
    teacher_gains: Literal["teacher", "swift", "sphere", "hold"] = "sphere"
    """The teacher's PID gains: sphere (blimpjax.envs.pid.SPHERE_TEACHER_GAINS: 4 m/s, faster turns, a stiffer
    altitude loop, and the descent to a low target ending at the success sphere's top; docs/training.md
    "The teacher"), hold (HOLD_TEACHER_GAINS: sphere slowing down from 50 m, to stay near the target),
    swift (SWIFT_TEACHER_GAINS: sphere aiming at the target itself), teacher (TEACHER_GAINS, the main job's
    before)."""
    teacher_margin: float = 5.0
    """Weight of DQfD's margin loss: on the teacher's rows its action must win by 0.8 (0: off-policy only)
    [0]."""
    teacher_decay: float = 0.0
    """The teacher's share and margin weight fall linearly to 0 over this last share of training, so that
    the final agent flies on its own returns (0.5: over the last half; 0: the teacher stays to the end)
    [no teacher]."""
    teacher_radius_m: float | None = None
    """The margin loss teaches the teacher's actions only where the observed target is farther than this (m,
    3-D, 1-100): the PID teaches the approach and, within the radius, the agent learns to hold the target on
    its own returns; the teacher still flies its envs everywhere; the planner's envs (--planner-envs) are
    taught everywhere (default: the margin everywhere)."""
    demo_episodes: int = 0
    """Demonstrations: episodes the privileged planner flies once before training, kept beside the replay
    with the margin loss on their actions (DQfD; train/qrdqn/demos.py; 0: none) [0]."""
    demo_share: float = 0.25
    """Share of every batch drawn from the demonstrations (--demo-episodes)."""
    demo_margin: float | None = None
    """Weight of the margin loss on the demonstrations' rows (default: --teacher-margin; 0: their
    transitions train the returns only)."""
    demo_radius_m: float | None = None
    """Keep only the demonstrated decisions taken within this distance of the target (m; the planner's
    hovering, while the PID teacher teaches the approach; default: every decision)."""
    dagger_policy: tuple[Path, ...] = ()
    """DAgger: each of these policy.npz files flies --dagger-episodes training episodes before training, the
    planner labels each of their decisions, and the rows join the demonstrations (the returns on the action
    flown, the margin on the planner's; --demo-share, --demo-radius-m and --demo-margin apply). Several:
    DAgger's rounds, every round's labels kept."""
    dagger_episodes: int = 0
    """DAgger: episodes each --dagger-policy flies (0: none)."""
    demo_advisor_alpha: float = 0.0
    """ADVISOR's weight on the demonstrations (Weihs et al. 2021, arXiv 2007.12173): a small imitation
    network, trained by cross-entropy on the planner's actions from what the agent sees, scales each
    demonstrated row's margin by exp(-alpha * its cross-entropy), so that the margin fades where the
    planner's decision cannot be told from the agent's input (0: off)."""
    planner_envs: int = 0
    """The planner in the loop: the privileged planner flies the first P of the teacher's envs (the PID the
    rest), searching with the --demo-planner-* budget, its actions taught by the margin loss as the PID's are
    (train/qrdqn/planned.py; 0: none)."""
    demo_planner_samples: int = 16
    """The planner's budget, for its demonstrations and --planner-envs: sequences per search."""
    demo_planner_horizon: int = 40
    """The planner's budget: policy steps per sequence."""
    demo_planner_every: int = 2
    """The planner's budget: a search every this many policy steps."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip [0.5]."""
    hidden: int = 64
    """Width of the two hidden layers [64]."""
    obs_stack: int = 4
    """Memory: the network reads the last k observations and the k - 1 actions between them
    (blimpjax.onboard.memory), 1-32 (1: the observation alone) [1]."""
    core: Literal["mlp", "gru"] = "mlp"
    """What reads the input first: a Dense layer and a ReLU, or a GRU over the stack, oldest first
    (--obs-stack >= 2) [mlp]."""
    gru_size: int = 32
    """Units of the GRU (--core gru)."""

    def gradient_steps_per_iteration(self) -> int:
        """--gradient-steps, or --replay-ratio turned into steps (at least 1)."""
        if self.gradient_steps is not None:
            return self.gradient_steps
        return max(1, round(self.replay_ratio * self.num_envs / self.batch_size))


@dataclasses.dataclass
class RunConfig:
    """The run: seeds, its directory, checkpoints and the final evaluation."""

    seed: int = 0
    """First seed; seeds seed .. seed + num_seeds - 1 train in parallel."""
    num_seeds: int = 1
    """Independent agents per reward configuration."""
    name: str | None = None
    """Run directory name, one folder under --runs-dir (default: generated from the time); an existing one is
    refused."""
    runs_dir: Path = rundir.RUNS_DIR
    """Where run directories go."""
    overwrite: bool = False
    """Replace an existing run of the same --name (it is deleted first)."""
    resume: Path | None = None
    """Continue the run in this directory from its newest intact checkpoint, with its saved config;
    --total-steps, --eval-episodes and --checkpoint-every may be given to extend or change it."""
    checkpoint_every: int = 10
    """Chunks between orbax checkpoints of the whole training state."""
    eval_episodes: int = 1000
    """Fresh random-target episodes (noise on, greedy) to evaluate the final policy."""
    num_evals: int = 24
    """Greedy evaluations during training, evenly spaced, the last after the last chunk: the learning
    curve's solid line, metrics.csv's greedy columns and results.json's greedy_success_first (0: none)."""
    curve_episodes: int = 128
    """Fresh random-target episodes per evaluation during training (the same ones each time; greedy,
    under --eval-obs-noise)."""
    demo_cache: Path | None = None
    """Where the planner's demonstration flights are cached, shared by every run of the same episodes
    (default: --runs-dir/demos)."""
    eval_obs_noise: float = sweep.task_default("obs_noise_std")
    """Observation noise std (scaled units) of that evaluation: the task's, whatever --obs-noise trained
    with (docs/environment.md#noise-settings)."""


EnvFlags = sweep.env_flags(sweep=True, trainer_defaults=sweep.QRDQN_TRAINING_DEFAULTS)
_FLAT = tyro.conf.OmitArgPrefixes


@dataclasses.dataclass
class Args:
    """Train QR-DQN agents for the blimp navigation task. Every flag is also readable flat
    (`args.num_envs`)."""

    run: Annotated[RunConfig, _FLAT] = dataclasses.field(default_factory=RunConfig)
    algo: Annotated[QRDQNConfig, _FLAT] = dataclasses.field(default_factory=QRDQNConfig)
    env: Annotated[EnvFlags, _FLAT] = dataclasses.field(default_factory=EnvFlags)
    placement: Annotated[launch.Placement, _FLAT] = dataclasses.field(default_factory=launch.Placement)

    __getattr__ = rundir.flat_getattr


def make_args(**flags: Any) -> Args:
    """Args from flat flag values (as config.json stores them; earlier spellings accepted)."""
    return rundir.from_flat(Args, sweep.from_saved(flags, EnvFlags) | flags)


def check_args(args: Args) -> None:
    a = explore.with_teacher_share(args.algo, args.env.preset)
    positive = [
        "num_envs",
        "total_steps",
        "log_every",
        "batch_size",
        "buffer_size",
        "num_quantiles",
        "target_update_interval",
    ]
    check_flags(a, positive + ["hidden", "n_step", "explore_repeat", "gru_size"], lambda v: v >= 1, ">= 1")
    least = 2 if a.core == "gru" else 1  # a GRU reads the stack as a sequence
    check_flags(
        a,
        ["obs_stack"],
        lambda v: least <= v <= 32,
        f"in [{least}, 32]" + (" with --core gru" if least > 1 else ""),
    )
    check_flags(args.run, ["num_seeds", "checkpoint_every"], lambda v: v >= 1, ">= 1")
    check_flags(a, ["gradient_steps"], lambda v: v is None or v >= 1, ">= 1")
    if not a.replay_ratio > 0.0:
        raise UsageError(f"--replay-ratio must be > 0, got {a.replay_ratio}")
    if a.total_steps < a.num_envs * a.log_every:
        raise UsageError(
            f"--total-steps {a.total_steps} < one chunk ({a.num_envs * a.log_every} = --num-envs x "
            f"--log-every)"
        )
    if a.buffer_size < max(a.num_envs, a.batch_size):
        raise UsageError(
            f"--buffer-size must hold one iteration and one batch (>= {a.num_envs} envs, "
            f"{a.batch_size} samples)"
        )
    unit = ("gamma", "target_tau", "epsilon_start", "epsilon_end", "epsilon_fraction", "teacher_share")
    unit += ("teacher_decay",)
    check_flags(a, unit, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    check_flags(a, ("learning_rate", "adam_eps", "kappa", "max_grad_norm"), lambda v: v > 0.0, "> 0")
    if args.placement.devices < 0:
        raise UsageError(f"--devices must be >= 0 (0: all), got {args.placement.devices}")
    check_flags(a, ["learning_starts"], lambda v: v >= 0, ">= 0")
    check_flags(args.run, ["eval_episodes", "num_evals"], lambda v: v >= 0, ">= 0")
    check_flags(args.run, ["curve_episodes"], lambda v: v >= 1, ">= 1")
    check_flags(args.run, ["eval_obs_noise"], lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    explore.check_teacher(a.teacher_share, a.teacher_margin, args.env.preset, args.env.residual)
    check_flags(a, ["teacher_radius_m"], lambda v: v is None or 1.0 <= v <= 100.0, "in [1, 100] m")
    check_demos(args)
    check_planner_envs(args)
    # every swept flag has a value; EnvConfig validates every weight, radius and range
    sweep.check_shaping_gamma(sweep.env_configs(args.env), a.gamma, "--gamma")


def check_dagger_policy(path: Path, preset: str) -> None:
    """--dagger-policy: a QR-DQN policy.npz of the preset's actions."""
    from blimpjax.onboard.policy import NumpyPolicy

    try:
        policy = NumpyPolicy.load(path)
    except (OSError, ValueError) as error:
        raise UsageError(f"--dagger-policy: {error}") from None
    if policy.continuous or policy.metadata.get("preset", "paper") != preset:
        raise UsageError(f"--dagger-policy {path}: not a QR-DQN policy of the {preset!r} preset")


def check_demos(args: Args) -> None:
    """--demo-episodes: the planner flies the preset's discrete actions (any --obs-stack: the memory is
    rebuilt from the flights, train.qrdqn.demos.stacks)."""
    a = args.algo
    check_flags(a, ["demo_episodes", "dagger_episodes"], lambda v: 0 <= v <= 100_000, "in [0, 100000]")
    if (not a.dagger_policy) != (a.dagger_episodes == 0):
        raise UsageError("DAgger needs both --dagger-policy (policy.npz files) and --dagger-episodes (> 0)")
    for path in a.dagger_policy:
        check_dagger_policy(Path(path), args.env.preset)
    if not explore.has_demos(a):
        return
    check_flags(a, ["demo_share"], lambda v: 0.0 < v < 1.0, "in (0, 1) with --demo-episodes")
    check_flags(a, ["demo_margin"], lambda v: v is None or v >= 0, ">= 0")
    check_flags(a, ["demo_radius_m"], lambda v: v is None or v > 0, "> 0")
    check_flags(a, ["demo_advisor_alpha"], lambda v: 0.0 <= v <= 100.0, "in [0, 100]")
    if a.demo_advisor_alpha > 0 and explore.demo_margin(a) == 0:
        raise UsageError("--demo-advisor-alpha weighs the demonstrations' margin: it needs --demo-margin > 0")
    rows = explore.demo_rows(a)
    if not 1 <= rows < a.batch_size:
        raise UsageError(
            f"--demo-share {a.demo_share} of --batch-size {a.batch_size}: at least one row, and one left"
        )
    check_planner(args, "--demo-episodes")


def check_planner(args: Args, flag: str) -> None:
    """What every use of the planner needs: the preset's own actions, and a valid --demo-planner-* budget."""
    if args.env.residual != "none":
        raise UsageError(
            f"{flag} needs --residual none (the planner flies the preset's own actions, not "
            f"corrections on a PID's); got --residual {args.env.residual}"
        )
    try:
        explore.demo_planner(args.algo).check()
    except ValueError as error:
        raise UsageError(f"--demo-{str(error).replace('planner ', 'planner-', 1)}") from None


def check_planner_envs(args: Args) -> None:
    """--planner-envs: some of the teacher's envs, on the paper preset (that they fit one device is checked
    where the devices are known, train.qrdqn.planned.for_training)."""
    a = explore.with_teacher_share(args.algo, args.env.preset)
    check_flags(a, ["planner_envs"], lambda v: v >= 0, ">= 0")
    if a.planner_envs == 0:
        return
    teachers = round(a.teacher_share * a.num_envs)
    if a.planner_envs > teachers:
        raise UsageError(
            f"--planner-envs {a.planner_envs}: the planner flies some of the teacher's envs, and "
            f"--teacher-share {a.teacher_share} of --num-envs {a.num_envs} gives {teachers}"
        )
    check_planner(args, "--planner-envs")
