"""Training throughput of `train.qrdqn` (env steps per second, learning included) per num_envs.

Run by `python -m eval.bench` in a subprocess, so that it sees JAX exactly as the main job
does (the simulator benchmark splits the CPU into one host device per core; the trainer does
not). Prints one JSON line per size.
"""

from __future__ import annotations

import json
import sys
import time


def training_steps_per_second(num_envs: int, iterations: int) -> dict:
    import jax
    import jax.numpy as jnp

    from train.qrdqn import Args, env_configs, gradient_steps, make_train

    # The main job's defaults, learning from the first iteration, `iterations` per compiled chunk.
    args = Args(num_envs=num_envs, log_every=iterations, learning_starts=0, total_steps=num_envs * iterations)
    init, update, _ = make_train(args)
    config = env_configs(args)[0]
    runner = jax.jit(init)(config, jax.random.PRNGKey(0))
    step = jax.jit(update, donate_argnums=1)
    start = time.perf_counter()
    runner, summary = step(config, runner)  # compile and fill the replay buffer a little
    jax.block_until_ready(summary)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    runner, summary = step(config, runner)
    jax.block_until_ready(summary)
    seconds = time.perf_counter() - start
    g = gradient_steps(args)
    return {
        "num_envs": num_envs,
        "gradient_steps": g,
        "batch_size": args.batch_size,
        "replay_ratio": g * args.batch_size / num_envs,
        "n_step": args.n_step,
        "env_steps_per_s": num_envs * iterations / seconds,
        "gradient_steps_per_s": g * iterations / seconds,
        "first_chunk_s": compile_s,
        "loss_finite": bool(jnp.isfinite(summary["loss"])),
    }


if __name__ == "__main__":
    iterations = int(sys.argv[1])
    for n in map(int, sys.argv[2:]):
        print(json.dumps(training_steps_per_second(n, iterations)), flush=True)
