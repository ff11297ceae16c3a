"""The trainers' evaluation: a greedy (or deterministic) policy on fresh random-target episodes.

Both trainers report it in results.json (train.ppo also at every evaluation of its learning
curve), so their numbers compare directly. The flight is `blimpjax.envs.rollout.rollout`: the env's
own step, noise and reward, the same code `eval.score.tasks` flies.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.control.controllers import ActionController

# brax's State, imported without its start-up noise
from blimpjax.envs.blimp import BlimpEnv, State, held_window_steps
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.rollout import rollout
from blimpjax.onboard.loop import actuation_record


def as_controller(
    act: Callable[[jax.Array], jax.Array] | Any, env_config: EnvConfig, obs_stack: int = 1
) -> Any:
    """A tick controller (the PID, the planner) as it is; a policy `act(obs) -> action` flown in the env's
    actions (`ActionController`), reading the stack of its last `obs_stack` observations and actions."""
    return act if hasattr(act, "tick") else ActionController(act, env_config, obs_stack=obs_stack)


def episode_starts(env: BlimpEnv, key: jax.Array, episodes: int, first: int | None = None) -> State:
    """The first states of the evaluation's `episodes` episodes from `key` (the first `first` of them)."""
    keys = jax.random.split(key, episodes)
    return jax.vmap(env.reset)(keys if first is None else keys[:first])


def task_episodes(env_config: EnvConfig) -> EnvConfig:
    """`env_config` for an evaluation: no auto-reset, and the task's episodes (none starts on its target,
    whatever share of them a policy trained with: `on_target_share` 0)."""
    on_target_share = jnp.zeros_like(jnp.asarray(env_config.on_target_share))
    return env_config.replace(auto_reset=False, on_target_share=on_target_share)


def evaluate_policy(
    act: Callable[[jax.Array], jax.Array] | Any,
    env_config: EnvConfig,
    key: jax.Array,
    episodes: int,
    start: State | None = None,
    obs_stack: int = 1,
) -> dict:
    """Any policy `act(obs (10,)) -> action`, or a tick controller (`PIDController`), on `episodes`
    fresh random-target episodes (noise as configured), or on the batch of first states `start`
    (`BlimpEnv.start`) when given. A policy with memory reads the stack of its last `obs_stack`
    observations and actions (`blimpjax.onboard.memory`) instead of one observation.

    The episodes are the task's: none starts on its target (`on_target_share` 0). An episode lasts
    until its first `done` (no auto-reset). Returns the success rate, mean
    return, mean |altitude error| while flying, crash rate, and per episode whether it reached
    the target and the target's altitude.
    """
    env = BlimpEnv(task_episodes(env_config))
    controller = as_controller(act, env.config, obs_stack)
    if start is None:
        start = episode_starts(env, key, episodes)

    def record(state, extra, alive):
        crashed = alive * state.metrics["crashed"]
        flown = alive - crashed
        m = state.metrics
        return (
            m["reward_success"] * flown,
            state.reward * alive,
            jnp.abs(m["altitude_error_m"]) * flown,
            flown,
            crashed,
        )

    fly = jax.vmap(lambda state: rollout(env, controller, state, env_config.episode_steps, record)[1])
    inside, reward, altitude_error, flown, crashed = fly(start)  # each (episodes, steps)
    reached = jnp.max(inside, axis=1)
    step_s = env.config.ticks_per_step * env.config.dt
    # the end of the first step that ended inside the sphere (inf where none did)
    reach_s = jnp.where(reached > 0, (jnp.argmax(inside > 0, axis=1) + 1) * step_s, jnp.inf)
    hold_steps = held_window_steps(env.config)
    # as the env's metrics["episode_held"]
    held = jnp.sum(inside[:, -hold_steps:], axis=1) / hold_steps
    return {
        "success_rate": jnp.mean(reached),
        "held_rate": jnp.mean(held),
        "return_mean": jnp.mean(jnp.sum(reward, axis=1)),
        # mean |error| while flying
        "altitude_error_m": jnp.sum(altitude_error) / jnp.maximum(jnp.sum(flown), 1.0),
        "crash_rate": jnp.mean(jnp.sum(crashed, axis=1)),
        "reached": reached,  # per episode, with the target's altitude: where the policy fails
        "held": held,
        "reach_time_s": reach_s,
        "target_altitude_m": -start.info["target_ned"][:, 2],
    }


