"""QR-DQN on thousands of vectorised blimps, the whole loop on device.

    python -m train.qrdqn --num-envs 4096                      # the main job
    python -m train.qrdqn --w-track 0.5 0.95 --num-seeds 2     # a sweep: every combination, in parallel
    python -m train.qrdqn --resume checkpoints/runs/NAME       # continue an interrupted run

Read top to bottom: configuration, `make_train(config) -> (init, update)`, the host loop that
logs, checkpoints and exports. Every (reward configuration, seed) pair of a sweep is one member
of a `vmap`, so a grid trains as one compiled program; each member has its own key stream.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
import time
from pathlib import Path
from typing import Literal

import tyro

# ----------------------------------------------------------------------------------------------
# Configuration: every field is a documented CLI flag.
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Args:
    """Train QR-DQN agents for the blimp navigation task."""

    # --- run ---
    num_envs: int = 4096
    """Blimps simulated in parallel per agent; one iteration steps each of them once (0.5 s)."""
    total_steps: int = 24_000_000
    """Environment steps per agent (all envs together). The paper used 1,209,600 (7 days)."""
    seed: int = 0
    """First seed; seeds seed .. seed + num_seeds - 1 train in parallel."""
    num_seeds: int = 1
    """Independent agents per reward configuration."""
    name: str | None = None
    """Run directory name under checkpoints/runs/ (default: generated from the time)."""
    resume: Path | None = None
    """Continue the run in this directory from its last checkpoint (its saved config is used)."""
    log_every: int = 50
    """Iterations per compiled chunk: one progress line and one CSV row per chunk."""
    checkpoint_every: int = 10
    """Chunks between orbax checkpoints of the whole training state."""
    eval_episodes: int = 1000
    """Fresh random-target episodes (noise on, greedy) to evaluate the final policy."""

    # --- devices and hosts (not saved with the run: a resumed run may use other devices) ---
    devices: int = 0
    """Devices per process to shard envs, replay buffer and batch over (0: all JAX sees; on CPU >1 makes host devices)."""
    coordinator_address: str | None = None
    """Multi-host: HOST:PORT of process 0 (default: $JAX_COORDINATOR_ADDRESS); starts jax.distributed."""
    num_processes: int | None = None
    """Multi-host: number of processes (default: $JAX_NUM_PROCESSES, or detected on SLURM / Open MPI)."""
    process_id: int | None = None
    """Multi-host: this process's index (default: $JAX_PROCESS_ID, or detected on SLURM / Open MPI)."""
    distributed: bool = False
    """Start jax.distributed even without the flags above (cluster auto-detection: SLURM, Open MPI, TPU)."""

    # --- environment ---
    preset: Literal["paper", "full"] = "paper"
    """paper: 7 actions, thrust [0, 0.5]; full: servo and reverse thrust, randomised conditions."""
    obs_noise: float = 0.05
    """Observation noise std (scaled units)."""
    action_noise: float = 0.05
    """Actuator command noise std (normalised units)."""
    buoyancy_range: tuple[float, float] | None = None
    """Buoyancy fraction drawn per episode, [low high] (default: the preset's)."""
    trim_mass_range: tuple[float, float] | None = None
    """Trim mass in kg drawn per episode (default: the preset's)."""
    wind_speed_range: tuple[float, float] | None = None
    """Horizontal wind speed in m/s drawn per episode, any direction (default: the preset's)."""
    temperature_offset_range: tuple[float, float] | None = None
    """ISA temperature offset in K drawn per episode (default: the preset's)."""
    turbulence_range: tuple[float, float] | None = None
    """Gust standard deviation in m/s drawn per episode (default: the preset's)."""
    motor_constant_range: tuple[float, float] | None = None
    """Scale on the motors' thrust constants drawn per episode (default: the preset's)."""
    spawn_altitude_range: tuple[float, float] | None = None
    """Spawn altitude in m drawn per episode (default: the preset's; paper 100 100, full 30 130)."""
    target_altitude_range: tuple[float, float] | None = None
    """Target altitude in m drawn per episode (default: the preset's; paper 5 200, full 20 150)."""

    # --- reward: several values for any of these train the whole grid ---
    w_success: tuple[float, ...] = (1.0,)
    """w0, weight of the success reward (paper 1)."""
    w_track: tuple[float, ...] = (0.95,)
    """w1, weight of the tracking reward (paper 0.95)."""
    w_act: tuple[float, ...] = (0.05,)
    """w2, weight of the action penalty (paper 0.05)."""
    navigate_z: tuple[float, ...] = (0.1,)
    """i0, altitude weight of the navigate reward (paper 0.1)."""
    navigate_l: tuple[float, ...] = (0.7,)
    """i1, planar-distance weight of the navigate reward (paper 0.7)."""
    navigate_psi: tuple[float, ...] = (0.2,)
    """i2, bearing weight of the navigate reward (paper 0.2)."""
    hover_z: tuple[float, ...] = (0.3,)
    """j0, altitude weight of the hover reward (paper 0.3)."""
    hover_l: tuple[float, ...] = (0.7,)
    """j1, planar-distance weight of the hover reward (paper 0.7)."""
    action_weight: tuple[float, ...] = (1.0,)
    """k0, weight on ||(m0, m1, m2)|| inside the action penalty (paper 1)."""
    w_progress: tuple[float, ...] = (0.5,)
    """Weight of our progress term, approach speed / 4 m/s (not in the paper: 0 gives the paper's reward)."""
    eps: tuple[float, ...] = (10.0,)
    """Success radius in m (3-D distance)."""
    crash_penalty: tuple[float, ...] = (0.0,)
    """Paid once on touching the ground, outside the reward clip (not in the paper: 0 gives the paper's reward)."""

    # --- algorithm (massively parallel defaults; the paper's single-env values in brackets) ---
    learning_rate: float = 3e-4
    """Adam step size [1e-4]."""
    adam_eps: float = 3.125e-4
    """Adam epsilon [3.9e-5]."""
    batch_size: int = 256
    """Transitions per gradient step [256]."""
    replay_ratio: float = 2.0
    """Sampled transitions per env step: gradient_steps = replay_ratio * num_envs / batch_size, rounded [64]."""
    gradient_steps: int | None = None
    """Gradient steps per iteration, overriding --replay-ratio."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions, per agent [1e6]."""
    learning_starts: int = 100_000
    """Env steps collected before learning starts [3e4]."""
    gamma: float = 0.98
    """Discount per 0.5 s step [0.999]."""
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
    max_grad_norm: float = 10.0
    """Gradient-norm clip [0.5]."""
    hidden: int = 64
    """Width of the two hidden layers [64]."""


