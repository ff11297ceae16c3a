"""PPO (brax's `ppo.train`) on the continuous-action blimp task, thousands of envs on device.

    python -m train.ppo --num-envs 1024 --total-steps 20000000     # paper preset, continuous actions (the
    defaults)
    python -m train.ppo --preset full --w-progress 0                # our preset; the paper's reward
    python -m train.ppo --help                                      # every flag, documented

The env is `BlimpEnv(make_config(preset, continuous=True, ...))`: the action is a rate per
channel in [-1, 1]^k (thrust, nose up, nose left, and the servo on "full"), applied on every
tick of the 0.5 s step like the discrete actions' increments. The policy is brax's tanh-squashed
Gaussian MLP; the exported, deterministic action is tanh of its mean.

How the env meets brax's trainer, and why not through brax's default wrappers.
`ppo.train(wrap_env=True)` wraps with `envs.training.wrap`: VmapWrapper, EpisodeWrapper,
AutoResetWrapper. Two of them clash with what `BlimpEnv` already does:

- `EpisodeWrapper` counts `info["steps"]` itself and rewrites `info["truncation"]`. `BlimpEnv.step`
  already adds 1 to `info["steps"]`, so the count would advance by 2 per step and episodes would
  be cut at 200 steps instead of 400; its float `steps` would also replace the env's int32 one.
- `AutoResetWrapper` resets a finished env to the start state cached at the first reset: every
  env would fly the same target in the same conditions forever, which undoes the random targets
  and the domain randomisation. `BlimpEnv`'s own auto-reset samples a fresh episode.

So `wrap_env_fn=BlimpBatch`: a vmap over the auto-resetting `BlimpEnv` and nothing else. Step
counting, truncation and auto-reset stay the env's; the first reset staggers the episode clocks
so that episodes do not all end in lockstep. `BlimpBatch` adds only the info keys brax's rollout
reads (`episode_done`, `episode_metrics`). What brax's PPO needs from an env is exactly what
`BlimpEnv` gives: `done = 1, truncation = 0` at a crash (termination: no bootstrap) and
`done = 1, truncation = 1` at the time limit. brax's GAE masks the truncated transition out
(its `next_observation` is already the reset one) and bootstraps the step before it from the
value of the last real observation, so `info["final_obs"]` is not needed. `episode_length` is
`config.episode_steps`.

Evaluations are ours, not brax's evaluator (`run_evals=False`): in `policy_params_fn`, which brax
calls at step 0 and after every training epoch, the deterministic policy flies
`train.evaluate.evaluate_policy` (fresh random-target episodes, noise on, no auto-reset), the
evaluation of the QR-DQN trainer's results.json, so the two trainers' numbers compare directly.

A run writes `checkpoints/runs/NAME/`: config.json, metrics.csv (one row per evaluation: env
steps, wall time, training env steps/s, success rate, return, crash rate and mean |altitude
error| over `--curve-episodes` episodes, the PPO losses), policy.npz (at every evaluation, so an
interrupted run keeps its latest policy; there is no resume), results.json (`--eval-episodes`
episodes of the final policy, with the success rate per band of target altitude; wall time) and
learning_curve.png. On a CPU, `--devices 0` (default) makes one XLA host device per core before
JAX starts, and brax `pmap`s the envs and the gradient over them.

Defaults, and why: the short runs that chose them, and where they get, are in
docs/training-notes.md ("PPO").
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from blimpjax.config import EnvConfig
from blimpjax.policy import export_ppo_policy
from train import logs, rundir, sweep
from train.evaluate import evaluate_policy, print_bands, result_row
from train.launch import UsageError, check_flags, force_host_devices, parse, run_cli
from train.plots import plot_learning_curve

EnvFlag = sweep.env_flags(sweep=False)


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
    devices: int = 0
    """XLA host devices on a CPU backend (0: one per core). Must be set before JAX starts; ignored
    otherwise."""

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
    if args.devices < 0:
        raise UsageError(f"--devices must be >= 0, got {args.devices}")
    if args.eval_episodes < 0:
        raise UsageError(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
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
    if args.entropy_cost < 0.0:
        raise UsageError(f"--entropy-cost must be >= 0, got {args.entropy_cost}")
    for name in ("policy_hidden", "value_hidden"):
        if not getattr(args, name) or min(getattr(args, name)) < 1:
            raise UsageError(
                f"--{name.replace('_', '-')} needs one or more widths >= 1, got {list(getattr(args, name))}"
            )
    env_config(args)  # EnvConfig validates every weight, noise and radius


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


def _batch_wrapper_class():
    from brax.envs.base import Wrapper

    class BlimpBatch(Wrapper):
        """A batch of `BlimpEnv`s for brax's trainers: vmap, plus the info keys brax's rollout reads.

        Steps, truncation and auto-reset are the wrapped env's own (see the module docstring).
        With auto-reset (training), the first reset staggers the episode clocks uniformly over
        the episode length.
        """

        def __init__(self, env, episode_length=None, action_repeat=1, randomization_fn=None):
            if action_repeat != 1 or randomization_fn is not None:
                raise ValueError("BlimpBatch supports neither action_repeat nor a brax randomization_fn")
            if episode_length is not None and episode_length != env.config.episode_steps:
                raise ValueError(
                    f"episode_length {episode_length} is not the env's episode_steps "
                    f"{env.config.episode_steps}"
                )
            super().__init__(env)

        def reset(self, rng):
            import jax
            import jax.numpy as jnp

            state = jax.vmap(self.env.reset)(rng)
            cfg = self.env.config
            if cfg.auto_reset:
                stagger = jax.random.randint(
                    jax.random.fold_in(rng[0], 1), rng.shape[:1], 0, cfg.episode_steps
                )
                state.info["steps"] = stagger.astype(state.info["steps"].dtype)
            zero = jnp.zeros(rng.shape[:1], jnp.float32)
            state.info["episode_done"] = zero
            state.info["episode_metrics"] = {"sum_reward": zero, "length": zero, "success": zero}
            return state

        def step(self, state, action):
            import jax

            # BlimpEnv's auto-reset rebuilds every info key from a fresh reset, so ours stay out of its step.
            inner = state.replace(
                info={k: v for k, v in state.info.items() if k not in ("episode_done", "episode_metrics")}
            )
            nstate = jax.vmap(self.env.step)(inner, action)
            # its episode statistics are valid where done, like brax's episode_metrics
            m = nstate.metrics
            episode = {
                "sum_reward": m["episode_return"],
                "length": m["episode_steps"],
                "success": m["episode_reached"],
            }
            return nstate.replace(
                info={**nstate.info, "episode_done": nstate.done, "episode_metrics": episode}
            )

    return BlimpBatch


def make_env(args: Args):
    """The training env: one unbatched, auto-resetting `BlimpEnv`, for `wrap_env_fn=BlimpBatch`."""
    from blimpjax.env import BlimpEnv

    return BlimpEnv(env_config(args))


def network_factory(args: Args):
    import functools

    from brax.training.agents.ppo import networks as ppo_networks
    from flax import linen

    activation = {"swish": linen.swish, "relu": linen.relu, "tanh": linen.tanh}[args.activation]
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(args.policy_hidden),
        value_hidden_layer_sizes=tuple(args.value_hidden),
        activation=activation,
    )


def train_kwargs(args: Args) -> dict:
    """Everything `brax.training.agents.ppo.train` gets besides the envs and the callbacks."""
    return dict(
        num_timesteps=args.total_steps,
        wrap_env=True,
        wrap_env_fn=_batch_wrapper_class(),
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
        network_factory=network_factory(args),
        seed=args.seed,
        num_evals=args.num_evals,
        # Evaluations are ours (train.evaluate.evaluate_policy in policy_params_fn); brax still builds an
        # evaluator, so give it a single env to reset.
        run_evals=False,
        num_eval_envs=1,
    )


def make_inference(args: Args):
    """brax's `make_policy(params, deterministic)` for this run's networks, as `ppo.train` builds it."""
    from brax.training import types
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from blimpjax.env import OBS_SIZE

    normalize = (
        running_statistics.normalize
        if args.normalize_observations
        else types.identity_observation_preprocessor
    )
    action_size = env_config(args).num_actions
    network = network_factory(args)(OBS_SIZE, action_size, preprocess_observations_fn=normalize)
    return ppo_networks.make_inference_fn(network)


@contextlib.contextmanager
def brax_jax_compat():
    """`jax.device_put_replicated` for the duration of a brax training call.

    brax 0.14.2 (the latest release) still calls it, and jax 0.10 removed it (google/brax#671).
    The replacement is the one jax's deprecation message points to: `jax.device_put` of each
    leaf stacked once per device, sharded over a 1-D mesh of those devices, which is what
    brax's `pmap`ped training epoch takes. Installed only while needed, and only if missing.
    """
    import jax

    if hasattr(jax, "device_put_replicated"):  # jax < 0.10
        yield
        return

    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(tree, devices):
        sharding = NamedSharding(Mesh(np.asarray(list(devices)), ("devices",)), PartitionSpec("devices"))
        return jax.tree.map(
            lambda x: jax.device_put(jnp.stack([jnp.asarray(x)] * len(devices)), sharding), tree
        )

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def deterministic_act(make_policy, params):
    """`act(obs) -> actions` of the deterministic policy (tanh of the mean), for evaluate_policy."""
    import jax

    policy = make_policy(params, deterministic=True)
    return lambda obs: policy(obs, jax.random.PRNGKey(0))[0]


# ----------------------------------------------------------------------------------------------
# The run: progress, CSV log, export, final evaluation
# ----------------------------------------------------------------------------------------------

CSV_HEADER = (
    "member,seed,evaluation,env_steps,wall_s,steps_per_s,success_rate,return_mean,crash_rate,altitude_error_m,"
    "policy_loss,value_loss,entropy_loss,kl\n"
)


def run(args: Args) -> Path:
    import jax
    import numpy as np
    from brax.training.agents.ppo import train as ppo

    devices = jax.local_device_count()
    if args.num_envs % devices:
        raise UsageError(
            f"--num-envs {args.num_envs} must be a multiple of the {devices} devices (see --devices)"
        )
    run_dir = rundir.run_directory(args.name, "ppo", args.runs_dir, args.overwrite)
    board = logs.Board(run_dir, 1)
    rundir.write_json(run_dir / "config.json", {"algorithm": "ppo", **rundir.flat_fields(args)})
    log = logs.MetricsLog(run_dir / "metrics.csv", CSV_HEADER)
    policy_path = run_dir / "policy.npz"

    env = make_env(args)
    planned = planned_steps(args)
    print(
        f"training PPO on {args.num_envs} envs ({devices} device(s), {args.preset} preset, "
        f"continuous actions) "
        f"for {planned:,} env steps ({iteration_steps(args):,} per iteration) -> {run_dir}",
        flush=True,
    )
    t0 = time.perf_counter()
    evaluate = make_evaluate(args)
    # the same episodes at every evaluation, as train.qrdqn's final one
    eval_key = jax.random.PRNGKey(10_000 + args.seed)
    latest: dict = {}  # the evaluation of the policy brax handed to `evaluate_and_save` last

    def write_row(step: int, training: dict) -> None:
        e, t = latest["metrics"], {k: float(np.mean(v)) for k, v in training.items()}
        wall = time.perf_counter() - t0
        sps = t.get("training/sps", float("nan"))
        losses = [
            t.get(f"training/{k}", float("nan")) for k in ("policy_loss", "v_loss", "entropy_loss", "kl_mean")
        ]
        row = [
            0,
            args.seed,
            latest["evaluation"],
            step,
            f"{wall:.1f}",
            f"{sps:.0f}",
            f"{e['success_rate']:.4f}",
        ]
        row += [f"{e['return_mean']:.3f}", f"{e['crash_rate']:.4f}", f"{e['altitude_error_m']:.2f}"]
        row += [f"{x:.5f}" for x in losses]
        log.write([row])
        scalars = {k: e[k] for k in ("success_rate", "return_mean", "crash_rate", "altitude_error_m")}
        board.scalars(
            0,
            step,
            scalars | dict(zip(("policy_loss", "value_loss", "entropy_loss", "kl"), losses, strict=True)),
        )
        print(
            f"[{step / planned:6.1%}] {step:>12,} steps  {sps:>9,.0f} steps/s  success "
            f"{e['success_rate']:.2f}  "
            f"return {e['return_mean']:8.2f}  crashes {e['crash_rate']:.2f}  v_loss {losses[1]:.4f} "
            f" {wall:6.0f} s",
            flush=True,
        )

    def evaluate_and_save(step: int, make_policy, params) -> None:
        """brax's policy_params_fn: at step 0 and after every training epoch, before progress_fn."""
        params = host_params(params)
        export_ppo_policy(
            policy_path,
            params,
            args.preset,
            args.activation,
            args.normalize_observations,
            reward_config(args),
        )
        metrics = jax.tree.map(np.asarray, evaluate(params, eval_key, args.curve_episodes))
        latest.update(step=step, params=params, metrics=metrics, evaluation=latest.get("evaluation", -1) + 1)
        if step == 0:  # brax calls progress_fn only after training epochs
            write_row(0, {})

    def progress(step: int, training: dict) -> None:
        write_row(step, training)

    with brax_jax_compat():
        _, params, _ = ppo.train(
            environment=env, progress_fn=progress, policy_params_fn=evaluate_and_save, **train_kwargs(args)
        )
    train_wall = time.perf_counter() - t0
    params = host_params(params)
    export_ppo_policy(
        policy_path, params, args.preset, args.activation, args.normalize_observations, reward_config(args)
    )

    row = {"member": 0, "config": reward_config(args), "seed": args.seed, "env_steps": planned}
    row["train_wall_s"] = round(train_wall, 1)  # compilation and the evaluations included
    row["env_steps_per_s"] = round(planned / train_wall)
    if args.eval_episodes:
        if args.eval_episodes == args.curve_episodes and latest.get("step") == planned:
            # the same policy on the same episodes: the last evaluation is the final one
            metrics = latest["metrics"]
        else:
            metrics = jax.tree.map(np.asarray, evaluate(params, eval_key, args.eval_episodes))
        row |= final_metrics(metrics, args.eval_episodes)
    results = {"algorithm": "ppo", "wall_s": time.perf_counter() - t0, "members": [row]}
    rundir.write_json(run_dir / "results.json", results)
    board.close()
    logs.write_hparams(run_dir, [row])
    print_results(row)
    print(f"policy: {policy_path}")
    print(f"learning curve: {plot_learning_curve(run_dir)}")
    return run_dir


def planned_steps(args: Args) -> int:
    """The env steps brax's ppo.train runs: whole iterations, the same number between evaluations."""
    per_eval, chunk = max(args.num_evals - 1, 1), iteration_steps(args)
    return per_eval * -(-args.total_steps // (per_eval * chunk)) * chunk


def host_params(params):
    """brax's (normalizer, policy, value) as plain single-device float32 arrays.

    The params brax hands out before training carry weak types (a Python float `std_eps` in the
    normaliser state), those after an epoch do not; without this the evaluation would compile twice.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), params)


def make_evaluate(args: Args):
    """`evaluate(params, key, episodes)`: `train.evaluate.evaluate_policy` of the deterministic policy.

    Noise on, fresh random-target episodes, no auto-reset: the evaluation of train.qrdqn's
    results.json. Compiled once per number of episodes; `params` is an argument, not a constant.
    """
    import functools

    import jax

    make_policy, config = make_inference(args), env_config(args)
    compiled: dict = {}

    def one(params, key, episodes):
        return evaluate_policy(deterministic_act(make_policy, params), config, key, episodes)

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


def main(argv: list[str] | None = None) -> int:
    def body() -> None:
        args = parse(Args, argv)
        # one XLA host device per core by default
        force_host_devices(args.devices or os.cpu_count() or 1)
        check_args(args)
        run(args)

    return run_cli(body)


if __name__ == "__main__":
    sys.exit(main())
