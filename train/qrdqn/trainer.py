"""QR-DQN on thousands of vectorised blimps, the whole loop on device.

    python -m train.qrdqn --num-envs 4096                      # the main job
    python -m train.qrdqn --w-track 0.5 0.95 --num-seeds 2     # a sweep: every combination, in parallel
    python -m train.qrdqn --reward paper                       # the paper's exact reward
    python -m train.qrdqn --resume checkpoints/runs/NAME       # continue an interrupted run

Read top to bottom: `make_train(config) -> (init, update, network)`, the algorithm, pure functions of
(env config, key); where its state lives on a device mesh (`partition_specs`); and `main`, which parses
the flags (`train.qrdqn.config`), trains every (reward configuration, seed) pair of a sweep as one member
of a `vmap` (one compiled program, each member with its own key stream), checkpoints, evaluates and
exports. The environment and reward flags come from `blimpjax.envs.config.EnvConfig` (`train.common.sweep`);
the observation noise trains at 0.02 and the final evaluation flies the task's 0.05 (`--eval-obs-noise`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax
from jax.sharding import PartitionSpec as P

from blimpjax.envs.blimp import OBS_SIZE, BlimpEnv
from blimpjax.onboard import memory
from train.common import launch, rundir, sweep
from train.common.evaluate import curve_evaluator, finish_run
from train.common.launch import UsageError
from train.common.resume import resumed_config
from train.common.sharding import AXIS, compile_stack, on_env_axis, replicated, stack, to_host
from train.qrdqn import demos, explore, loop, planned, replay
from train.qrdqn.config import Args, QRDQNConfig, check_args, make_args
from train.qrdqn.losses import bootstrap_targets, large_margin_loss, quantile_huber_loss
from train.qrdqn.networks import Imitator, QuantileNetwork, greedy_action

# ----------------------------------------------------------------------------------------------
# The algorithm: make_train(config) -> (init, update, network). Pure functions of (env config, key).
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
    # the planner's demonstrations under this member's reward (train.qrdqn.demos), (rows,); None without
    demos: replay.Transition | None = None
    # the action the margin loss teaches on each demonstrated row: the planner's (its label on DAgger's)
    demo_labels: jax.Array | None = None
    # --demo-advisor-alpha: the imitation network's parameters and optimiser state; None without
    imitator: dict | None = None
    imitator_opt: optax.OptState | None = None
    # --planner-envs: the planner's carry for each device's first envs (train.qrdqn.planned); None without
    planner_carry: planned.PlannedEnvs | None = None


def make_train(
    config: QRDQNConfig,
    num_actions: int,
    num_devices: int = 1,
    flights: dict | None = None,
    planner: Any = None,
):
    """`init(env_config, key)` builds the whole (global) training state of one agent;
    `update(env_config, runner)` runs `log_every` iterations on one device's shard of it. `flights`:
    the planner's demonstration flights (`train.qrdqn.demos.load_or_fly`), or None. `planner`: the
    planner that flies the first `config.planner_envs` envs (`train.qrdqn.planned.for_training`), or None.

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
    # rows of each batch drawn from the demonstrations (each device its share), the rest from the replay
    demo_rows = explore.demo_rows(config) if flights is not None else 0
    local_demo_rows = demo_rows // num_devices
    # the margin loss's weight: a row's weight is this times its `taught` value
    margin_unit = config.teacher_margin if config.teacher_margin > 0 else 1.0
    # ADVISOR on the demonstrations: an imitation network's cross-entropy weighs their margin
    advisor = demo_rows > 0 and config.demo_advisor_alpha > 0
    imitator = Imitator(num_actions, config.hidden)
    planner_envs = config.planner_envs if planner is not None else 0
    imitator_optimiser = optax.adam(config.learning_rate, eps=config.adam_eps)

    def epsilon(env_steps):
        frac = jnp.clip(env_steps / decay_steps, 0.0, 1.0)
        return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)

    def init(env_config, key) -> RunnerState:
        env = BlimpEnv(env_config)
        key, k_net, k_env = jax.random.split(key, 3)
        params = network.init(k_net, jnp.zeros((1, size)))
        imitation = imitator.init(jax.random.fold_in(k_net, 1), jnp.zeros((1, size))) if advisor else None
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
            demos=None
            if flights is None
            else demos.transitions(
                env_config, flights, config.gamma, config.n_step, config.demo_radius_m, config.obs_stack
            ),
            demo_labels=None if flights is None else jnp.asarray(demos.labels(flights, config.demo_radius_m)),
            imitator=imitation,
            imitator_opt=None if imitation is None else imitator_optimiser.init(imitation),
            # every device keeps the carry of its first planner_envs envs (only device 0's fly: the
            # global first envs)
            planner_carry=None
            if planner is None
            else planned.init(num_devices * planner_envs, planner.settings.horizon),
        )

    def loss_fn(params, obs, action, target, taught, label):
        """The quantile loss on the `action` taken, the margin loss on `label` (the same action but on
        DAgger's rows, where the planner's label is not the action flown)."""
        quantiles = network.apply(params, obs)  # (B, A, N)
        taken = jnp.take_along_axis(quantiles, action[:, None, None], axis=1)[:, 0]
        taught_loss = (
            large_margin_loss(jnp.mean(quantiles, -1), label, taught) if explore.margin_on(config) else 0.0
        )
        # `taught` holds each row's margin weight over `margin_unit`: --teacher-margin on the teacher's rows,
        # --demo-margin on a demonstration's, times the decay's scale
        return quantile_huber_loss(taken, target, config.kappa) + margin_unit * taught_loss

    def iteration(env_config, runner: RunnerState, _):
        env = BlimpEnv(env_config)
        key, k_explore, k_random, k_sample = jax.random.split(runner.key, 4)
        offset = jax.lax.axis_index(AXIS) * n_local  # this device's first env
        mine = lambda x: jax.lax.dynamic_slice_in_dim(x, offset, n_local)  # noqa: E731
        state = runner.env_state
        q = network.apply(runner.params, runner.stack)
        eps, keys = epsilon(runner.env_steps), (k_explore, k_random, jax.random.fold_in(k_random, 1))
        scale = explore.teacher_scale(config, runner.env_steps)  # --teacher-decay
        # own: 1.0 for the envs the agent flies, 0.0 for the teacher's
        action, exploration, own = explore.act(
            greedy_action(q),
            runner.exploration,
            eps,
            keys,
            state,
            env_config,
            config,
            (n, num_actions),
            offset,
            mine,
            scale,
        )
        planned_envs = runner.planner_carry
        if planner is not None:  # the first planner_envs of the teacher's envs: the planner's actions
            by_planner, planned_envs = planned.act(planner, planned_envs, state, runner.env_steps // n)
            index = offset + jnp.arange(planner_envs)
            flies = (index < planner_envs) & (
                explore.flown_by_teacher(index, n, config.teacher_share * scale) > 0
            )
            action = action.at[:planner_envs].set(jnp.where(flies, by_planner, action[:planner_envs]))
        next_state = jax.vmap(env.step)(state, action)
        if planner is not None:
            planned_envs = planned.after_step(planned_envs, next_state.done[:planner_envs])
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
        gradient_steps = config.gradient_steps_per_iteration()
        batch_keys = jax.random.split(k_sample, gradient_steps)
        rows = config.batch_size - demo_rows
        slots, envs = jax.vmap(lambda k: replay.sample_rows(buffer, k, rows, n))(batch_keys)
        batches = jax.vmap(lambda s, e: replay.gather_rows(buffer, s, e, offset))(slots, envs)
        batches = jax.tree.map(
            lambda x: jax.lax.psum_scatter(x, AXIS, scatter_dimension=1, tiled=True), batches
        )
        # 1.0 on a row of the teacher's envs (with its margin weight, margin_unit)
        taught = explore.taught_rows(envs, config, n, num_devices, scale) * (config.teacher_margin > 0)
        taught = explore.taught_beyond_radius(taught, batches.obs, envs, config, num_devices)
        labels = batches.action  # what the margin loss teaches: the action taken, but on DAgger's rows
        if demo_rows:  # every device draws the same demonstration rows and keeps its share
            pick = jax.random.randint(
                jax.random.fold_in(k_sample, 1), (gradient_steps, demo_rows), 0, runner.demos.reward.shape[0]
            )
            local = local_demo_rows
            pick = jax.lax.dynamic_slice_in_dim(pick, jax.lax.axis_index(AXIS) * local, local, 1)
            shown = jax.tree.map(lambda x: x[pick], runner.demos)
            batches = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 1), batches, shown)
            labels = jnp.concatenate([labels, runner.demo_labels[pick]], 1)
            weight = scale * explore.demo_margin(config) / margin_unit
            taught = jnp.concatenate([taught, jnp.full((gradient_steps, local), weight)], 1)

        def keep(new, old):
            return jax.tree.map(lambda a, b: jnp.where(learning, a, b), new, old)

        def imitation_step(imitation, imitation_opt, obs, label, batch_taught):
            """ADVISOR: the demonstrated rows' (the batch's last `local_demo_rows`) margin times exp(-alpha *
            the imitation network's cross-entropy on the planner's action `label`), and one imitation step."""
            shown_obs, shown_label = obs[-local_demo_rows:], label[-local_demo_rows:]

            def cross_entropy(p):
                log_p = jax.nn.log_softmax(imitator.apply(p, shown_obs))
                per_row = -jnp.take_along_axis(log_p, shown_label[:, None], axis=1)[:, 0]
                return jnp.mean(per_row), per_row

            (_, per_row), grads = jax.value_and_grad(cross_entropy, has_aux=True)(imitation)
            grads = jax.lax.pmean(grads, AXIS)
            updates, new_opt = imitator_optimiser.update(grads, imitation_opt, imitation)
            weight = jnp.exp(-config.demo_advisor_alpha * per_row)
            batch_taught = batch_taught.at[-local_demo_rows:].multiply(weight)
            mean_weight = jax.lax.pmean(jnp.mean(weight), AXIS)
            new = optax.apply_updates(imitation, updates)
            return keep(new, imitation), keep(new_opt, imitation_opt), batch_taught, mean_weight

        def gradient_step(carry, xs):
            (params, opt_state, _, imitation, imitation_opt), (obs, action, target, batch_taught, label) = (
                carry,
                xs,
            )
            mean_weight = jnp.float32(1.0)
            if advisor:
                imitation, imitation_opt, batch_taught, mean_weight = imitation_step(
                    imitation, imitation_opt, obs, label, batch_taught
                )
            loss, grads = jax.value_and_grad(loss_fn)(params, obs, action, target, batch_taught, label)
            # the mean over devices' shares: the batch's
            loss, grads = jax.lax.pmean((loss, grads), AXIS)
            updates, new_opt_state = optimiser.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            new_carry = (
                keep(new_params, params),
                keep(new_opt_state, opt_state),
                loss,
                imitation,
                imitation_opt,
            )
            return new_carry, mean_weight

        start = (runner.params, runner.opt_state, runner.loss, runner.imitator, runner.imitator_opt)
        # the target network does not change within an iteration: every gradient step's targets in one
        # forward pass over all their rows (docs/performance.md#training-throughput)
        next_q = network.apply(runner.target_params, batches.next_obs)  # (gradient_steps, B, A, N)
        targets = bootstrap_targets(next_q, batches.reward, batches.discount)
        xs = (batches.obs, batches.action, targets, taught, labels)
        (params, opt_state, loss, imitation, imitation_opt), weights = jax.lax.scan(gradient_step, start, xs)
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
        if advisor:  # the demonstrations' mean margin weight, shown on the progress line
            stats["demo_weight"] = jnp.mean(weights)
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
            imitator=imitation,
            imitator_opt=imitation_opt,
            planner_carry=planned_envs,
        )
        return runner, stats

    def update(env_config, runner: RunnerState):
        """`log_every` iterations; returns the new state and the chunk's summed statistics."""
        runner, stats = jax.lax.scan(
            lambda r, x: iteration(env_config, r, x), runner, None, length=config.log_every
        )
        summary = {k: jnp.sum(v) if k in loop.CHUNK_SUMS else jnp.mean(v) for k, v in stats.items()}
        summary["epsilon"] = epsilon(runner.env_steps)
        # the divergence guard (train.qrdqn.loop.train_chunks)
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
        demos=replicated(abstract.demos),
        demo_labels=replicated(abstract.demo_labels),
        imitator=replicated(abstract.imitator),
        imitator_opt=replicated(abstract.imitator_opt),
        planner_carry=on_env_axis(abstract.planner_carry, 0),
    )


