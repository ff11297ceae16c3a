"""What the env step's random draws cost: env steps per second under each of JAX's PRNG implementations, and
with the step's normal draws replaced by zeros (the most that any cheaper noise could save).

    python -m eval.bench.noise [--num-envs 4096] [--steps 100] [--repeats 5] [--json OUT]

Each case runs in a fresh process of its own (JAX reads `JAX_DEFAULT_PRNG_IMPL` when it starts): the
paper preset's `BlimpEnv.step` vmapped over `--num-envs` envs, `--steps` steps in one `lax.scan`, the best
of `--repeats` runs after a first (compiling) one. The cases:

- `threefry2x32`: JAX's default, the env's as shipped;
- `rbg`, `unsafe_rbg`: XLA's RngBitGenerator for the bits (`unsafe_rbg` also for splitting keys);
- `no_draws`: threefry, with `jax.random.normal` returning zeros while the step is traced. XLA then
  folds some of the noise's arithmetic too (what adds a literal zero), so this bounds from above what
  any cheaper noise could save;
- `draws_alone`: threefry, the step's draws without the step: its key split and its normal draws (the
  preset's actuators and gusts of every tick, and the observation) for every env, the same layout and
  steps. Its rate over the env's is the share of a step that the draws take.

Prints one JSON object: the CPU, per case its env steps/s and its ratio to `threefry2x32`'s, and
`draws_share_of_step`: the env's rate over the draws' alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from eval.bench.fresh import machine, run_case
from train.common.launch import UsageError, parse, run_cli
from train.common.rundir import write_json

CASES = ("threefry2x32", "rbg", "unsafe_rbg", "no_draws", "draws_alone")


@dataclasses.dataclass
class Args:
    """Env steps/s under each PRNG implementation and without the normal draws."""

    num_envs: int = 4096
    """Envs stepped at once."""
    steps: int = 100
    """Env steps per timed run (one lax.scan)."""
    repeats: int = 5
    """Timed runs per case, after one that compiles; the best is reported."""
    only: str | None = None
    """One case, in this process (what each subprocess runs): one of CASES."""
    json: Path | None = None
    """Write the results here as JSON."""


def steps_per_second(num_envs: int, steps: int, repeats: int, draws: bool = True) -> float:
    """The paper preset's vmapped env step, `steps` steps in a scan: the best env steps/s of `repeats` runs,
    under this process's PRNG implementation; `draws=False` traces it with zeros for `jax.random.normal`."""
    import jax
    import jax.numpy as jnp

    from blimpjax.envs.blimp import BlimpEnv
    from blimpjax.envs.config import make_config

    env = BlimpEnv(make_config("paper", reward="task"))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    # every action in turn, so that each env flies
    every = jnp.arange(num_envs, dtype=jnp.int32) % env.config.num_actions
    actions = jnp.broadcast_to(every, (steps, num_envs))

    def body(state, action):
        state = jax.vmap(env.step)(state, action)
        return state, state.reward.sum()

    program = jax.jit(lambda s: jax.lax.scan(body, s, actions))
    normal = jax.random.normal
    if not draws:
        jax.random.normal = lambda key, shape=(), dtype=jnp.float32: jnp.zeros(shape, dtype)
    try:
        jax.block_until_ready(program(states))  # traced (with the zeros, where asked) and compiled
    finally:
        jax.random.normal = normal
    return num_envs * steps / _best_seconds(lambda: program(states), repeats)


def _best_seconds(run: Callable[[], Any], repeats: int) -> float:
    """The least wall time of `repeats` runs of `run` (a compiled program's call), each waited for."""
    import jax

    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run())
        best = min(best, time.perf_counter() - start)
    return best


def draws_per_second(num_envs: int, steps: int, repeats: int) -> float:
    """The paper preset's step's draws alone, as `BlimpEnv.step` makes them (a key split in three, one
    normal vector of the ticks' actuators and gusts and the observation), vmapped over `num_envs` keys,
    `steps` steps in a scan: the best "env steps"/s of `repeats` runs."""
    import jax

    from blimpjax.envs.config import make_config
    from blimpjax.onboard.layout import OBS_SIZE
    from blimpjax.physics.dynamics import NUM_ACTUATORS

    config = make_config("paper", reward="task")
    size = config.ticks_per_step * (NUM_ACTUATORS + 3) + OBS_SIZE

    def one(key):
        key, k_noise, _ = jax.random.split(key, 3)
        return key, jax.random.normal(k_noise, (size,)).sum()

    def body(keys, _):
        keys, total = jax.vmap(one)(keys)
        return keys, total.sum()

    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    program = jax.jit(lambda k: jax.lax.scan(body, k, None, length=steps))
    jax.block_until_ready(program(keys))  # compiled
    return num_envs * steps / _best_seconds(lambda: program(keys), repeats)


def _check(args: Args) -> None:
    if args.num_envs < 1 or args.steps < 1 or args.repeats < 1:
        raise UsageError("--num-envs, --steps and --repeats must be >= 1")
    if args.only is not None and args.only not in CASES:
        raise UsageError(f"--only must be one of {CASES}, got {args.only!r}")


def benchmark(args: Args) -> dict:
    _check(args)
    if args.only is not None:
        if args.only == "draws_alone":
            rate = draws_per_second(args.num_envs, args.steps, args.repeats)
        else:
            rate = steps_per_second(args.num_envs, args.steps, args.repeats, draws=args.only != "no_draws")
        print(json.dumps({"steps_per_s": rate}))
        return {}
    result: dict = {**machine(), "num_envs": args.num_envs}
    flags = ["--num-envs", str(args.num_envs), "--steps", str(args.steps), "--repeats", str(args.repeats)]
    for case in CASES:
        impl = case if case in ("rbg", "unsafe_rbg") else "threefry2x32"
        env = {**os.environ, "JAX_DEFAULT_PRNG_IMPL": impl}
        print(f"{case} ...", file=sys.stderr, flush=True)
        result[case] = {"steps_per_s": round(run_case("eval.bench.noise", case, flags, env)["steps_per_s"])}
    threefry = result["threefry2x32"]["steps_per_s"]
    for case in CASES:
        result[case]["over_threefry"] = round(result[case]["steps_per_s"] / threefry, 3)
    # the time a step's draws take, as a share of the env step's time
    result["draws_share_of_step"] = round(threefry / result["draws_alone"]["steps_per_s"], 3)
    print(json.dumps(result, indent=2))
    if args.json is not None:
        write_json(args.json, result)
    return result


def main(argv: list[str] | None = None) -> int:
    """`python -m eval.bench.noise`."""
    return run_cli(lambda: benchmark(parse(Args, argv)))


if __name__ == "__main__":
    raise SystemExit(main())