def curve_evaluator(
    act: Callable[[Any], Callable[[jax.Array], jax.Array]],
    stacked_config: EnvConfig,
    seed: int,
    episodes: int,
    obs_noise_std: float,
    obs_stack: int = 1,
) -> Callable[[Any], dict[str, jax.Array]]:
    """The learning curve's greedy evaluation (train.qrdqn --num-evals): `evaluate(params)` flies every
    member's `act(params_i)` at once, in its own env config of `stacked_config` (stacked along the
    members) at `obs_noise_std`, on the same `episodes` episodes each time (drawn from the final
    evaluation's key, `PRNGKey(10000 + seed)`). Returns per member its `success_rate` and `held_rate`."""
    config = stacked_config.replace(obs_noise_std=jnp.full_like(stacked_config.obs_noise_std, obs_noise_std))
    key = jax.random.PRNGKey(10_000 + seed)

    def one(params, env_config):
        metrics = evaluate_policy(act(params), env_config, key, episodes, obs_stack=obs_stack)
        return {k: metrics[k] for k in ("success_rate", "held_rate")}

    fly = jax.jit(jax.vmap(one))
    return lambda params: fly(params, config)


def eval_chunks(num_evals: int, num_chunks: int) -> list[int]:
    """The chunks (1-based) after which --num-evals evaluates: evenly spaced, the last after the last
    chunk, at most one per chunk."""
    return sorted({max(1, round(k * num_chunks / num_evals)) for k in range(1, num_evals + 1)})


def altitude_bands(altitude_m: np.ndarray, band_m: float = 25.0) -> dict[str, np.ndarray]:
    """The episodes of each band of target altitude that holds any ("0-25": a boolean mask, ...)."""
    bands = {}
    for low in np.arange(0.0, float(np.max(altitude_m)) + band_m, band_m):
        inside = (altitude_m >= low) & (altitude_m < low + band_m)
        if inside.any():
            bands[f"{low:.0f}-{low + band_m:.0f}"] = inside
    return bands


def success_by_altitude(
    reached: np.ndarray, altitude_m: np.ndarray, band_m: float = 25.0
) -> dict[str, float]:
    """The mean of a per-episode rate (reached, held) per band of target altitude ("0-25": ...)."""
    return {
        band: round(float(np.mean(reached[inside])), 4)
        for band, inside in altitude_bands(altitude_m, band_m).items()
    }


def result_row(metrics: dict) -> dict:
    """results.json's numbers of one evaluation: every scalar, the success and held rate per
    target-altitude band, and the median time to reach the target of the episodes that reached it, in
    all and per band (None where none did)."""
    metrics = dict(metrics)
    reached, altitude = np.asarray(metrics.pop("reached")), np.asarray(metrics.pop("target_altitude_m"))
    held = np.asarray(metrics.pop("held"))
    reach_s = np.asarray(metrics.pop("reach_time_s"))
    row = {k: float(v) for k, v in metrics.items()}
    row["success_by_target_altitude"] = success_by_altitude(reached, altitude)
    row["held_by_target_altitude"] = success_by_altitude(held, altitude)
    row["median_reach_time_s"] = median_reach_time(reach_s)
    row["median_reach_time_by_target_altitude_s"] = {
        band: median_reach_time(reach_s[inside]) for band, inside in altitude_bands(altitude).items()
    }
    return row


def median_reach_time(reach_s: np.ndarray) -> float | None:
    """The median of the finite times (the episodes that reached their target), None where none is."""
    finite = reach_s[np.isfinite(reach_s)]
    return round(float(np.median(finite)), 2) if finite.size else None


def print_bands(member: int | None, row: dict, reach_times: bool = False) -> None:
    """The success rate per band of target altitude, and with `reach_times` the median time to reach."""
    who = "" if member is None else f"member {member} "
    if "success_by_target_altitude" in row:
        bands = "  ".join(f"{k} m {v:.0%}" for k, v in row["success_by_target_altitude"].items())
        print(f"{who}success by target altitude: {bands}")
    if reach_times and row.get("median_reach_time_by_target_altitude_s"):
        times = row["median_reach_time_by_target_altitude_s"].items()
        bands = "  ".join(f"{k} m " + ("-" if v is None else f"{v:.0f} s") for k, v in times)
        print(f"{who}median time to reach, by target altitude: {bands}")