class UsageError(ValueError):
    """A bad command-line value: printed as one line, exit status 2."""


def check_flags(args, names, ok, requirement: str) -> None:
    """A UsageError "--flag-name must be <requirement>, got <value>" for the first flag `ok` rejects."""
    for name in names:
        if not ok(getattr(args, name)):
            raise UsageError(f"--{name.replace('_', '-')} must be {requirement}, got {getattr(args, name)}")


def check_args(args: Args) -> None:
    positive = ["num_envs", "total_steps", "num_seeds", "log_every", "checkpoint_every", "batch_size"]
    positive += ["buffer_size", "num_quantiles", "target_update_interval", "hidden", "n_step"]
    check_flags(args, positive, lambda v: v >= 1, ">= 1")
    if args.gradient_steps is not None and args.gradient_steps < 1:
        raise UsageError(f"--gradient-steps must be >= 1, got {args.gradient_steps}")
    if not args.replay_ratio > 0.0:
        raise UsageError(f"--replay-ratio must be > 0, got {args.replay_ratio}")
    if args.total_steps < args.num_envs * args.log_every:
        raise UsageError(
            f"--total-steps {args.total_steps} is smaller than one chunk of training "
            f"(--num-envs x --log-every = {args.num_envs * args.log_every} env steps)"
        )
    if args.buffer_size < args.num_envs:
        raise UsageError(f"--buffer-size must hold one iteration (>= --num-envs {args.num_envs})")
    unit = ("gamma", "target_tau", "epsilon_start", "epsilon_end", "epsilon_fraction")
    check_flags(args, unit, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    check_flags(args, ("learning_rate", "adam_eps", "kappa", "max_grad_norm"), lambda v: v > 0.0, "> 0")
    if args.devices < 0:
        raise UsageError(f"--devices must be >= 0 (0: all), got {args.devices}")
    if args.eval_episodes < 0 or args.learning_starts < 0:
        raise UsageError("--eval-episodes and --learning-starts must be >= 0")
    for name in SWEEP_FIELDS:
        if not getattr(args, name):
            raise UsageError(f"--{name.replace('_', '-')} needs at least one value")
    env_configs(args)  # EnvConfig validates every weight, radius and range


def gradient_steps(args: Args) -> int:
    """Gradient steps per iteration: --gradient-steps, or --replay-ratio turned into steps (at least 1)."""
    if args.gradient_steps is not None:
        return args.gradient_steps
    return max(1, round(args.replay_ratio * args.num_envs / args.batch_size))


# Reward flags -> EnvConfig fields (a sweep is the Cartesian product of their values).
SWEEP_FIELDS = (
    "w_success",
    "w_track",
    "w_act",
    "navigate_z",
    "navigate_l",
    "navigate_psi",
    "hover_z",
    "hover_l",
    "action_weight",
    "w_progress",
    "eps",
    "crash_penalty",
)


def sweep_grid(args: Args) -> list[dict[str, float]]:
    return [
        dict(zip(SWEEP_FIELDS, values, strict=True)) for values in itertools.product(*(getattr(args, f) for f in SWEEP_FIELDS))
    ]


def env_configs(args: Args):
    """One EnvConfig per grid point (a ValueError from EnvConfig becomes a UsageError)."""
    import jax.numpy as jnp

    from blimpjax.config import make_config

    ranges = {
        "buoyancy_range": args.buoyancy_range,
        "trim_mass_range_kg": args.trim_mass_range,
        "wind_speed_range_mps": args.wind_speed_range,
        "temperature_offset_range_k": args.temperature_offset_range,
        "turbulence_range_mps": args.turbulence_range,
        "motor_constant_range": args.motor_constant_range,
        "spawn_altitude_range_m": args.spawn_altitude_range,
        "target_altitude_range_m": args.target_altitude_range,
    }
    base = {k: jnp.asarray(v, jnp.float32) for k, v in ranges.items() if v is not None}
    base |= {"obs_noise_std": jnp.float32(args.obs_noise), "action_noise_std": jnp.float32(args.action_noise)}
    configs = []
    for point in sweep_grid(args):
        fields = dict(
            w_success=point["w_success"],
            w_track=point["w_track"],
            w_act=point["w_act"],
            navigate_weights=[point["navigate_z"], point["navigate_l"], point["navigate_psi"]],
            hover_weights=[point["hover_z"], point["hover_l"]],
            action_weight=point["action_weight"],
            w_progress=point["w_progress"],
            success_radius_m=point["eps"],
            crash_penalty=point["crash_penalty"],
        )
        try:
            configs.append(make_config(args.preset, **base, **{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()}))
        except ValueError as error:
            raise UsageError(str(error)) from error
    return configs


# ----------------------------------------------------------------------------------------------
# The algorithm: make_train(config) -> (init, update). Pure functions of (env config, key).
# ----------------------------------------------------------------------------------------------


# The mesh axis the envs, the replay buffer and the batch are sharded over.
AXIS = "envs"


def make_train(args: Args, num_devices: int = 1):
    """`init(env_config, key)` builds the whole (global) training state of one agent;
    `update(env_config, runner)` runs `log_every` iterations on one device's shard of it.

    `update` is written for `shard_map` over the mesh axis `AXIS` of `num_devices` devices (one
    device is a mesh of one): each device steps its `num_envs / num_devices` envs, writes their
    transitions into its own part of the replay buffer, and learns on its share of every batch;
    gradients are averaged across devices, so the parameters stay identical on all of them.
    Random draws that span envs are drawn for all envs from the shared key and sliced, so a run
    does not depend on the number of devices except through the order of float reductions.
    """
    import flax.struct as struct
    import jax
    import jax.numpy as jnp
    import optax

    from blimpjax.config import EnvConfig
    from blimpjax.env import OBS_SIZE, BlimpEnv
    from train import replay
    from train.losses import quantile_huber_loss
    from train.networks import QuantileNetwork, greedy_action

    num_actions = EnvConfig(preset=args.preset).num_actions
    network = QuantileNetwork(num_actions, args.num_quantiles, args.hidden)
    optimiser = optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.adam(args.learning_rate, eps=args.adam_eps))
    n = args.num_envs
    n_local = n // num_devices
    slots = args.buffer_size // n
    decay_steps = max(1.0, args.epsilon_fraction * args.total_steps)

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

    def epsilon(env_steps):
        frac = jnp.clip(env_steps / decay_steps, 0.0, 1.0)
        return args.epsilon_start + frac * (args.epsilon_end - args.epsilon_start)

    def init(env_config, key) -> RunnerState:
        env = BlimpEnv(env_config)
        key, k_net, k_env = jax.random.split(key, 3)
        params = network.init(k_net, jnp.zeros((1, OBS_SIZE)))
        k_env, k_stagger = jax.random.split(k_env)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n))
        # Stagger the episode clocks so that episodes do not all end (and reset) in lockstep.
        steps = jax.random.randint(k_stagger, (n,), 0, env_config.episode_steps)
        env_state = env_state.replace(info={**env_state.info, "steps": steps})
        window = jax.tree.map(lambda x: jnp.zeros((args.n_step,) + x.shape[1:], x.dtype), replay.init(1, n, OBS_SIZE).data)
        return RunnerState(
            params=params,
            target_params=params,
            opt_state=optimiser.init(params),
            buffer=replay.init(slots, n, OBS_SIZE),
            env_state=env_state,
            window=window,
            window_done=jnp.zeros((args.n_step, n)),
            key=key,
            env_steps=jnp.int32(0),
            loss=jnp.float32(0.0),
        )

    def loss_fn(params, target_params, batch: replay.Transition):
        quantiles = network.apply(params, batch.obs)  # (B, A, N)
        taken = jnp.take_along_axis(quantiles, batch.action[:, None, None], axis=1)[:, 0]
        next_q = network.apply(target_params, batch.next_obs)
        best = jnp.take_along_axis(next_q, greedy_action(next_q)[:, None, None], axis=1)[:, 0]
        # discount is gamma^k, or 0 after a ground crash: bootstrap through the time limit, not through a crash.
        target = batch.reward[:, None] + batch.discount[:, None] * best
        return quantile_huber_loss(taken, target, args.kappa)

    def iteration(env_config, runner: RunnerState, _):
        env = BlimpEnv(env_config)
        key, k_explore, k_random, k_sample = jax.random.split(runner.key, 4)
        offset = jax.lax.axis_index(AXIS) * n_local  # this device's first env
        mine = lambda x: jax.lax.dynamic_slice_in_dim(x, offset, n_local)  # noqa: E731
        state = runner.env_state
        q = network.apply(runner.params, state.obs)
        explore = mine(jax.random.uniform(k_explore, (n,))) < epsilon(runner.env_steps)
        action = jnp.where(explore, mine(jax.random.randint(k_random, (n,), 0, num_actions)), greedy_action(q))
        next_state = jax.vmap(env.step)(state, action)
        crashed = next_state.done * (1.0 - next_state.info["truncation"])
        one_step = replay.Transition(
            obs=state.obs,
            action=action.astype(jnp.int32),
            reward=next_state.reward,
            next_obs=next_state.info["final_obs"],  # the observation the step ended on, before any reset
            discount=args.gamma * (1.0 - crashed),
        )
        shift = lambda old, new: jnp.concatenate([old[1:], new[None]])  # noqa: E731
        window = jax.tree.map(shift, runner.window, one_step)
        window_done = shift(runner.window_done, next_state.done)
        env_steps = runner.env_steps + n
        # The window holds n_step real steps once n_step iterations have run.
        buffer = replay.add(runner.buffer, replay.n_step(window, window_done, args.gamma), env_steps >= n * args.n_step)
        learning = env_steps >= args.learning_starts

        # Every gradient step's batch at once (the buffer does not change while they run): every
        # device draws the same rows and fills those of its own envs; the sum, scattered, gives
        # each device its share of each batch, in one collective per iteration.
        draw = lambda k: replay.sample(buffer, k, args.batch_size, num_envs=n, env_offset=offset)  # noqa: E731
        batches = jax.vmap(draw)(jax.random.split(k_sample, gradient_steps(args)))
        batches = jax.tree.map(lambda x: jax.lax.psum_scatter(x, AXIS, scatter_dimension=1, tiled=True), batches)

        def gradient_step(carry, batch):
            params, opt_state, _ = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, runner.target_params, batch)
            loss, grads = jax.lax.pmean((loss, grads), AXIS)  # the mean over devices' shares: the batch's
            updates, new_opt_state = optimiser.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(learning, a, b), new, old)  # noqa: E731
            return (keep(new_params, params), keep(new_opt_state, opt_state), loss), None

        (params, opt_state, loss), _ = jax.lax.scan(gradient_step, (runner.params, runner.opt_state, runner.loss), batches)
        # Scheduled in env steps (crossing a multiple), never `step % interval == 0`.
        update_target = (env_steps // args.target_update_interval) > (runner.env_steps // args.target_update_interval)
        target_params = jax.tree.map(
            lambda t, p: jnp.where(update_target, args.target_tau * p + (1.0 - args.target_tau) * t, t),
            runner.target_params,
            params,
        )
        done = next_state.done
        sums = {
            "episodes": jnp.sum(done),
            "return_sum": jnp.sum(done * next_state.metrics["episode_return"]),
            "reached_sum": jnp.sum(done * next_state.metrics["episode_reached"]),
            "crashes": jnp.sum(next_state.metrics["crashed"]),
        }
        stats = jax.lax.psum(sums, AXIS) | {"reward_mean": jax.lax.pmean(jnp.mean(next_state.reward), AXIS), "loss": loss}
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
        )
        return runner, stats

    def update(env_config, runner: RunnerState):
        """`log_every` iterations; returns the new state and the chunk's summed statistics."""
        runner, stats = jax.lax.scan(lambda r, x: iteration(env_config, r, x), runner, None, length=args.log_every)
        summary = {
            k: jnp.sum(v) if k in ("episodes", "return_sum", "reached_sum", "crashes") else jnp.mean(v) for k, v in stats.items()
        }
        summary["epsilon"] = epsilon(runner.env_steps)
        return runner, summary

    return init, update, network


