"""Simulator benchmark: simulated ticks per second for batches of blimps.

    python -m eval.bench [--sizes 1 256 4096 16384] [--ticks 200] [--devices N] [--json OUT]
    python -m eval.bench --train-sizes 256 1024 4096 16384     # also training throughput

On CPU, XLA runs one fused loop per core and device, so the batch is sharded over one host
device per core (`--devices`, default: all cores). Each size reports the physics alone
(`blimpjax.step`, vmapped, `lax.scan` over ticks) and the RL environment (`BlimpEnv.step`:
5 ticks, observation, reward, noise, auto-reset), both in simulated 0.1 s ticks per second.
Training throughput is `train.qrdqn` with its defaults (env steps per second, gradient steps
included, at the replay ratio printed), run in a subprocess that sees JAX as the main job does.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import tyro


@dataclasses.dataclass
class Args:
    """Benchmark the vectorised blimp simulator."""

    sizes: tuple[int, ...] = (1, 256, 4096, 16384)
    """Numbers of blimps simulated together."""
    ticks: int = 200
    """Physics ticks (0.1 s each) per timed run; the environment runs ticks / 5 policy steps."""
    repeats: int = 3
    """Timed runs per size; the best is reported."""
    devices: int = 0
    """Host devices to shard the batch over on CPU (0: one per core). Ignored on GPU."""
    env: bool = True
    """Also time BlimpEnv.step (the training workload)."""
    train_sizes: tuple[int, ...] = (256, 1024, 4096, 16384)
    """num_envs values for the training-throughput benchmark (give none to skip it)."""
    train_iterations: int = 20
    """Training iterations per timed chunk."""
    json: Path | None = None
    """Write the results here as JSON."""


def _check(args: Args) -> None:
    if not args.sizes or any(n < 1 for n in args.sizes):
        raise SystemExit(f"error: --sizes must be positive integers, got {args.sizes}")
    if args.ticks < 5 or args.repeats < 1 or args.devices < 0:
        raise SystemExit("error: --ticks must be >= 5, --repeats >= 1 and --devices >= 0")
    if any(n < 1 for n in args.train_sizes) or args.train_iterations < 1:
        raise SystemExit("error: --train-sizes and --train-iterations must be positive integers")


def training_throughput(sizes: tuple[int, ...], iterations: int) -> list[dict]:
    """`train.qrdqn` env steps/s per num_envs, each size in a fresh process without the bench's XLA flags."""
    if not sizes:
        return []
    header = f"{'num_envs':>8} {'train steps/s':>14} {'grad steps/iter':>16} {'replay ratio':>13} {'first chunk s':>14}"
    print("\ntraining throughput (train.qrdqn defaults, learning included)")
    print(header)
    print("-" * len(header))
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    rows = []
    for n in sizes:
        command = [sys.executable, "-m", "eval._bench_train", str(iterations), "0", str(n)]
        done = subprocess.run(command, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"error: training benchmark at num_envs {n} failed:\n{done.stderr[-2000:]}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        print(
            f"{n:>8} {row['env_steps_per_s']:>14,.0f} {row['gradient_steps']:>16} {row['replay_ratio']:>13.2f} "
            f"{row['first_chunk_s']:>14.1f}",
            flush=True,
        )
        rows.append(row)
    return rows


def main(args: Args) -> dict:
    _check(args)
    devices = args.devices or os.cpu_count() or 1
    if "jax" not in sys.modules and devices > 1:  # must precede the first jax import
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
    import jax

    from eval._bench_core import env_ticks_per_second, flops_per_tick, physics_ticks_per_second

    backend = jax.default_backend()
    used = jax.devices()[: (devices if backend == "cpu" else 1)]
    print(f"blimpjax simulator benchmark: {backend}, {len(used)} device(s), {platform.processor() or platform.machine()}")
    flops = flops_per_tick()
    print(f"cost of one tick per blimp (XLA cost analysis): {flops['flops']:.0f} FLOPs,")
    print(f"  {flops['transcendentals']:.0f} transcendentals, {flops['bytes']:.0f} bytes of fusion inputs/outputs")
    rows = []
    header = f"{'blimps':>8} {'physics ticks/s':>16} {'x real time':>12} {'env ticks/s':>14} {'env steps/s':>12}"
    print(header)
    print("-" * len(header))
    for n in args.sizes:
        shards = len(used) if n % len(used) == 0 else 1
        phys = physics_ticks_per_second(n, args.ticks, args.repeats, used[:shards])
        row = {"num_blimps": n, "devices": shards, "physics_ticks_per_s": phys, "realtime_factor": phys * 0.1}
        line = f"{n:>8} {phys:>16,.0f} {phys * 0.1:>12,.0f}"
        if args.env:
            env_ticks = env_ticks_per_second(n, args.ticks // 5, args.repeats, used[:shards])
            row |= {"env_ticks_per_s": env_ticks, "env_steps_per_s": env_ticks / 5}
            line += f" {env_ticks:>14,.0f} {env_ticks / 5:>12,.0f}"
        print(line, flush=True)
        rows.append(row)
    result = {
        "backend": backend,
        "devices": len(used),
        "device_kind": used[0].device_kind,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax_version": jax.__version__,
        "cost_per_tick": flops,
        "results": rows,
        "training": training_throughput(args.train_sizes, args.train_iterations),
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