def compile_train(args: Args, devices: list, donate: bool = True):
    """`make_train` for the stack of a sweep's members, jitted, sharded over `devices`: `(start, chunk,
    network)`."""
    configs, algo = sweep.env_configs(args.env), explore.with_teacher_share(args.algo, args.env.preset)
    # flown once for every member: the flights do not depend on the reward
    flights = demos.for_training(configs[0], algo, args.run) if explore.has_demos(algo) else None
    planner = planned.for_training(configs[0], algo, len(devices)) if algo.planner_envs else None
    init, update, network = make_train(algo, configs[0].num_actions, len(devices), flights, planner)
    start, chunk = compile_stack(init, update, partition_specs, configs[0], devices, donate)
    return start, chunk, network


# ----------------------------------------------------------------------------------------------
# The run: progress, metrics.csv, checkpoints, evaluation, export (process 0 writes the files).
# ----------------------------------------------------------------------------------------------


def train(args: Args, devices: list) -> Path:
    """Train every member of the sweep, checkpoint, evaluate and export; returns the run directory."""
    resume = args.run.resume
    if resume is not None:
        run_dir = resume.resolve()
    else:
        run_dir = rundir.run_directory(args.run.name, "qrdqn", args.run.runs_dir, args.run.overwrite)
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
    act = lambda p: lambda obs: greedy_action(network.apply(p, obs))  # noqa: E731
    evaluate = None
    if args.run.num_evals:  # the exported weights (the target network's), on the host's default device
        r = args.run
        fly = curve_evaluator(act, stacked_config, r.seed, r.curve_episodes, r.eval_obs_noise, a.obs_stack)
        evaluate = lambda runner: fly(to_host(runner.target_params))  # noqa: E731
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
        evaluate,
        args.run.num_evals,
    )
    # process 0 alone writes the results and policies: the target network's averaged weights
    if jax.process_index() == 0:
        members_, weights = [(g, s, configs[g]) for g, s in members], to_host(runner.target_params)
        finish_run(run_dir, act, weights, members_, args.run, a, t0)
    return run_dir


# The flags that may change on --resume: a run is extended, re-evaluated or checkpointed differently.
CHANGEABLE_ON_RESUME = ("total_steps", "eval_episodes", "checkpoint_every")
# Flags that runs from before the teacher, its decay and the residual did not save.
OLDER_RUNS = {"teacher_share": 0.0, "teacher_margin": 0.0, "teacher_decay": 0.0, "residual": "none"}


def load_args(run_dir: Path, argv: list[str] | None = None, asked: Args | None = None) -> Args:
    """The Args a run was started with (its config.json), resuming into `run_dir`; with the command
    line `argv` parsed as `asked`, the flags that may change on resume taken from it (train.common.resume)."""
    if asked is None:
        args = make_args(**(OLDER_RUNS | rundir.read_config(run_dir)))
    else:
        args = resumed_config(
            run_dir, argv or [], asked, CHANGEABLE_ON_RESUME, sweep.ALIASES, make_args, OLDER_RUNS
        )
    return dataclasses.replace(args, run=dataclasses.replace(args.run, resume=run_dir))


def main(argv: list[str] | None = None) -> int:
    def body() -> None:
        argv_ = sys.argv[1:] if argv is None else argv
        args = launch.parse(Args, argv_)
        if args.run.resume is not None:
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