def compile_train(args: Args, devices, donate: bool = True):
    """`make_train` for a stack of agents, jitted, with the training state sharded over `devices`.

    Returns `(init, update, network)`: `init(configs, keys)` builds one agent per member of the
    stacked `configs` and `keys`; `update(configs, runner)` is one chunk of training for every
    member. Envs, replay buffer and batch are sharded over a mesh of `devices` (parameters,
    optimiser and keys replicated); `update` donates the runner unless `donate` is false.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    init, update, network = make_train(args, len(devices))
    mesh = Mesh(np.array(devices), (AXIS,))
    # The state's tree structure (the same for every config of the preset) says where each leaf goes.
    abstract = jax.eval_shape(init, env_configs(args)[0], jax.ShapeDtypeStruct((2,), jnp.uint32))

    def on_env_axis(tree, axis: int):  # the member axis, then the env axis at `axis` of one agent's leaf
        return jax.tree.map(lambda _: P(*([None] * (axis + 1)), AXIS), tree)

    def replicated(tree):
        return jax.tree.map(lambda _: P(), tree)

    specs = abstract.replace(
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
    )
    shardings = jax.tree.map(lambda spec: NamedSharding(mesh, spec), specs)
    whole = NamedSharding(mesh, P())
    v_init = jax.jit(jax.vmap(init), in_shardings=whole, out_shardings=shardings)
    sharded = jax.shard_map(jax.vmap(update), mesh=mesh, in_specs=(P(), specs), out_specs=(specs, P()), check_vma=False)
    donated = 1 if donate else ()
    v_update = jax.jit(sharded, in_shardings=(whole, shardings), out_shardings=(shardings, whole), donate_argnums=donated)

    def host(tree):  # inputs that every process holds alike, placed by jit on every device
        return jax.tree.map(np.asarray, tree)

    def start(configs, keys):
        return v_init(host(configs), host(keys))

    def train_chunk(configs, runner):
        return v_update(host(configs), runner)

    return start, train_chunk, network


def to_host(tree):
    """Replicated (or single-device) arrays as numpy, on any process of a multi-host run."""
    import jax
    import numpy as np

    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else np.asarray(x), tree)


def select_devices(args: Args) -> list:
    """The devices to train on: `--devices` of each process's own (all of them for 0)."""
    import jax

    devices = []
    for process in range(jax.process_count()):
        local = jax.local_devices(process_index=process)
        if args.devices > len(local):
            hint = "on CPU, `python -m train.qrdqn --devices N` makes N host devices when jax starts there"
            have = f"{len(local)} {local[0].platform} device(s)"
            raise UsageError(f"--devices {args.devices}: process {process} has only {have} ({hint})")
        devices += local[: args.devices or None]
    for name, value in (("num-envs", args.num_envs), ("batch-size", args.batch_size)):
        if value % len(devices):
            raise UsageError(f"--{name} {value} must divide by the number of devices, {len(devices)}")
    return devices