def print_table(results: list[dict], names: list[str]) -> None:
    """results.json's members as a table: the swept fields `names`, the seed and the evaluation."""
    print(
        "".join(f"{f:>13}" for f in names)
        + f"{'seed':>6}{'success':>9}{'held':>7}{'return':>10}{'|alt err| m':>13}{'crashes':>9}"
    )
    nan = float("nan")
    for r in results:
        cells = "".join(f"{r['config'][f]:>13g}" for f in names)
        print(
            f"{cells}{r['seed']:>6}{r.get('success_rate', nan):>9.3f}{r.get('held_rate', nan):>7.3f}"
            f"{r.get('return_mean', nan):>10.2f}{r.get('altitude_error_m', nan):>13.1f}"
            f"{r.get('crash_rate', nan):>9.3f}"
        )
    for r in results:
        print_bands(r["member"], r)
    for r in results:
        member, first = r["member"] if len(results) > 1 else None, r.get("greedy_success_first")
        print_first_reached(member, first, "training time, evaluations excluded")


def print_first_reached(member: int | None, first: dict | None, clock: str = "training time") -> None:
    """One line: where the greedy curve first reached each success threshold (`logs.first_reached`),
    in env steps and in seconds of `clock` (the hit's `training_s` where it has one, else `wall_s`)."""
    if not first:
        return
    cells = []
    for threshold, hit in first.items():
        if hit is None:
            cells.append(f"{float(threshold):.0%} not reached")
        else:
            seconds = hit.get("training_s", hit["wall_s"])
            cells.append(f"{float(threshold):.0%} at {hit['env_steps'] / 1e6:.1f} M steps, {seconds:.0f} s")
    who = "" if member is None else f"member {member} "
    print(f"{who}greedy success first reached: {'; '.join(cells)} ({clock})")


def finish_run(run_dir, act, params, members: list, run: Any, algo: Any, t0: float) -> None:
    """The end of a QR-DQN run: evaluate (`act(params) -> policy` on inputs of `algo.obs_stack`
    observations, `blimpjax.onboard.memory`, read by the network's `algo.core`; `algo` the run's
    `QRDQNConfig`, `run` its `RunConfig`: seed, eval_episodes, eval_obs_noise) and export every member (grid
    point, seed offset, env config) of the stacked `params`; write results.json, the TensorBoard HParams,
    the table and the learning curve."""
    from train.common import logs, rundir, sweep
    from train.common.plots import plot_learning_curve
    from train.common.policy_file import export_policy

    results, seed, episodes = [], run.seed, run.eval_episodes
    eval_key = jax.random.PRNGKey(10_000 + seed)
    # One compilation for every member: their configs differ only in array leaves.
    evaluate = jax.jit(lambda p, c, k: evaluate_policy(act(p), c, k, episodes, obs_stack=algo.obs_stack))
    for i, (_, s, config) in enumerate(members):
        mine = jax.tree.map(lambda x, i=i: x[i], params)
        point = sweep.point_values(config)
        row = {"member": i, "config": point, "seed": seed + s}
        if episodes:  # under the task's observation noise, whatever the member trained with
            row |= result_row(evaluate(mine, config.replace(obs_noise_std=run.eval_obs_noise), eval_key))
        name = "policy.npz" if len(members) == 1 else f"policy-{i}.npz"
        export_policy(
            run_dir / name,
            mine,
            config.preset,
            algo.num_quantiles,
            point,
            algo.obs_stack,
            algo.core,
            actuation_record(config),
        )
        results.append(row)
    curve = logs.read_rows(run_dir)
    for row in results:
        mine = [r for r in curve if int(r["member"]) == row["member"]]
        if any(r.get("greedy_success_rate") for r in mine):
            row["greedy_success_first"] = logs.first_reached(mine, "greedy_success_rate")
    summary = {
        "wall_s": time.perf_counter() - t0,
        "eval_obs_noise_std": run.eval_obs_noise,
        "members": results,
    }
    rundir.write_json(run_dir / "results.json", summary)
    logs.write_hparams(run_dir, results)
    print_table(results, sweep.varying([r["config"] for r in results]))
    print(f"learning curve: {plot_learning_curve(run_dir)}")
