"""Training throughput of `train.qrdqn` (env steps per second, learning included) per num_envs.

Run by `python -m eval.bench` in a subprocess, so that it sees JAX exactly as the main job
does, with the devices it asks for. Prints one JSON line per size.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any


def training_steps_per_second(num_envs: int, iterations: int, devices: int = 0, **flags: Any) -> dict:
    """The main job's defaults at `num_envs` (and any other `flags`, e.g. batch_size), learning
    from the first iteration, over `devices` devices."""
    import jax
    import jax.numpy as jnp

    from train import launch, sweep
    from train.qrdqn import compile_train, make_args
    from train.sharding import stack

    args = make_args(
        num_envs=num_envs,
        log_every=iterations,
        learning_starts=0,
        total_steps=num_envs * iterations,
        devices=devices,
        **flags,
    )
    used = launch.select_devices(devices, {"num-envs": num_envs, "batch-size": args.batch_size})
    init, update, _ = compile_train(args, used)
    configs = stack(sweep.env_configs(args.env)[:1])
    runner = init(configs, jax.random.PRNGKey(0)[None])
    start = time.perf_counter()
    runner, summary = update(configs, runner)  # compile and fill the replay buffer a little
    jax.block_until_ready(summary)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    runner, summary = update(configs, runner)
    jax.block_until_ready(summary)
    seconds = time.perf_counter() - start
    g = args.algo.gradient_steps_per_iteration()
    return {
        "num_envs": num_envs,
        "devices": len(used),
        "gradient_steps": g,
        "batch_size": args.batch_size,
        "replay_ratio": g * args.batch_size / num_envs,
        "n_step": args.n_step,
        "env_steps_per_s": num_envs * iterations / seconds,
        "gradient_steps_per_s": g * iterations / seconds,
        "first_chunk_s": compile_s,
        "loss_finite": bool(jnp.all(jnp.isfinite(summary["loss"]))),
    }


def _value(text: str) -> int | float | str:
    """A FLAG=VALUE value as the int, float or string it spells."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


if __name__ == "__main__":
    # python -m eval.bench_train ITERATIONS DEVICES NUM_ENVS... [FLAG=VALUE...]  (DEVICES 0: all JAX sees)
    # e.g. python -m eval.bench_train 20 1 4096 batch_size=1024 learning_rate=6e-4
    iterations, devices = int(sys.argv[1]), int(sys.argv[2])
    sizes = [int(a) for a in sys.argv[3:] if "=" not in a]
    flags = {k: _value(v) for k, v in (a.split("=", 1) for a in sys.argv[3:] if "=" in a)}
    from train.launch import force_host_devices

    force_host_devices(devices)
    for n in sizes:
        print(json.dumps(training_steps_per_second(n, iterations, devices, **flags)), flush=True)