def evaluate(args: Args, network, params, env_config, key, episodes: int):
    """Greedy policy on `episodes` fresh random-target episodes (noise as configured): success rate etc."""
    from train.networks import greedy_action

    return evaluate_policy(lambda obs: greedy_action(network.apply(params, obs)), env_config, key, episodes)


def evaluate_policy(act, env_config, key, episodes: int):
    """Any policy `act(obs (episodes, 10)) -> actions (episodes,)` on fresh random-target episodes.

    Returns the success rate, mean return, mean |altitude error| while flying, crash rate, and
    per episode whether it reached the target and the target's altitude.
    """
    import jax
    import jax.numpy as jnp

    from blimpjax.env import BlimpEnv

    env = BlimpEnv(env_config.replace(auto_reset=False))
    state = state0 = jax.vmap(env.reset)(jax.random.split(key, episodes))

    def body(carry, _):
        state, alive = carry
        state = jax.vmap(env.step)(state, act(state.obs))
        # An episode lasts until its first `done` (without auto-reset a crashed env keeps stepping on the ground).
        crashed = alive * state.metrics["crashed"]
        flown = alive - crashed
        out = (state.metrics["reward_success"] * flown, state.reward * alive, jnp.abs(state.metrics["altitude_error_m"]) * flown)
        return (state, alive * (1.0 - state.done)), (*out, flown, crashed)

    carry = (state, jnp.ones(episodes))
    _, (inside, reward, altitude_error, flown, crashed) = jax.lax.scan(body, carry, None, length=env_config.episode_steps)
    reached = jnp.max(inside, axis=0)
    return {
        "success_rate": jnp.mean(reached),
        "return_mean": jnp.mean(jnp.sum(reward, axis=0)),
        "altitude_error_m": jnp.sum(altitude_error) / jnp.maximum(jnp.sum(flown), 1.0),  # mean |error| while flying
        "crash_rate": jnp.mean(jnp.sum(crashed, axis=0)),
        "reached": reached,  # per episode, with the target's altitude: where the policy fails
        "target_altitude_m": -state0.info["target_ned"][:, 2],
    }


