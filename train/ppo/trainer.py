"""PPO (brax's `ppo.train`) on the continuous-action blimp task, thousands of envs on device.

    python -m train.ppo --num-envs 1024 --total-steps 20000000     # paper preset, continuous actions (the
    defaults)
    python -m train.ppo --preset full --w-progress 0                # our preset; the paper's reward
    python -m train.ppo --help                                      # every flag, documented

The env is `BlimpEnv(make_config(preset, continuous=True, ...))`: the action is a rate per
channel in [-1, 1]^k (thrust, nose up, nose left, and the servo on "full"), applied on every
tick of the 0.5 s step like the discrete actions' increments. The policy is brax's tanh-squashed
Gaussian MLP; the exported, deterministic action is tanh of its mean.

Evaluations are ours, not brax's evaluator (`run_evals=False`): in `policy_params_fn`, which brax
calls at step 0 and after every training epoch, the deterministic policy flies
`train.common.evaluate.evaluate_policy` (fresh random-target episodes, noise on, no auto-reset), the
evaluation of the QR-DQN trainer's results.json, so the two trainers' numbers compare directly.

A run writes `checkpoints/runs/NAME/`: config.json, metrics.csv (one row per evaluation: env
steps, wall time, training env steps/s, success rate, return, crash rate and mean |altitude
error| over `--curve-episodes` episodes, the PPO losses), policy.npz (at every evaluation, so an
interrupted run keeps its latest policy), brax-checkpoints/ (brax's own checkpoint of the
networks and the observation normaliser at every evaluation), results.json (`--eval-episodes`
episodes of the final policy, with the success rate per band of target altitude; wall time) and
learning_curve.png.

The command line follows train.qrdqn's: `--name`, `--runs-dir` and `--overwrite` for the run
directory; `--devices N` (0, the default: every device JAX sees, which on a CPU is one; N > 1 on a
CPU makes N XLA host devices), over which brax `pmap`s the envs and the gradient; `--resume RUN_DIR`
continues a run from its last evaluation, and may extend it (`--total-steps`) or change
`--eval-episodes`. brax restores the networks and the normaliser but not the optimiser's moments or
the envs' states, so a resumed PPO run continues the same policy but is not bit-identical to one
that was never interrupted (train.qrdqn's resume is).

Usage, logged metrics and the defaults: docs/training.md ("PPO").
"""

from __future__ import annotations

import dataclasses
import sys
import time
import traceback
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

import blimpjax.envs.blimp
from blimpjax.envs.config import EnvConfig
from blimpjax.onboard.loop import actuation_record
from train.common import checkpoints, launch, logs, rundir, sweep
from train.common.evaluate import evaluate_policy, print_bands, print_first_reached, result_row
from train.common.launch import UsageError, check_flags, parse, run_cli
from train.common.plots import plot_learning_curve
from train.common.policy_file import export_ppo_policy
from train.common.resume import resumed_config
from train.ppo import brax_env as ppo_brax

# PPO keeps the reward `ours`: at its discount 0.97 (a 33 s horizon in a 200 s episode) the task reward's
# returns barely tell controllers apart (docs/training.md, "PPO on the task reward"); with --reward task the
# time-to-go shaping defaults to that discount, as its policy invariance needs.
EnvFlag = sweep.env_flags(sweep=False, trainer_defaults={"shaping_gamma": 0.97}, reward="ours")


