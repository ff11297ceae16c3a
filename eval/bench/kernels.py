"""Timed kernels of `eval.bench` (kept apart so that the CLI can set XLA flags before jax loads)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from blimpjax import BlimpEnv, BlimpParams, EnvConfig, rest_state, step

_COMMAND = jnp.array([0.5, 0.5, 0.2, 0.0, 0.1, 0.1, 0.2, 0.2])


def _shard(tree, devices):
    mesh = Mesh(np.array(devices), ("blimps",))
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("blimps")))


def timed(fn, arg) -> Callable[[], float]:
    """`fn(*arg)` compiled and warmed up, as a function that runs it once more and returns its seconds."""
    jax.block_until_ready(fn(*arg))

    def once() -> float:
        start = time.perf_counter()
        jax.block_until_ready(fn(*arg))
        return time.perf_counter() - start

    return once


def _best_time(fn, arg, repeats: int):
    return best_seconds(timed(fn, arg), repeats)


def best_seconds(once: Callable[[], float], repeats: int) -> float:
    """The fastest of `repeats` runs of `once` (from `timed`)."""
    return min(once() for _ in range(repeats))


def alternate(runs: Sequence[Callable[[], float]], rounds: int) -> list[list[float]]:
    """Each of `runs` (from `timed`) once per round, in turn, for `rounds` rounds: seconds[round][run].

    Two programs timed in alternation see the same drift of a shared machine (a neighbour, the clock),
    so the ratio of their rates within a round wanders less than the ratio of two bests taken minutes
    apart."""
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    return [[run() for run in runs] for _ in range(rounds)]


def paired_ratio(rounds: list[list[float]], work: Sequence[float], over: int, under: int) -> dict[str, float]:
    """The rate of run `over` against run `under` (`work[i]` units per run of i) in each round of
    `alternate`: its median, minimum and maximum over the rounds."""
    ratios = sorted((work[over] / r[over]) / (work[under] / r[under]) for r in rounds)
    return {"median": float(np.median(ratios)), "min": ratios[0], "max": ratios[-1]}


def _batch(n: int):
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), BlimpParams())
    states = jax.vmap(lambda z: rest_state(jnp.stack([0.0, 0.0, z])))(jnp.full((n,), -50.0))
    commands = jnp.broadcast_to(_COMMAND, (n, 8))
    return params, states, commands


def physics_run(n: int, ticks: int, devices, **numerics: Any) -> Callable[[], float]:
    """`blimpjax.step` vmapped over n blimps, `lax.scan` over `ticks` ticks, batch sharded over devices,
    compiled (`timed`); `numerics` (integrator, substeps, hull_stations) go to `step`."""
    vstep = jax.vmap(functools.partial(step, **numerics), in_axes=(0, 0, 0, None))

    @jax.jit
    def run(params, states, commands):
        return jax.lax.scan(lambda s, _: (vstep(params, s, commands, 0.1), None), states, None, length=ticks)[
            0
        ]

    return timed(run, _shard(_batch(n), devices))


def physics_ticks_per_second(n: int, ticks: int, repeats: int, devices, **numerics: Any) -> float:
    """`physics_run`'s ticks per second, the best of `repeats` runs."""
    once = physics_run(n, ticks, devices, **numerics)
    return n * ticks / best_seconds(once, repeats)


def env_run(n: int, steps: int, devices, config: EnvConfig | None = None) -> Callable[[], float]:
    """`BlimpEnv.step` (paper preset, random actions) vmapped over n envs for `steps` steps, compiled
    (`timed`): `steps * config.ticks_per_step` physics ticks per env.

    The episode clocks are staggered as the trainers stagger them, so that episodes end (and the
    auto-reset starts new ones) at the rate they do in training: about n / 400 envs per step."""
    env = BlimpEnv(config or EnvConfig())
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    clocks = jax.random.randint(jax.random.PRNGKey(2), (n,), 0, env.config.episode_steps)
    states.info["steps"] = clocks.astype(states.info["steps"].dtype)

    @jax.jit
    def run(states, key):
        def body(s, k):
            action = jax.random.randint(k, (n,), 0, env.action_size)
            return jax.vmap(env.step)(s, action), None

        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    return timed(run, (_shard(states, devices), jax.random.PRNGKey(1)))


def flops_per_tick(n: int = 256, **numerics: Any) -> dict[str, float]:
    """XLA's cost analysis of one vmapped tick, per blimp (`numerics` as physics_ticks_per_second)."""
    vstep = jax.vmap(functools.partial(step, **numerics), in_axes=(0, 0, 0, None))
    compiled = jax.jit(vstep, static_argnums=3).lower(*_batch(n), 0.1).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return {
        k: float(cost.get(v, 0.0)) / n
        for k, v in (("flops", "flops"), ("transcendentals", "transcendentals"), ("bytes", "bytes accessed"))
    }


def machine_limits(devices, matmul_n: int = 2048, repeats: int = 5) -> dict[str, float]:
    """This machine's own ceilings through JAX on `devices` (one shard each, as the simulator runs):
    streaming bandwidth, `x <- a * x + b` in place over 256 MB per device (memory) and over 4 MB per
    device (cache), read and write counted; and the fp32 matmul rate (one `matmul_n`-square product per
    device)."""
    k = len(devices)

    def stream(megabytes: int, passes: int) -> float:
        x = _shard(jnp.ones((k, megabytes * 2**20 // 4), jnp.float32), devices)
        # passes in one program: the buffer is allocated once, so no page is faulted in while timed
        run = jax.jit(lambda x: jax.lax.fori_loop(0, passes, lambda _, x: 1.0001 * x + 1.0, x))
        return 2 * passes * x.size * 4 / _best_time(run, (x,), repeats) / 1e9

    a = _shard(jnp.ones((k, matmul_n, matmul_n), jnp.float32), devices)
    matmul_s = _best_time(jax.jit(lambda a: jnp.einsum("kij,kjl->kil", a, a)), (a,), repeats)
    return {
        "stream_memory_gb_per_s": stream(256, 8),
        "stream_cache_gb_per_s": stream(4, 256),
        "matmul_gflop_per_s": 2 * k * matmul_n**3 / matmul_s / 1e9,
    }