# ----------------------------------------------------------------------------------------------
# The host loop: progress, CSV log, checkpoints, export.
# ----------------------------------------------------------------------------------------------


def run(args: Args, devices: list | None = None) -> Path:
    """Train, checkpoint, evaluate and export; every process of a multi-host run calls it, and
    process 0 alone writes the logs, results and policies (orbax saves from all of them)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import orbax.checkpoint as ocp

    from train.export import export_policy
    from train.plots import plot_learning_curve

    run_dir = (
        args.resume if args.resume is not None else Path("checkpoints/runs") / (args.name or time.strftime("qrdqn-%Y%m%d-%H%M%S"))
    )
    run_dir = run_dir.resolve()
    lead = jax.process_index() == 0
    say = print if lead else (lambda *a, **k: None)
    run_dir.mkdir(parents=True, exist_ok=True)
    if lead:
        (run_dir / "config.json").write_text(json.dumps(saved_args(args), indent=2, default=str))

    grid = sweep_grid(args)
    configs = env_configs(args)
    members = [(g, c, s) for (g, c) in zip(range(len(grid)), configs, strict=True) for s in range(args.num_seeds)]
    stacked_config = jax.tree.map(lambda *x: jnp.stack(x), *[c for _, c, _ in members])
    keys = jnp.stack([jax.random.PRNGKey(args.seed + s) for _, _, s in members])
    # Configurations of a grid share a seed's key: the comparison between them is paired.

    devices = select_devices(args) if devices is None else devices
    v_init, v_update, network = compile_train(args, devices)
    runner = v_init(stacked_config, keys)

    manager = ocp.CheckpointManager(run_dir / "orbax", options=ocp.CheckpointManagerOptions(max_to_keep=2))
    chunk_steps = args.num_envs * args.log_every
    num_chunks = args.total_steps // chunk_steps
    start_chunk = 0
    if args.resume is not None and manager.latest_step() is not None:
        start_chunk = manager.latest_step()
        runner = manager.restore(start_chunk, args=ocp.args.StandardRestore(runner))
        say(f"resumed {run_dir} at chunk {start_chunk} / {num_chunks}")
    log_path = run_dir / "metrics.csv"
    if not lead:
        log_path = Path(os.devnull)
    elif start_chunk > 0 and log_path.exists():  # drop rows logged after the checkpoint we resume from
        header, *rows = log_path.read_text().splitlines(keepends=True)
        log_path.write_text(header + "".join(r for r in rows if int(r.split(",")[3]) <= start_chunk))
    if lead and (start_chunk == 0 or not log_path.exists()):
        log_path.write_text(
            "member,config,seed,chunk,env_steps,wall_s,steps_per_s,episodes,success_rate,return_mean,crashes,loss,epsilon\n"
        )

    where = f"{len(devices)} {devices[0].platform} device(s)"
    where += f" on {jax.process_count()} processes" if jax.process_count() > 1 else ""
    say(f"training {len(members)} agent(s) x {args.num_envs} envs on {where}, {args.total_steps:,} env steps each -> {run_dir}")
    t0 = time.perf_counter()
    for chunk in range(start_chunk, num_chunks):
        tc = time.perf_counter()
        runner, summary = v_update(stacked_config, runner)
        summary = to_host(summary)
        wall = time.perf_counter() - t0
        rate = chunk_steps * len(members) / (time.perf_counter() - tc)
        env_steps = (chunk + 1) * chunk_steps
        episodes = np.maximum(summary["episodes"], 1)
        success, ret = summary["reached_sum"] / episodes, summary["return_sum"] / episodes
        with log_path.open("a") as log:
            for i, (g, _, s) in enumerate(members):
                log.write(
                    f"{i},{g},{args.seed + s},{chunk + 1},{env_steps},{wall:.1f},{rate:.0f},{int(summary['episodes'][i])},"
                    f"{success[i]:.4f},{ret[i]:.3f},{int(summary['crashes'][i])},{summary['loss'][i]:.5f},{summary['epsilon'][i]:.3f}\n"
                )
        say(
            f"[{env_steps / args.total_steps:6.1%}] {env_steps:>12,} steps  {rate:>9,.0f} steps/s  "
            f"success {success.mean():.2f}  return {ret.mean():8.2f}  eps {summary['epsilon'].mean():.2f}  "
            f"loss {summary['loss'].mean():.4f}  {wall:6.0f} s",
            flush=True,
        )
        if (chunk + 1) % args.checkpoint_every == 0 or chunk + 1 == num_chunks:
            manager.save(chunk + 1, args=ocp.args.StandardSave(runner))
    manager.wait_until_finished()
    if not lead:
        return run_dir

    results = []
    eval_key = jax.random.PRNGKey(10_000 + args.seed)
    # One compilation for every member: their configs differ only in array leaves.
    evaluate_member = jax.jit(lambda p, c, k: evaluate(args, network, p, c, k, args.eval_episodes))
    for i, (g, config, s) in enumerate(members):
        params = jax.tree.map(lambda x, i=i: x[i], to_host(runner.params))
        row = {"member": i, "config": grid[g], "seed": args.seed + s}
        if args.eval_episodes:
            metrics = evaluate_member(params, config, eval_key)
            reached, altitude = np.asarray(metrics.pop("reached")), np.asarray(metrics.pop("target_altitude_m"))
            row |= {k: float(v) for k, v in metrics.items()}
            row["success_by_target_altitude"] = success_by_altitude(reached, altitude)
        export_policy(run_dir / ("policy.npz" if len(members) == 1 else f"policy-{i}.npz"), params, args, grid[g])
        results.append(row)
    (run_dir / "results.json").write_text(json.dumps({"wall_s": time.perf_counter() - t0, "members": results}, indent=2))
    print_table(results)
    print(f"learning curve: {plot_learning_curve(run_dir)}")
    return run_dir


def success_by_altitude(reached, altitude_m, band_m: float = 25.0) -> dict[str, float]:
    """Success rate per band of target altitude ("0-25": ...)."""
    import numpy as np

    bands = {}
    for low in np.arange(0.0, float(np.max(altitude_m)) + band_m, band_m):
        inside = (altitude_m >= low) & (altitude_m < low + band_m)
        if inside.any():
            bands[f"{low:.0f}-{low + band_m:.0f}"] = round(float(np.mean(reached[inside])), 4)
    return bands


def print_table(results: list[dict]) -> None:
    varying = [f for f in SWEEP_FIELDS if len({r["config"][f] for r in results}) > 1]
    head = "".join(f"{f:>13}" for f in varying) + f"{'seed':>6}{'success':>9}{'return':>10}{'|alt err| m':>13}{'crashes':>9}"
    print(head)
    nan = float("nan")
    for r in results:
        cells = "".join(f"{r['config'][f]:>13g}" for f in varying)
        print(
            f"{cells}{r['seed']:>6}{r.get('success_rate', nan):>9.3f}{r.get('return_mean', nan):>10.2f}"
            f"{r.get('altitude_error_m', nan):>13.1f}{r.get('crash_rate', nan):>9.3f}"
        )
    for r in results:
        if "success_by_target_altitude" in r:
            bands = "  ".join(f"{k} m {v:.0%}" for k, v in r["success_by_target_altitude"].items())
            print(f"member {r['member']} success by target altitude: {bands}")


# Flags about where a run executes, not what it computes: taken from the command line on --resume.
PLACEMENT_FIELDS = ("devices", "coordinator_address", "num_processes", "process_id", "distributed")


def saved_args(args: Args) -> dict:
    """The run's configuration as config.json stores it (without the placement flags)."""
    return {k: v for k, v in dataclasses.asdict(args).items() if k not in PLACEMENT_FIELDS}


