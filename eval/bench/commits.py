"""Two commits' simulator side by side on this machine: each one's default tick and its env step.

    python -m eval.bench.commits OLD [NEW] [--rounds 5] [--blimps 4096] [--devices 2] [--json OUT]

OLD and NEW are git revisions of this repository (NEW: the checkout as it is, uncommitted changes
included). Each is checked out into a temporary worktree; every round times OLD then NEW, each in a
fresh process that imports only its own tree, so the two share the machine's state of the moment and
a slow minute hits both. Both are timed by the same code (below), with each commit's own defaults:
`blimpjax.step` with the default integrator of that commit's `EnvConfig`, and `BlimpEnv.step` with
random actions and the episode clocks staggered as the trainers stagger them (episodes end, and the
auto-reset runs, at the training rate). Prints the median of each over the rounds and NEW / OLD.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import tyro

from eval.progress import progress
from train.common.launch import RunError, UsageError, parse, run_cli
from train.common.rundir import write_json

# Run in each tree's own process: only the public API that every commit since the env's first has.
TIMING = r"""
import inspect, json, sys, time
import jax, jax.numpy as jnp
from blimpjax import BlimpEnv, BlimpParams, EnvConfig, rest_state, step

n, ticks, devices = int(sys.argv[1]), int(sys.argv[2]), jax.devices()
mesh = jax.sharding.Mesh(devices, ("b",))
shard = lambda t: jax.device_put(t, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("b")))
integrator = getattr(EnvConfig(), "integrator", "rk4")
numerics = {"integrator": integrator} if "integrator" in inspect.signature(step).parameters else {}


def best(fn, *args):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return min(times)


params = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), BlimpParams())
states = jax.vmap(lambda z: rest_state(jnp.stack([0.0, 0.0, z])))(jnp.full((n,), -50.0))
command = jnp.broadcast_to(jnp.array([0.5, 0.5, 0.2, 0.0, 0.1, 0.1, 0.2, 0.2]), (n, 8))
vstep = jax.vmap(lambda p, s, c: step(p, s, c, 0.1, **numerics))
physics = jax.jit(lambda p, s, c: jax.lax.scan(lambda s, _: (vstep(p, s, c), None), s, None, length=ticks)[0])
physics_s = best(physics, *shard((params, states, command)))

env = BlimpEnv(EnvConfig())
env_states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
clocks = jax.random.randint(jax.random.PRNGKey(2), (n,), 0, env.config.episode_steps)
env_states.info["steps"] = clocks.astype(env_states.info["steps"].dtype)
steps = ticks // env.config.ticks_per_step


@jax.jit
def rollout(s, key):
    def body(s, k):
        return jax.vmap(env.step)(s, jax.random.randint(k, (n,), 0, env.action_size)), None

    return jax.lax.scan(body, s, jax.random.split(key, steps))[0]


env_s = best(rollout, shard(env_states), jax.random.PRNGKey(1))
print(json.dumps({"integrator": integrator, "physics_ticks_per_s": n * ticks / physics_s,
                  "env_ticks_per_s": n * steps * env.config.ticks_per_step / env_s}))
"""


@dataclasses.dataclass
class Args:
    """Time two commits' physics tick and env step side by side, alternating, on this machine."""

    old: tyro.conf.Positional[str]
    """The baseline revision (a commit, tag or branch of this repository)."""
    new: tyro.conf.Positional[str | None] = None
    """The revision to compare (default: this checkout as it is, uncommitted changes included)."""
    rounds: int = 5
    """Alternating rounds (OLD then NEW, each in a fresh process)."""
    blimps: int = 4096
    """Blimps simulated together."""
    ticks: int = 200
    """Physics ticks per timed run (the env runs ticks / 5 steps)."""
    devices: int = 2
    """Host devices the batch is sharded over (one per core, as eval.bench)."""
    json: Path | None = None
    """Write every round's figures and the medians here."""


def _git(*command: str, cwd: Path) -> str:
    done = subprocess.run(["git", *command], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise UsageError(f"git {' '.join(command)}: {done.stderr.strip()}")
    return done.stdout.strip()


def _time(tree: Path, args: Args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    command = [sys.executable, "-c", TIMING, str(args.blimps), str(args.ticks)]
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RunError(f"timing {tree} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(args: Args) -> dict:
    if args.rounds < 1 or args.blimps < 1 or args.ticks < 5 or args.devices < 1:
        raise UsageError("--rounds, --blimps and --devices must be >= 1, --ticks >= 5")
    if args.blimps % args.devices:
        raise UsageError(f"--blimps {args.blimps} must be a multiple of --devices {args.devices}")
    root = Path(_git("rev-parse", "--show-toplevel", cwd=Path(__file__).parent))
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for side, revision in (("old", args.old), ("new", args.new)):
            if revision is None:
                trees[side] = root
                continue
            commit = _git("rev-parse", "--verify", f"{revision}^{{commit}}", cwd=root)
            trees[side] = Path(tmp) / side
            _git("worktree", "add", "--detach", str(trees[side]), commit, cwd=root)
        try:
            rounds = [
                {side: _time(tree, args) for side, tree in trees.items()}
                for _ in progress(range(args.rounds), "rounds")
            ]
        finally:
            for tree in trees.values():
                if tree != root:
                    _git("worktree", "remove", "--force", str(tree), cwd=root)
    result: dict = {"old": args.old, "new": args.new or "checkout", "rounds": rounds}
    print(f"{'':<22} {'old':>14} {'new':>14} {'new / old':>10}")
    for name in ("physics_ticks_per_s", "env_ticks_per_s"):
        old, new = (statistics.median(r[side][name] for r in rounds) for side in ("old", "new"))
        result[name] = {"old": old, "new": new, "ratio": new / old}
        print(f"{name:<22} {old:>14,.0f} {new:>14,.0f} {new / old:>10.2f}")
    for side in ("old", "new"):
        print(f"  {side}: default integrator {rounds[0][side]['integrator']}")
    ratios = {
        side: [r[side]["env_ticks_per_s"] / r[side]["physics_ticks_per_s"] for r in rounds] for side in trees
    }
    result["env_over_physics"] = {side: statistics.median(v) for side, v in ratios.items()}
    print(
        "env / physics (median of the rounds): "
        + ", ".join(f"{side} {value:.2f}" for side, value in result["env_over_physics"].items())
    )
    if args.json is not None:
        write_json(args.json, result, announce=True)
    return result


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: run(parse(Args, argv)))


if __name__ == "__main__":
    raise SystemExit(main())