@dataclasses.dataclass
class Args:
    """Train a PPO agent (brax) for the blimp navigation task with continuous actions."""

    # --- run ---
    num_envs: int = 1024
    """Blimps simulated in parallel (split over the devices)."""
    total_steps: int = 20_000_000
    """Environment steps (all envs together); rounded up to whole PPO iterations per evaluation."""
    seed: int = 0
    """Seed of the networks, the envs and the evaluations."""
    name: str | None = None
    """Run directory name, one folder under --runs-dir (default: generated from the time); an existing one is
    refused."""
    runs_dir: Annotated[Path, tyro.conf.arg(aliases=("--out-dir",))] = rundir.RUNS_DIR
    """Where run directories go."""
    overwrite: bool = False
    """Replace an existing run of the same --name (it is deleted first)."""
    num_evals: int = 20
    """Evaluations over the run, the first at step 0: one progress line, metrics.csv row and policy.npz
    each."""
    curve_episodes: int = 256
    """Fresh random-target episodes per evaluation during training (the same ones each time; deterministic
    policy, noise on)."""
    eval_episodes: int = 1000
    """Fresh random-target episodes for the final evaluation, as train.qrdqn's (0: none; if =
    --curve-episodes, the last one)."""
    resume: Path | None = None
    """Continue the run in this directory from its last evaluation, with its saved config; --total-steps
    and --eval-episodes may be given to extend or change it."""
    placement: Annotated[launch.Placement, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=launch.Placement
    )

    # --- environment and reward: every numeric EnvConfig field, one value each ---
    env: Annotated[EnvFlag, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=EnvFlag)

    # --- PPO (brax ppo.train) ---
    learning_rate: float = 3e-4
    """Adam step size."""
    entropy_cost: float = 1e-2
    """Weight of the entropy bonus."""
    discounting: float = 0.97
    """Discount per 0.5 s step (horizon ~33 steps = 16 s)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clipping_epsilon: float = 0.2
    """PPO ratio clip."""
    unroll_length: int = 10
    """Env steps per rollout segment (5 s)."""
    batch_size: int = 128
    """Segments per minibatch."""
    num_minibatches: int = 8
    """Minibatches per PPO iteration; batch_size x num_minibatches segments must be a multiple of num_envs."""
    num_updates_per_batch: int = 4
    """Passes over an iteration's data."""
    reward_scaling: float = 1.0
    """Multiplier on the reward inside the loss."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip."""
    normalize_observations: bool = True
    """Running mean/std normaliser on the observations (exported with the policy)."""
    policy_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy MLP."""
    value_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the value MLP."""
    activation: Literal["swish", "relu", "tanh"] = "swish"
    """Activation of both MLPs."""

    __getattr__ = rundir.flat_getattr  # args.preset reads args.env.preset


def make_args(**flags: Any) -> Args:
    """Args from flat flag values (as config.json stores them; earlier spellings accepted)."""
    return rundir.from_flat(Args, sweep.from_saved(flags, EnvFlag) | flags)


