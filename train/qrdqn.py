"""QR-DQN on thousands of vectorised blimps, the whole loop on device.

    python -m train.qrdqn --num-envs 4096                      # the main job
    python -m train.qrdqn --w-track 0.5 0.95 --num-seeds 2     # a sweep: every combination, in parallel
    python -m train.qrdqn --reward paper                       # the paper's exact reward
    python -m train.qrdqn --resume checkpoints/runs/NAME       # continue an interrupted run

Read top to bottom: the algorithm's configuration (`QRDQNConfig`), `make_train(config) -> (init, update)`,
where its
state lives on a device mesh, and `main`, which parses the flags, trains every (reward configuration, seed)
pair of a
sweep as one member of a `vmap` (one compiled program, each member with its own key stream), checkpoints,
evaluates
and exports. The environment and reward flags come from `blimpjax.config.EnvConfig` (`train.sweep`); the
observation
noise trains at 0.02 and the final evaluation flies the task's 0.05 (`--eval-obs-noise`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax
import tyro
from jax.sharding import PartitionSpec as P

from blimpjax import memory
from blimpjax.env import OBS_SIZE, BlimpEnv
from train import explore, launch, loop, replay, rundir, sweep
from train.evaluate import finish_run
from train.launch import UsageError, check_flags
from train.losses import large_margin_loss, quantile_huber_loss
from train.networks import QuantileNetwork, greedy_action
from train.resume import given_flags, resumed_flags
from train.sharding import AXIS, compile_stack, on_env_axis, replicated, stack, to_host

# ----------------------------------------------------------------------------------------------
# Configuration: every field is a documented CLI flag.
# ----------------------------------------------------------------------------------------------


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
    """ez-greedy: a random action is repeated for n ~ zeta(2) steps, n <= this (train/explore.py) [1,
    epsilon-greedy]."""
    teacher_share: float | None = None
    """Share of the envs the PID flies in the agent's actions, learnt from (default: the preset's: paper 0.5,
    full 0) [0]."""
    teacher_margin: float = 5.0
    """Weight of DQfD's margin loss: on the teacher's rows its action must win by 0.8 (0: off-policy only)
    [0]."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip [0.5]."""
    hidden: int = 64
    """Width of the two hidden layers [64]."""
    obs_stack: int = 1
    """Memory: the network reads the last k observations and the k - 1 actions between them
    (blimpjax.memory), 1-32 [1]."""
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
    eval_obs_noise: float = sweep.task_default("obs_noise_std")
    """Observation noise std (scaled units) of that evaluation: the task's, whatever --obs-noise trained
    with."""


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
    check_flags(a, unit, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    check_flags(a, ("learning_rate", "adam_eps", "kappa", "max_grad_norm"), lambda v: v > 0.0, "> 0")
    if args.placement.devices < 0:
        raise UsageError(f"--devices must be >= 0 (0: all), got {args.placement.devices}")
    check_flags(a, ["learning_starts"], lambda v: v >= 0, ">= 0")
    check_flags(args.run, ["eval_episodes"], lambda v: v >= 0, ">= 0")
    check_flags(args.run, ["eval_obs_noise"], lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    explore.check_teacher(a.teacher_share, a.teacher_margin, args.env.preset)
    # every swept flag has a value; EnvConfig validates every weight, radius and range
    sweep.env_configs(args.env)


# ----------------------------------------------------------------------------------------------
# The algorithm: make_train(config) -> (init, update). Pure functions of (env config, key).
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class RunnerState:
    params: dict
    target_params: dict
    opt_state: tuple
    buffer: replay.Buffer
    env_state: object
    key: jax.Array
    window: replay.Transition  # the last n_step one-step transitions of every env, oldest first
    window_done: jax.Array  # (n_step, num_envs) 1.0 where that step ended an episode
    env_steps: jax.Array  # int32 env steps so far (all envs)
    loss: jax.Array
    # per env: the random action being repeated (ez-greedy), the teacher's PID
    exploration: explore.Exploration
    # (num_envs, input size): what the network reads, each env's observation or its memory (obs_stack)
    stack: jax.Array


def make_train(config: QRDQNConfig, num_actions: int, num_devices: int = 1):
    """`init(env_config, key)` builds the whole (global) training state of one agent;
    `update(env_config, runner)` runs `log_every` iterations on one device's shard of it.

    `update` is written for `shard_map` over the mesh axis `AXIS` of `num_devices` devices (one
    device is a mesh of one): each device steps its `num_envs / num_devices` envs, writes their
    transitions into its own part of the replay buffer, and learns on its share of every batch;
    gradients are averaged across devices, so the parameters stay identical on all of them.
    Random draws that span envs are drawn for all envs from the shared key and sliced, so a run
    does not depend on the number of devices except through the order of float reductions.
    """
    network = QuantileNetwork(
        num_actions, config.num_quantiles, config.hidden, config.core, config.obs_stack, config.gru_size
    )
    optimiser = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate, eps=config.adam_eps)
    )
    n = config.num_envs
    n_local = n // num_devices
    slots = config.buffer_size // n
    k, size = config.obs_stack, memory.input_size(config.obs_stack, num_actions, OBS_SIZE)
    decay_steps = max(1.0, config.epsilon_fraction * config.total_steps)

    def epsilon(env_steps):
        frac = jnp.clip(env_steps / decay_steps, 0.0, 1.0)
        return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)

    def init(env_config, key) -> RunnerState:
        env = BlimpEnv(env_config)
        key, k_net, k_env = jax.random.split(key, 3)
        params = network.init(k_net, jnp.zeros((1, size)))
        k_env, k_stagger = jax.random.split(k_env)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n))
        # Stagger the episode clocks so that episodes do not all end (and reset) in lockstep.
        steps = jax.random.randint(k_stagger, (n,), 0, env_config.episode_steps)
        env_state = env_state.replace(info={**env_state.info, "steps": steps})
        window = jax.tree.map(
            lambda x: jnp.zeros((config.n_step,) + x.shape[1:], x.dtype), replay.init(1, n, size).data
        )
        return RunnerState(
            params=params,
            target_params=params,
            opt_state=optimiser.init(params),
            buffer=replay.init(slots, n, size),
            env_state=env_state,
            window=window,
            window_done=jnp.zeros((config.n_step, n)),
            key=key,
            env_steps=jnp.int32(0),
            loss=jnp.float32(0.0),
            exploration=explore.init(n),
            stack=memory.start(env_state.obs, k, num_actions, jnp),
        )

    def loss_fn(params, target_params, batch: replay.Transition, taught: jax.Array):
        quantiles = network.apply(params, batch.obs)  # (B, A, N)
        taken = jnp.take_along_axis(quantiles, batch.action[:, None, None], axis=1)[:, 0]
        next_q = network.apply(target_params, batch.next_obs)
        best = jnp.take_along_axis(next_q, greedy_action(next_q)[:, None, None], axis=1)[:, 0]
        # discount is gamma^k, or 0 after a ground crash: bootstrap through the time limit, not through a
        # crash.
        target = batch.reward[:, None] + batch.discount[:, None] * best
        taught_loss = (
            large_margin_loss(jnp.mean(quantiles, -1), batch.action, taught)
            if explore.margin_on(config)
            else 0.0
        )
        return quantile_huber_loss(taken, target, config.kappa) + config.teacher_margin * taught_loss

    def iteration(env_config, runner: RunnerState, _):
        env = BlimpEnv(env_config)
        key, k_explore, k_random, k_sample = jax.random.split(runner.key, 4)
        offset = jax.lax.axis_index(AXIS) * n_local  # this device's first env
        mine = lambda x: jax.lax.dynamic_slice_in_dim(x, offset, n_local)  # noqa: E731
        state = runner.env_state
        q = network.apply(runner.params, runner.stack)
        eps, keys = epsilon(runner.env_steps), (k_explore, k_random, jax.random.fold_in(k_random, 1))
        # own: 1.0 for the envs the agent flies, 0.0 for the teacher's
        action, exploration, own = explore.act(
            greedy_action(q),
            runner.exploration,
            eps,
            keys,
            state,
            env_config.preset,
            config,
            (n, num_actions),
            offset,
            mine,
        )
        next_state = jax.vmap(env.step)(state, action)
        crashed = next_state.done * (1.0 - next_state.info["truncation"])
        # The input the step ended on, before any reset; a fresh episode starts its memory afresh.
        final = memory.push(runner.stack, next_state.info["final_obs"], action, k, num_actions, jnp)
        next_stack = jnp.where(
            next_state.done[:, None] > 0, memory.start(next_state.obs, k, num_actions, jnp), final
        )
        one_step = replay.Transition(
            obs=runner.stack,
            action=action.astype(jnp.int32),
            reward=next_state.reward,
            next_obs=final,
            discount=config.gamma * (1.0 - crashed),
        )
        shift = lambda old, new: jnp.concatenate([old[1:], new[None]])  # noqa: E731
        window = jax.tree.map(shift, runner.window, one_step)
        window_done = shift(runner.window_done, next_state.done)
        env_steps = runner.env_steps + n
        # The window holds n_step real steps once n_step iterations have run.
        buffer = replay.add(
            runner.buffer, replay.n_step(window, window_done, config.gamma), env_steps >= n * config.n_step
        )
        learning = env_steps >= config.learning_starts

        # Every gradient step's batch at once (the buffer does not change while they run): every
        # device draws the same rows and fills those of its own envs; the sum, scattered, gives
        # each device its share of each batch, in one collective per iteration.
        batch_keys = jax.random.split(k_sample, config.gradient_steps_per_iteration())
        slots, envs = jax.vmap(lambda k: replay.sample_rows(buffer, k, config.batch_size, n))(batch_keys)
        batches = jax.vmap(lambda s, e: replay.gather_rows(buffer, s, e, offset))(slots, envs)
        batches = jax.tree.map(
            lambda x: jax.lax.psum_scatter(x, AXIS, scatter_dimension=1, tiled=True), batches
        )
        taught = explore.taught_rows(envs, config, n, num_devices)  # 1.0: a row of the teacher's envs

        def gradient_step(carry, xs):
            (params, opt_state, _), (batch, batch_taught) = carry, xs
            loss, grads = jax.value_and_grad(loss_fn)(params, runner.target_params, batch, batch_taught)
            # the mean over devices' shares: the batch's
            loss, grads = jax.lax.pmean((loss, grads), AXIS)
            updates, new_opt_state = optimiser.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(learning, a, b), new, old)  # noqa: E731
            return (keep(new_params, params), keep(new_opt_state, opt_state), loss), None

        start = (runner.params, runner.opt_state, runner.loss)
        (params, opt_state, loss), _ = jax.lax.scan(gradient_step, start, (batches, taught))
        # Scheduled in env steps (crossing a multiple), never `step % interval == 0`.
        update_target = (env_steps // config.target_update_interval) > (
            runner.env_steps // config.target_update_interval
        )
        target_params = jax.tree.map(
            lambda t, p: jnp.where(update_target, config.target_tau * p + (1.0 - config.target_tau) * t, t),
            runner.target_params,
            params,
        )
        done = next_state.done * own  # the agent's own episodes, not the teacher's
        sums = {
            "episodes": jnp.sum(done),
            "return_sum": jnp.sum(done * next_state.metrics["episode_return"]),
            "reached_sum": jnp.sum(done * next_state.metrics["episode_reached"]),
            "held_sum": jnp.sum(done * next_state.metrics["episode_held"]),
            "crashes": jnp.sum(next_state.metrics["crashed"] * own),
        }
        own_reward = jax.lax.psum(jnp.sum(next_state.reward * own), AXIS) / jnp.maximum(
            jax.lax.psum(jnp.sum(own), AXIS), 1.0
        )
        # the agent's own envs, as above
        stats = jax.lax.psum(sums, AXIS) | {"reward_mean": own_reward, "loss": loss}
        runner = runner.replace(
            params=params,
            target_params=target_params,
            opt_state=opt_state,
            buffer=buffer,
            env_state=next_state,
            window=window,
            window_done=window_done,
            key=key,
            env_steps=env_steps,
            loss=loss,
            exploration=explore.after_step(exploration, next_state.done),
            stack=next_stack,
        )
        return runner, stats

    def update(env_config, runner: RunnerState):
        """`log_every` iterations; returns the new state and the chunk's summed statistics."""
        runner, stats = jax.lax.scan(
            lambda r, x: iteration(env_config, r, x), runner, None, length=config.log_every
        )
        summary = {k: jnp.sum(v) if k in loop.CHUNK_SUMS else jnp.mean(v) for k, v in stats.items()}
        summary["epsilon"] = epsilon(runner.env_steps)
        # the divergence guard (train.loop.train_chunks)
        leaves = [runner.loss, *jax.tree.leaves(runner.params)]
        summary["finite"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
        return runner, summary

    return init, update, network


def partition_specs(abstract: RunnerState) -> RunnerState:
    """Where each leaf of one agent's state goes: envs, replay buffer and n-step window split over
    `AXIS`; parameters, optimiser, key and counters replicated."""
    return abstract.replace(
        params=replicated(abstract.params),
        target_params=replicated(abstract.target_params),
        opt_state=replicated(abstract.opt_state),
        buffer=abstract.buffer.replace(data=on_env_axis(abstract.buffer.data, 1), position=P(), size=P()),
        env_state=on_env_axis(abstract.env_state, 0),
        key=P(),
        window=on_env_axis(abstract.window, 1),
        window_done=P(None, None, AXIS),
        env_steps=P(),
        loss=P(),
        exploration=on_env_axis(abstract.exploration, 0),
        stack=on_env_axis(abstract.stack, 0),
    )


def compile_train(args: Args, devices: list, donate: bool = True):
    """`make_train` for the stack of a sweep's members, jitted, sharded over `devices`: `(start, chunk,
    network)`."""
    configs, algo = sweep.env_configs(args.env), explore.with_teacher_share(args.algo, args.env.preset)
    init, update, network = make_train(algo, configs[0].num_actions, len(devices))
    start, chunk = compile_stack(init, update, partition_specs, configs[0], devices, donate)
    return start, chunk, network


# ----------------------------------------------------------------------------------------------
# The run: progress, metrics.csv, checkpoints, evaluation, export (process 0 writes the files).
# ----------------------------------------------------------------------------------------------


def train(args: Args, devices: list) -> Path:
    """Train every member of the sweep, checkpoint, evaluate and export; returns the run directory."""
    resume = args.run.resume
    fresh = lambda: rundir.run_directory(args.run.name, "qrdqn", args.run.runs_dir, args.run.overwrite)  # noqa: E731
    run_dir = resume.resolve() if resume is not None else fresh()
    if jax.process_index() == 0:
        rundir.write_json(run_dir / "config.json", rundir.flat_fields(args, skip=rundir.NOT_SAVED))

    a, grid, configs = args.algo, sweep.sweep_grid(args.env), sweep.env_configs(args.env)
    members = [(g, s) for g in range(len(grid)) for s in range(args.run.num_seeds)]
    stacked_config = stack([configs[g] for g, _ in members])
    # Configurations of a grid share a seed's key: the comparison between them is paired.
    keys = jnp.stack([jax.random.PRNGKey(args.run.seed + s) for _, s in members])
    start, chunk, network = compile_train(args, devices)
    runner = start(stacked_config, keys)

    where = f"{a.num_envs} envs on {len(devices)} {devices[0].platform} device(s)"
    runner, t0 = loop.train_chunks(
        run_dir,
        runner,
        lambda r: chunk(stacked_config, r),
        members,
        args.run.seed,
        a.num_envs * a.log_every,
        a.total_steps,
        args.run.checkpoint_every,
        resume is not None,
        where,
    )
    # process 0 alone writes the results and policies: the target network's averaged weights
    if jax.process_index() == 0:
        act = lambda p: lambda obs: greedy_action(network.apply(p, obs))  # noqa: E731
        members_, weights = [(g, s, configs[g]) for g, s in members], to_host(runner.target_params)
        finish_run(run_dir, act, weights, members_, args.run, a, t0)
    return run_dir


def load_args(run_dir: Path, argv: list[str] | None = None, asked: Args | None = None) -> Args:
    """The Args a run was started with (its config.json), resuming into `run_dir`; with the command
    line `argv` parsed as `asked`, the flags that may change on resume taken from it (train.runs)."""
    # runs from before the teacher
    saved = {"teacher_share": 0.0, "teacher_margin": 0.0} | rundir.read_config(run_dir)
    if asked is not None:
        given = given_flags(argv or [], list(rundir.flat_fields(asked)), sweep.ALIASES) - {
            "resume",
            *launch.PLACEMENT_FIELDS,
        }
        saved = resumed_flags(
            saved, rundir.flat_fields(asked), given, ("total_steps", "eval_episodes", "checkpoint_every")
        )
    args = make_args(**saved)
    return dataclasses.replace(args, run=dataclasses.replace(args.run, resume=run_dir))


def main(argv: list[str] | None = None) -> int:
    def body() -> None:
        argv_ = sys.argv[1:] if argv is None else argv
        args = launch.parse(Args, argv_)
        if args.run.resume is not None:
            if not (args.run.resume / "config.json").exists():
                raise UsageError(f"--resume {args.run.resume}: no config.json there")
            args = dataclasses.replace(load_args(args.run.resume, argv_, args), placement=args.placement)
        launch.start(args.placement)  # before anything touches a device
        if jax.process_count() > 1 and args.run.name is None and args.run.resume is None:
            raise UsageError("--name is required with several processes (they must write one run directory)")
        check_args(args)
        a = args.algo
        train(
            args,
            launch.select_devices(
                args.placement.devices, {"num-envs": a.num_envs, "batch-size": a.batch_size}
            ),
        )

    return launch.run_cli(body)


if __name__ == "__main__":
    raise SystemExit(main())
