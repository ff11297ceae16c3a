"""The seconds before the first result: JAX's tracing and lowering and XLA's compile of the programs a
user waits on.

    python -m eval.bench.startup [--num-envs 4096] [--json OUT]

Each program runs once, in a fresh process of its own (nothing traced or compiled before it, no
persistent compilation cache), at XLA's default flags, and JAX's own events (`jax.monitoring`) time
its stages:

- `env_step`: `BlimpEnv.step` (paper preset) vmapped over `--num-envs` envs, one call;
- `task_flight`: `eval.score.tasks.fly_task`, the paper preset's PID on the square for 60 s;
- `training_start` and `training_chunk`: `train.qrdqn`'s defaults at `--num-envs` (the main job), its
  initial state and its first chunk of `--log-every` iterations (the chunk's wall time includes running it).

Prints one JSON object: per program, `trace_s`, `lower_s`, `compile_s` and `wall_s`.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

from eval.bench.fresh import machine, run_case
from train.common.launch import UsageError, parse, run_cli
from train.common.rundir import write_json

# JAX's events for the stages of building a program, and the name each is reported by
STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
}


@dataclasses.dataclass
class Args:
    """Time the tracing, lowering and compiling of the programs a user waits on."""

    num_envs: int = 4096
    """Envs of the env step and of the training programs."""
    log_every: int = 50
    """Iterations of the training chunk (the main job's --log-every)."""
    only: str | None = None
    """One program, in this process (what each subprocess runs): env_step, task_flight, training."""
    json: Path | None = None
    """Write the results here as JSON."""


def stages(fn: Callable[[], object]) -> dict[str, float]:
    """`fn()` run to completion: the seconds JAX spent tracing, lowering and compiling in it, and its wall
    time."""
    import jax

    seconds: collections.Counter = collections.Counter()

    def listen(event: str, duration: float, **_) -> None:
        if event in STAGES:
            seconds[STAGES[event]] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)
    start = time.perf_counter()
    try:
        jax.block_until_ready(fn())
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return {**{name: seconds[name] for name in STAGES.values()}, "wall_s": time.perf_counter() - start}


def _env_step(args: Args) -> dict:
    import jax

    from blimpjax.envs.blimp import BlimpEnv
    from blimpjax.envs.config import make_config

    env = BlimpEnv(make_config("paper"))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.num_envs))
    actions = jax.numpy.zeros(args.num_envs, jax.numpy.int32)
    jax.block_until_ready(states)
    return {"env_step": stages(lambda: jax.jit(jax.vmap(env.step))(states, actions))}


def _task_flight(args: Args) -> dict:
    from eval.score.tasks import SQUARE, Condition, fly_task, make_controllers

    (pid,) = make_controllers(("pid",), noise=True)
    flight = lambda: fly_task(pid, SQUARE, [Condition()], seed=0, duration_s=60.0)[0]["time_s"]  # noqa: E731
    return {"task_flight": stages(flight)}


def _training(args: Args) -> dict:
    import jax

    from train.common import sweep
    from train.common.sharding import stack
    from train.qrdqn.trainer import compile_train, make_args

    train_args = make_args(num_envs=args.num_envs, log_every=args.log_every, eval_episodes=0)
    start, chunk, _ = compile_train(train_args, jax.devices()[:1])
    configs = stack([sweep.env_configs(train_args.env)[0]])
    keys = jax.numpy.stack([jax.random.PRNGKey(0)])
    started = {}

    def begin():
        started["runner"] = start(configs, keys)
        return started["runner"]

    out = {"training_start": stages(begin)}
    out["training_chunk"] = stages(lambda: chunk(configs, started["runner"]))
    return out


_ONE = {"env_step": _env_step, "task_flight": _task_flight, "training": _training}


def _uncached_env() -> dict[str, str]:
    """This process's environment without JAX's persistent compilation cache (a caller's
    JAX_COMPILATION_CACHE_DIR would let a program be read back instead of compiled)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    return env | {"JAX_ENABLE_COMPILATION_CACHE": "false"}


def benchmark(args: Args) -> dict:
    if args.num_envs < 1 or args.log_every < 1:
        raise UsageError("--num-envs and --log-every must be >= 1")
    if args.only is not None:
        if args.only not in _ONE:
            raise UsageError(f"--only must be one of {tuple(_ONE)}, got {args.only!r}")
        print(json.dumps(_ONE[args.only](args)))
        return {}
    result = {**machine(), "num_envs": args.num_envs}
    flags = ["--num-envs", str(args.num_envs), "--log-every", str(args.log_every)]
    for name in _ONE:
        for program, seconds in run_case("eval.bench.startup", name, flags, _uncached_env()).items():
            result[program] = {stage: round(value, 2) for stage, value in seconds.items()}
    print(json.dumps(result, indent=2))
    if args.json is not None:
        write_json(args.json, result)
    return result


def main(argv: list[str] | None = None) -> int:
    """`python -m eval.bench.startup`."""
    return run_cli(lambda: benchmark(parse(Args, argv)))


if __name__ == "__main__":
    raise SystemExit(main())