def check_args(args: Args) -> None:
    positive = ["num_envs", "total_steps", "num_evals", "curve_episodes", "unroll_length", "batch_size"]
    positive += ["num_minibatches", "num_updates_per_batch"]
    check_flags(args, positive, lambda v: v >= 1, ">= 1")
    check_flags(args, ["devices"], lambda v: v >= 0, ">= 0 (0: all)")
    check_flags(args, ["eval_episodes", "entropy_cost"], lambda v: v >= 0, ">= 0")
    if (args.batch_size * args.num_minibatches) % args.num_envs:
        raise UsageError(
            f"--batch-size x --num-minibatches ({args.batch_size} x {args.num_minibatches} = "
            f"{args.batch_size * args.num_minibatches} segments) must be a multiple of --num-envs "
            f"{args.num_envs}"
        )
    check_flags(args, ("discounting", "gae_lambda"), lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    check_flags(
        args,
        ("learning_rate", "clipping_epsilon", "reward_scaling", "max_grad_norm"),
        lambda v: v > 0.0,
        "> 0",
    )
    for name in ("policy_hidden", "value_hidden"):
        if not getattr(args, name) or min(getattr(args, name)) < 1:
            raise UsageError(
                f"--{name.replace('_', '-')} needs one or more widths >= 1, got {list(getattr(args, name))}"
            )
    # EnvConfig validates every weight, noise and radius
    sweep.check_shaping_gamma([env_config(args)], args.discounting, "--discounting")


def env_config(args: Args) -> EnvConfig:
    """The continuous-action EnvConfig of the run (an out-of-range value is a UsageError naming the flag)."""
    return sweep.env_config(args.env, continuous=True)


def reward_config(args: Args) -> dict[str, float]:
    return sweep.point_values(env_config(args))


def iteration_steps(args: Args) -> int:
    """Env steps of one PPO iteration (one rollout of batch_size x num_minibatches segments)."""
    return args.batch_size * args.num_minibatches * args.unroll_length


# ----------------------------------------------------------------------------------------------
# The env, as brax's trainer sees it
# ----------------------------------------------------------------------------------------------


def train_kwargs(args: Args) -> dict:
    """Everything `brax.training.agents.ppo.train` gets besides the envs and the callbacks."""
    return dict(
        num_timesteps=args.total_steps,
        wrap_env=True,
        wrap_env_fn=ppo_brax.batch_wrapper_class(),
        num_envs=args.num_envs,
        episode_length=env_config(args).episode_steps,
        learning_rate=args.learning_rate,
        entropy_cost=args.entropy_cost,
        discounting=args.discounting,
        gae_lambda=args.gae_lambda,
        clipping_epsilon=args.clipping_epsilon,
        unroll_length=args.unroll_length,
        batch_size=args.batch_size,
        num_minibatches=args.num_minibatches,
        num_updates_per_batch=args.num_updates_per_batch,
        reward_scaling=args.reward_scaling,
        max_grad_norm=args.max_grad_norm,
        normalize_observations=args.normalize_observations,
        network_factory=ppo_brax.network_factory(args),
        seed=args.seed,
        num_evals=args.num_evals,
        # Evaluations are ours (train.common.evaluate.evaluate_policy in policy_params_fn); brax still
        # builds an evaluator, so give it a single env to reset.
        run_evals=False,
        num_eval_envs=1,
    )


# ----------------------------------------------------------------------------------------------
# The run: progress, CSV log, export, final evaluation
# ----------------------------------------------------------------------------------------------

# metrics.csv of a PPO run: one row per evaluation; brax's training losses under our names.
LOSS_COLUMNS = {
    "policy_loss": "policy_loss",
    "value_loss": "v_loss",
    "entropy_loss": "entropy_loss",
    "kl": "kl_mean",
}
CSV_HEADER = ",".join(
    ("member", "seed", "evaluation", "env_steps", "wall_s", "steps_per_s")
    + ("success_rate", "return_mean", "crash_rate", "altitude_error_m", *LOSS_COLUMNS)
)


# The flags that may change on --resume, as in train.qrdqn (there: also --checkpoint-every).
CHANGEABLE_ON_RESUME = ("total_steps", "eval_episodes")
CHECKPOINTS = "brax-checkpoints"  # brax's own checkpoints of the networks, one per evaluation


def run(args: Args, devices: list) -> Path:
    """Train (or, with --resume, continue) one PPO agent on `devices`, evaluate and export; returns the
    run directory."""
    import jax
    import numpy as np
    from brax.training import checkpoint
    from brax.training.agents.ppo import train as ppo

    resume = args.resume
    if resume is None:
        run_dir = rundir.run_directory(args.name, "ppo", args.runs_dir, args.overwrite)
        interval = evaluation_interval(args.num_evals, args.total_steps, iteration_steps(args))
    else:  # a resumed run keeps its evaluations' interval, also when --total-steps extends it
        run_dir = resume.resolve()
        interval = rundir.read_config(run_dir)["evaluation_interval_steps"]
    saved = {"algorithm": "ppo", **rundir.flat_fields(args, skip=rundir.NOT_SAVED)}
    rundir.write_json(run_dir / "config.json", saved | {"evaluation_interval_steps": interval})
    policy_path = run_dir / "policy.npz"
    done_steps, done_evals, restored = 0, 0, None
    if resume is not None:
        done_evals, restored = last_checkpoint(run_dir / CHECKPOINTS)
        done_steps = done_evals * interval
        if restored is None:
            print(f"no intact checkpoint in {run_dir}: from the start", flush=True)
    resumed = restored is not None
    remaining = -(-(args.total_steps - done_steps) // interval) if args.total_steps > done_steps else 0
    planned = done_steps + remaining * interval
    log = logs.MetricsLog(run_dir / "metrics.csv", CSV_HEADER, chunk_column=2, resume_from=done_evals)
    board = logs.Board(run_dir, purge_step=done_steps + 1 if resumed else None)

    print(
        f"training PPO on {args.num_envs} envs ({len(devices)} device(s), {args.preset} preset, "
        f"continuous actions) for {planned:,} env steps ({iteration_steps(args):,} per iteration) -> "
        f"{run_dir}" + (f", resumed at {done_steps:,}" if resumed else ""),
        flush=True,
    )
    t0 = time.perf_counter()
    evaluate = make_evaluate(args)
    # the same episodes at every evaluation, as train.qrdqn's final one
    eval_key = jax.random.PRNGKey(10_000 + args.seed)
    # the evaluation of the policy brax handed to `evaluate_and_save` last
    latest: dict = {"evaluation": done_evals, "step": done_steps}
    network_config = checkpoint.network_config(
        observation_size=blimpjax.envs.blimp.OBS_SIZE,
        action_size=env_config(args).num_actions,
        normalize_observations=args.normalize_observations,
        network_factory=ppo_brax.network_factory(args),
    )

    def export(params) -> None:
        settings = (args.preset, args.activation, args.normalize_observations, reward_config(args))
        export_ppo_policy(policy_path, params, *settings, actuation_record(env_config(args)))

    def write_row(step: int, training: dict) -> None:
        e, t = latest["metrics"], {k: float(np.mean(v)) for k, v in training.items()}
        wall = time.perf_counter() - t0
        sps = t.get("training/sps", float("nan"))
        losses = [t.get(f"training/{k}", float("nan")) for k in LOSS_COLUMNS.values()]
        row = [0, args.seed, latest["evaluation"], step, f"{wall:.1f}", f"{sps:.0f}"]
        row += [f"{e['success_rate']:.4f}", f"{e['return_mean']:.3f}", f"{e['crash_rate']:.4f}"]
        row += [f"{e['altitude_error_m']:.2f}"] + [f"{x:.5f}" for x in losses]
        log.write([row])
        scalars = {k: e[k] for k in ("success_rate", "return_mean", "crash_rate", "altitude_error_m")}
        board.scalars(0, step, scalars | dict(zip(LOSS_COLUMNS, losses, strict=True)))
        print(
            f"[{step / planned:6.1%}] {step:>12,} steps  {sps:>9,.0f} steps/s  "
            f"success {e['success_rate']:.2f}  return {e['return_mean']:8.2f}  "
            f"crashes {e['crash_rate']:.2f}  v_loss {losses[1]:.4f}  {wall:6.0f} s",
            flush=True,
        )

    def diverged(step: int, what: str) -> launch.RunError:
        """The run stops: one line naming the last finite state; no policy.npz is left to be mistaken for
        a result."""
        policy_path.unlink(missing_ok=True)
        last = f"evaluation {latest['evaluation']} (step {latest['step']:,})"
        return launch.RunError(
            f"training diverged at step {step:,}: {what}; the last finite state is {last} in "
            f"{run_dir / CHECKPOINTS} (--resume {run_dir} with a smaller --learning-rate); no policy.npz"
        )

    def evaluate_and_save(step: int, make_policy, params) -> None:
        """brax's policy_params_fn: at step 0 and after every training epoch, before progress_fn."""
        if resumed and step == 0:  # the restored policy: evaluated and logged before
            return
        step += done_steps
        params = ppo_brax.host_params(params)
        if not all(
            np.all(np.isfinite(x)) for x in jax.tree.leaves(params) if np.issubdtype(x.dtype, np.floating)
        ):
            raise diverged(step, "non-finite network parameters")
        export(params)
        metrics = jax.tree.map(np.asarray, evaluate(params, eval_key, args.curve_episodes))
        evaluation = latest["evaluation"] + (step > latest["step"])
        latest.update(step=step, params=params, metrics=metrics, evaluation=evaluation)
        checkpoint.save(run_dir / CHECKPOINTS, evaluation, params, network_config)
        if step == 0:  # brax calls progress_fn only after training epochs
            write_row(0, {})

    def progress(step: int, training: dict) -> None:
        losses = {k: float(np.mean(v)) for k, v in training.items() if k.endswith("_loss")}
        if not all(np.isfinite(v) for v in losses.values()):
            raise diverged(step + done_steps, f"non-finite loss ({', '.join(sorted(losses))})")
        write_row(step + done_steps, training)

    if remaining > 0:
        local_devices = len(devices) // jax.process_count()
        kwargs = train_kwargs(args) | {
            "num_timesteps": remaining * interval,
            # our evaluations, not --num-evals: a run shorter than --num-evals - 1 iterations has fewer,
            # and brax would otherwise run --num-evals - 1 epochs of at least one iteration each
            "num_evals": remaining + 1,
            "max_devices_per_host": local_devices,
        }
        if resumed:
            # brax restores the networks and the normaliser, and draws its envs and keys afresh
            kwargs |= {"restore_params": restored, "seed": args.seed + done_evals}
        with ppo_brax.brax_jax_compat():
            try:
                _, params, _ = ppo.train(
                    environment=ppo_brax.make_env(env_config(args)),
                    progress_fn=progress,
                    policy_params_fn=evaluate_and_save,
                    **kwargs,
                )
            except AssertionError as error:
                # brax asserts its state replicated over devices, which NaN (not equal to itself) fails
                # before our callbacks see it
                if "replicated" not in "".join(traceback.format_exception(error)):
                    raise
                raise diverged(latest["step"] + interval, "non-finite training state") from None
        params = ppo_brax.host_params(params)
    else:
        params = ppo_brax.host_params(restored)
    train_wall = time.perf_counter() - t0
    export(params)

    row = {"member": 0, "config": reward_config(args), "seed": args.seed, "env_steps": planned}
    row["train_wall_s"] = round(train_wall, 1)  # compilation and the evaluations included
    row["env_steps_per_s"] = round((planned - done_steps) / train_wall)
    if args.eval_episodes:
        if (
            args.eval_episodes == args.curve_episodes
            and latest.get("step") == planned
            and "metrics" in latest
        ):
            # the same policy on the same episodes: the last evaluation is the final one
            metrics = latest["metrics"]
        else:
            metrics = jax.tree.map(np.asarray, evaluate(params, eval_key, args.eval_episodes))
        row |= final_metrics(metrics, args.eval_episodes)
    row["greedy_success_first"] = logs.first_reached(logs.read_rows(run_dir), "success_rate")
    results = {"algorithm": "ppo", "wall_s": time.perf_counter() - t0, "members": [row]}
    rundir.write_json(run_dir / "results.json", results)
    board.close()
    logs.write_hparams(run_dir, [row])
    print_results(row)
    print(f"policy: {policy_path}")
    print(f"learning curve: {plot_learning_curve(run_dir)}")
    return run_dir


def last_checkpoint(directory: Path) -> tuple[int, Any]:
    """(evaluation, params) of the newest of a run's brax checkpoints that loads; (0, None) when there
    is none (the run starts again from the beginning). A damaged one is moved aside to
    `brax-checkpoints-damaged/` with a one-line note (train.common.checkpoints.set_aside)."""
    from brax.training import checkpoint

    steps = sorted((int(p.name) for p in directory.glob("[0-9]*") if p.name.isdigit()), reverse=True)
    for evaluation in steps:
        path = directory / f"{evaluation:012d}"
        try:
            return evaluation, checkpoint.load(path)
        except Exception as error:  # noqa: BLE001  (any unreadable checkpoint is damage)
            damaged_dir = directory.parent / f"{CHECKPOINTS}-damaged"
            checkpoints.set_aside(path, damaged_dir, evaluation, error, lambda line: print(line, flush=True))
    return 0, None


def planned_steps(args: Args) -> int:
    """The env steps brax's ppo.train runs: whole iterations, the same number between evaluations."""
    return evaluation_interval(args.num_evals, args.total_steps, iteration_steps(args)) * max(
        args.num_evals - 1, 1
    )


def evaluation_interval(num_evals: int, total_steps: int, iteration: int) -> int:
    """The env steps between two evaluations: whole iterations, `total_steps` rounded up."""
    per_eval = max(num_evals - 1, 1)
    return -(-total_steps // (per_eval * iteration)) * iteration


def make_evaluate(args: Args):
    """`evaluate(params, key, episodes)`: `train.common.evaluate.evaluate_policy` of the deterministic policy.

    Noise on, fresh random-target episodes, no auto-reset: the evaluation of train.qrdqn's
    results.json. Compiled once per number of episodes; `params` is an argument, not a constant.
    """
    import functools

    import jax

    config = env_config(args)
    make_policy = ppo_brax.make_inference(args, config.num_actions)
    compiled: dict = {}

    def one(params, key, episodes):
        return evaluate_policy(ppo_brax.deterministic_act(make_policy, params), config, key, episodes)

    def evaluate(params, key, episodes: int):
        if episodes not in compiled:
            compiled[episodes] = jax.jit(functools.partial(one, episodes=episodes))
        return compiled[episodes](params, key)

    return evaluate


def final_metrics(metrics: dict, episodes: int) -> dict:
    return {"episodes": episodes, **result_row(metrics)}


def print_results(row: dict) -> None:
    if "success_rate" not in row:
        return
    print(
        f"final policy on {row['episodes']} fresh episodes: success {row['success_rate']:.3f}  "
        f"return {row['return_mean']:.2f}  "
        f"|alt err| {row['altitude_error_m']:.1f} m  crashes {row['crash_rate']:.3f}"
    )
    print_bands(None, row)
    print_first_reached(None, row.get("greedy_success_first"), "wall time, evaluations included")


def main(argv: list[str] | None = None) -> int:
    def body() -> None:
        argv_ = sys.argv[1:] if argv is None else argv
        args = parse(Args, argv_)
        if args.resume is not None:
            resumed = resumed_config(
                args.resume, argv_, args, CHANGEABLE_ON_RESUME, sweep.ALIASES, make_args, {"algorithm": "ppo"}
            )
            args = dataclasses.replace(resumed, resume=args.resume, placement=args.placement)
        launch.start(args.placement)  # before anything touches a device
        check_args(args)
        run(args, launch.select_devices(args.placement.devices, {"num-envs": args.num_envs}))

    return run_cli(body)


if __name__ == "__main__":
    sys.exit(main())
