"""Training throughput of `train.qrdqn` (env steps per second, learning included) per num_envs.

Run by `python -m eval.bench` in a subprocess, so that it sees JAX exactly as the main job
does, with the devices it asks for. Prints one JSON line per size.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from typing import Any


def _chunk_run(args: Any, used: list) -> tuple[float, Callable[[], float], Callable[[], Any]]:
    """The compiling first chunk's seconds, a function that times one more chunk (seconds), and one that
    gives the last chunk's summary."""
    import jax

    from train.common import sweep
    from train.common.sharding import stack
    from train.qrdqn.trainer import compile_train

    init, update, _ = compile_train(args, used)
    configs = stack(sweep.env_configs(args.env)[:1])
    state = {"runner": init(configs, jax.random.PRNGKey(0)[None])}

    def once() -> float:
        start = time.perf_counter()
        state["runner"], state["summary"] = update(configs, state["runner"])
        jax.block_until_ready(state["summary"])
        return time.perf_counter() - start

    compile_s = once()  # compile and fill the replay buffer a little
    return compile_s, once, lambda: state["summary"]


def training_steps_per_second(
    num_envs: int, iterations: int, devices: int = 0, profile: bool = True, repeats: int = 5, **flags: Any
) -> dict:
    """The main job's defaults at `num_envs` (and any other `flags`, e.g. batch_size), learning
    from the first iteration, over `devices` devices.

    With `profile`, the same process also times, on the same devices: the env alone (`BlimpEnv.step`
    with random actions, `eval.bench.kernels`), and the iteration without its gradient steps (acting, the
    teacher, the env, the replay insert and the batch gather); the rest of an iteration is the
    gradient steps. The programs run in turn, one chunk each a round, for `repeats` rounds
    (`eval.bench.kernels.alternate`): each figure is its best round, training / env the median of the
    rounds' own ratios."""
    import dataclasses

    import jax.numpy as jnp

    from train.common import launch
    from train.qrdqn.trainer import make_args

    args = make_args(
        num_envs=num_envs,
        log_every=iterations,
        learning_starts=0,
        total_steps=num_envs * iterations,
        devices=devices,
        **flags,
    )
    used = launch.select_devices(devices, {"num-envs": num_envs, "batch-size": args.batch_size})
    compile_s, train_once, summary = _chunk_run(args, used)
    runs = [train_once]
    if profile:
        from eval.bench.kernels import env_run
        from train.common import sweep

        config = sweep.env_configs(args.env)[0]
        runs.append(env_run(num_envs, iterations, used, config))
        # no gradient step: what is left is the actor's side of an iteration
        actor = dataclasses.replace(args, algo=dataclasses.replace(args.algo, gradient_steps=0))
        runs.append(_chunk_run(actor, used)[1])
    from eval.bench.kernels import alternate, paired_ratio

    rounds = alternate(runs, repeats)
    seconds = min(r[0] for r in rounds)
    g = args.algo.gradient_steps_per_iteration()
    row = {
        "num_envs": num_envs,
        "devices": len(used),
        "gradient_steps": g,
        "batch_size": args.batch_size,
        "replay_ratio": g * args.batch_size / num_envs,
        "n_step": args.n_step,
        "env_steps_per_s": num_envs * iterations / seconds,
        "gradient_steps_per_s": g * iterations / seconds,
        "first_chunk_s": compile_s,
        "rounds": repeats,
        "loss_finite": bool(jnp.all(jnp.isfinite(summary()["loss"]))),
    }
    if not profile:
        return row
    env_s, actor_s = min(r[1] for r in rounds), min(r[2] for r in rounds)
    # both count env steps: iterations x num_envs each
    paired = paired_ratio(rounds, [num_envs * iterations] * 3, over=0, under=1)
    return row | {
        "env_alone_steps_per_s": num_envs * iterations / env_s,
        "training_over_env": paired["median"],
        "training_over_env_rounds": paired,
        "training_over_env_of_bests": env_s / seconds,
        "iteration_ms": 1e3 * seconds / iterations,
        "actor_ms": 1e3 * actor_s / iterations,
        "env_alone_ms": 1e3 * env_s / iterations,
        "gradient_steps_ms": 1e3 * (seconds - actor_s) / iterations,
    }


def _value(text: str) -> int | float | str:
    """A FLAG=VALUE value as the int, float or string it spells."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


USAGE = """usage: python -m eval.bench.training ITERATIONS DEVICES NUM_ENVS... [FLAG=VALUE...]

Training env steps per second of the main job's program at each NUM_ENVS (DEVICES 0: all JAX sees),
one JSON line each; FLAG=VALUE sets a QRDQNConfig field, e.g.
    python -m eval.bench.training 20 1 4096 batch_size=1024 learning_rate=6e-4"""


def _parse(argv: list[str]) -> tuple[int, int, list[int], dict]:
    try:
        iterations, devices = int(argv[0]), int(argv[1])
        sizes = [int(a) for a in argv[2:] if "=" not in a]
    except (IndexError, ValueError):
        raise SystemExit(f"error: ITERATIONS, DEVICES and NUM_ENVS are integers\n{USAGE}") from None
    if not sizes:
        raise SystemExit(f"error: give at least one NUM_ENVS\n{USAGE}")
    return (
        iterations,
        devices,
        sizes,
        {k: _value(v) for k, v in (a.split("=", 1) for a in argv[2:] if "=" in a)},
    )


if __name__ == "__main__":
    if sys.argv[1:] in (["-h"], ["--help"]):
        print(USAGE)
        sys.exit(0)
    iterations, devices, sizes, flags = _parse(sys.argv[1:])
    from train.common.launch import force_host_devices

    force_host_devices(devices)
    for n in sizes:
        print(json.dumps(training_steps_per_second(n, iterations, devices, **flags)), flush=True)