def start_jax(args: Args) -> None:
    """Before jax starts: --devices N > 1 host devices on CPU, and jax.distributed if asked.

    On CPU the default is one device: XLA then runs the small matrix products of the gradient
    steps on every core, which at the default replay ratio beats sharding (see the README).
    """
    force_host_devices(args.devices)
    import jax

    coordinator = args.coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if coordinator is None and not args.distributed:
        return
    num_processes = args.num_processes if args.num_processes is not None else _int_env("JAX_NUM_PROCESSES")
    process_id = args.process_id if args.process_id is not None else _int_env("JAX_PROCESS_ID")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    except (ValueError, RuntimeError) as error:
        raise UsageError(f"jax.distributed.initialize failed: {str(error).splitlines()[0]}") from error
    if jax.process_count() > 1 and args.name is None and args.resume is None:
        raise UsageError("--name is required with several processes (they must write one run directory)")


def force_host_devices(count: int) -> None:
    """Ask XLA for `count` (> 1) host CPU devices; only before jax is first imported, and not over a
    count the caller's XLA_FLAGS already set."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "jax" not in sys.modules and count > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def _int_env(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError as error:
        raise UsageError(f"${name} must be an integer, got {value!r}") from error


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv)
    if args.resume is not None:
        saved = args.resume / "config.json"
        if not saved.exists():
            print(f"error: --resume {args.resume}: no config.json there", file=sys.stderr)
            return 2
        placement = {name: getattr(args, name) for name in PLACEMENT_FIELDS}
        args = dataclasses.replace(_load_args(saved, resume=args.resume), **placement)
    try:
        start_jax(args)  # before anything touches a device
        check_args(args)
        devices = select_devices(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    run(args, devices)
    return 0


def _load_args(path: Path, resume: Path) -> Args:
    saved = json.loads(path.read_text())
    fields = {f.name: f for f in dataclasses.fields(Args)}
    values = {}
    for name, value in saved.items():
        if name not in fields:
            continue
        if isinstance(value, list):
            value = tuple(value)
        values[name] = value
    values["resume"] = resume
    return Args(**values)


if __name__ == "__main__":
    sys.exit(main())
