"""Benchmarks, side by side with the single-env tools the paper used.

    python -m eval.bench [--sizes 1 256 4096 16384] [--ticks 200] [--devices N] [--json OUT]
    python -m eval.bench --train-sizes 4096 --train-devices 1 0 --peers-budget 600
    python -m eval.bench --sizes 4096 --residual pid   # the residual env (the PID on every tick)

1. Simulator: ticks per second of the physics alone (`blimpjax.step`, vmapped, `lax.scan` over
   ticks) and of the RL environment (`BlimpEnv.step`: 5 ticks, observation, reward, noise,
   auto-reset), in simulated 0.1 s ticks per second, the two timed in turn (`--repeats` rounds) and
   env / physics the median of the rounds' own ratios. On CPU, XLA runs one fused loop per core
   and device, so the batch is sharded over one host device per core (`--devices`).
2. The gymnasium env (`blimpjax.integrations.gym.BlimpGymEnv`) stepped one at a time from Python, as a
   single-env trainer drives it, against the vectorised `BlimpEnv`.
3. Training: `train.qrdqn` env steps per second with its defaults (learning included) per
   num_envs and device count, each in a subprocess that sees JAX as the main job does, timed in turn
   with the env alone and the iteration without its gradient steps (training / env: the median of the
   rounds' ratios).
4. Side by side (needs the `peers` extra): sb3-contrib's QR-DQN with the paper's
   hyperparameters on the gymnasium env for `--peers-budget` seconds, and `train.qrdqn` for
   `--ours-steps` env steps: env steps per second, their ratio, and the wall time each took to
   reach the success rate SB3 ended at.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from eval.progress import progress
from train.common.launch import RunError, UsageError, force_host_devices, parse, run_cli
from train.common.rundir import write_json


@dataclasses.dataclass
class Args:
    """Benchmark the vectorised blimp simulator."""

    sizes: tuple[int, ...] = (1, 256, 4096, 16384)
    """Numbers of blimps simulated together."""
    ticks: int = 200
    """Physics ticks (0.1 s each) per timed run; the environment runs ticks / 5 policy steps."""
    repeats: int = 5
    """Timed rounds per size: the physics and the env run in turn once a round; each one's best rate is
    reported, and env / physics as the median of the rounds' own ratios."""
    devices: int = 0
    """Host devices to shard the batch over on CPU (0: one per core). Ignored on GPU."""
    env: bool = True
    """Also time BlimpEnv.step (the training workload)."""
    train_sizes: tuple[int, ...] = (256, 1024, 4096, 16384)
    """num_envs values for the training-throughput benchmark (give none to skip it)."""
    train_iterations: int = 20
    """Training iterations per timed chunk."""
    train_devices: tuple[int, ...] = (0,)
    """Device counts for the training benchmark (0: all JAX sees, which on CPU is one; N > 1: N host
    devices)."""
    gym_steps: int = 2000
    """Policy steps of the one-at-a-time gymnasium env benchmark (0 skips it)."""
    peers_budget: float = 600.0
    """Wall-time budget in s for sb3-contrib QR-DQN in the side-by-side comparison (0 skips it)."""
    peers_eval_episodes: int = 1000
    """Fresh episodes for the greedy success rate of both agents in the side-by-side comparison."""
    ours_steps: int = 8_192_000
    """Env steps of the `train.qrdqn` run (main-job defaults, 4096 envs) beside SB3's."""
    integrator: str | None = None
    """The physics tick's scheme for every section (rk4, rk2, euler, rk4-held: docs/physics.md); default:
    the model's."""
    residual: str = "none"
    """The env's actions in the env and training sections: none, or pid (a residual agent's corrections on
    the teacher-gain PID, `EnvConfig.residual`: the PID runs on every tick)."""
    json: Path | None = None
    """Write the results here as JSON."""


def _check(args: Args) -> None:
    if not args.sizes or any(n < 1 for n in args.sizes):
        raise UsageError(f"--sizes must be positive integers, got {args.sizes}")
    if args.ticks < 5 or args.repeats < 1 or args.devices < 0:
        raise UsageError("--ticks must be >= 5, --repeats >= 1 and --devices >= 0")
    if any(n < 1 for n in args.train_sizes) or args.train_iterations < 1:
        raise UsageError("--train-sizes and --train-iterations must be positive integers")
    if any(d < 0 for d in args.train_devices) or not args.train_devices:
        raise UsageError("--train-devices must be integers >= 0 (0: all)")
    if args.gym_steps < 0 or args.peers_budget < 0 or args.peers_eval_episodes < 1:
        raise UsageError("--gym-steps and --peers-budget must be >= 0, --peers-eval-episodes >= 1")
    from blimpjax.physics.dynamics import INTEGRATORS

    if args.integrator is not None and args.integrator not in INTEGRATORS:
        raise UsageError(f"--integrator must be one of {INTEGRATORS}, got {args.integrator!r}")
    from blimpjax.envs.config import RESIDUALS

    if args.residual not in RESIDUALS:
        raise UsageError(f"--residual must be one of {RESIDUALS}, got {args.residual!r}")
    if args.peers_budget and args.ours_steps < 4096 * 50:
        raise UsageError("--ours-steps must be at least one chunk of the main job (4096 envs x 50 = 204800)")


def _python(command: list[str], what: str, cwd: Path | None = None) -> str:
    """`python COMMAND` in a fresh process that sees JAX as the main job does (no simulator XLA flags)."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, *command], env=env, capture_output=True, text=True, cwd=cwd)
    if done.returncode != 0:
        raise RunError(f"{what} failed:\n{done.stderr[-2000:]}")
    return done.stdout


def _python_json(command: list[str], what: str) -> dict:
    return json.loads(_python(command, what).strip().splitlines()[-1])


def training_throughput(
    sizes: tuple[int, ...],
    iterations: int,
    devices: tuple[int, ...] = (0,),
    integrator: str | None = None,
    residual: str = "none",
) -> list[dict]:
    """`train.qrdqn` env steps/s per (devices, num_envs), each in a fresh process, beside the env alone
    and the iteration without its gradient steps on the same devices (`eval.bench.training`)."""
    if not sizes:
        return []
    header = f"{'devices':>7} {'num_envs':>8} {'train steps/s':>14} {'env alone':>10} {'train/env':>9}"
    header += f" {'iteration ms':>12} {'actor ms':>9} {'env ms':>7} {'gradient ms':>11} {'grad steps':>10}"
    print("\ntraining throughput (train.qrdqn defaults, teacher and learning included)")
    print(header)
    print("-" * len(header))
    rows = []
    for d, n in progress([(d, n) for d in devices for n in sizes], "training benchmark"):
        command = ["-m", "eval.bench.training", str(iterations), str(d), str(n)]
        command += [f"integrator={integrator}"] if integrator else []
        command += [f"residual={residual}"] if residual != "none" else []
        row = _python_json(command, f"the training benchmark at num_envs {n}")
        print(
            f"{row['devices']:>7} {n:>8} {row['env_steps_per_s']:>14,.0f}"
            f" {row['env_alone_steps_per_s']:>10,.0f}"
            f" {row['training_over_env']:>9.2f} {row['iteration_ms']:>12.1f} {row['actor_ms']:>9.1f}"
            f" {row['env_alone_ms']:>7.1f} {row['gradient_steps_ms']:>11.1f} {row['gradient_steps']:>10}",
            flush=True,
        )
        rows.append(row)
    return rows


def gym_comparison(steps: int, vectorised: list[dict]) -> dict | None:
    """The gymnasium env one step at a time vs the vectorised BlimpEnv (best size of section 1)."""
    if not steps:
        return None
    # In a fresh process, as a single-env trainer runs it: not beside this one's host devices.
    one_at_a_time = _python_json(["-m", "eval.bench.sb3", "gym", str(steps)], "the gymnasium env benchmark")[
        "gym_ticks_per_s"
    ]
    best = max(vectorised, key=lambda r: r.get("env_ticks_per_s", 0.0))
    vectorised_ticks = best.get("env_ticks_per_s", float("nan"))
    ratio = vectorised_ticks / one_at_a_time
    print(
        f"\ngymnasium env, one step at a time from Python: {one_at_a_time:,.0f} ticks/s "
        f"({one_at_a_time / 5:,.0f} env steps/s)"
    )
    print(
        f"  vectorised BlimpEnv at {best['num_blimps']} blimps: {vectorised_ticks:,.0f} ticks/s, "
        f"{ratio:,.0f}x"
    )
    out = {
        "gym_ticks_per_s": one_at_a_time,
        "vectorised_ticks_per_s": vectorised_ticks,
        "vectorised_blimps": best["num_blimps"],
    }
    return out | {"ratio": ratio}


def _first_time_reaching(rows: list[dict], success: float) -> float | None:
    """Wall time of the first metrics.csv row (chunk) whose training episodes' success rate reached
    `success`."""
    return next((float(row["wall_s"]) for row in rows if float(row["success_rate"]) >= success), None)


def side_by_side(budget_s: float, eval_episodes: int, ours_steps: int) -> dict | None:
    """sb3-contrib QR-DQN (the paper's recipe, one env) vs train.qrdqn (4096 envs), same machine."""
    if not budget_s:
        return None
    import importlib.util
    import tempfile

    if importlib.util.find_spec("sb3_contrib") is None:
        print(
            "\nside by side with SB3: skipped, sb3-contrib is not installed (pip install -e "
            '".[peers]" "torch==2.13.0")'
        )
        return None
    print(
        f"\nside by side: sb3-contrib QR-DQN, the paper's hyperparameters, 1 env, {budget_s:.0f} s "
        f"budget ...",
        flush=True,
    )
    sb3 = _python_json(["-m", "eval.bench.sb3", str(budget_s), str(eval_episodes)], "the SB3 benchmark")
    print(f"  and train.qrdqn, main-job defaults, 4096 envs, {ours_steps:,} env steps ...", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        flags = [
            "--num-envs",
            "4096",
            "--total-steps",
            str(ours_steps),
            "--eval-episodes",
            str(eval_episodes),
            "--name",
            "bench",
        ]
        _python(["-m", "train.qrdqn", *flags], "the train.qrdqn run", cwd=Path(tmp))
        run_dir = Path(tmp) / "checkpoints" / "runs" / "bench"
        results = json.loads((run_dir / "results.json").read_text())
        with (run_dir / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
    reach_s = _first_time_reaching(rows, sb3["success_rate"])
    # training alone (compilation included), before the final evaluation
    train_s = float(rows[-1]["wall_s"])
    # the first chunk's includes compilation
    rates = sorted(float(r["steps_per_s"]) for r in rows[1:])
    ours = {
        "env_steps": ours_steps,
        "train_wall_s": train_s,
        # median over chunks
        "env_steps_per_s": rates[len(rates) // 2] if rates else ours_steps / train_s,
        "success_rate": results["members"][0].get("success_rate"),
        "seconds_to_reach_sb3_success": reach_s,
    }
    ratio = ours["env_steps_per_s"] / sb3["env_steps_per_s"]
    head = f"{'':<34} {'env steps':>11} {'wall s':>8} {'env steps/s':>12} {'greedy success':>15}"
    print(head)
    print("-" * len(head))
    print(
        f"{'sb3-contrib QR-DQN (1 env)':<34} {sb3['env_steps']:>11,} {sb3['train_wall_s']:>8.0f} "
        f"{sb3['env_steps_per_s']:>12,.0f} {sb3['success_rate']:>15.1%}"
    )
    print(
        f"{'train.qrdqn (4096 envs)':<34} {ours_steps:>11,} {train_s:>8.0f} "
        f"{ours['env_steps_per_s']:>12,.0f} {ours['success_rate']:>15.1%}"
    )
    print(f"  training env steps/s, ours / SB3: {ratio:,.0f}x")
    print(
        f"  SB3 did {sb3['env_steps'] / 1_209_600:.0%} of the paper's 1,209,600 steps in its budget", end=""
    )
    if sb3["success_rate"] > 0.0:
        reached = f"after {reach_s:.0f} s" if reach_s is not None else "never"
        print(
            f" and ended at {sb3['success_rate']:.1%}; train.qrdqn's training episodes first "
            f"reached that rate {reached}"
        )
    else:
        print(
            f" and reached no target; train.qrdqn reached {ours['success_rate']:.1%} after "
            f"{train_s:.0f} s of training"
        )
    return {"sb3": sb3, "ours": ours, "train_steps_per_s_ratio": ratio}


def ratios(result: dict) -> dict[str, float]:
    """The run's ratios, which the code controls on any machine: env / physics at each size, training /
    the env alone on the training's own devices at each size, ours / SB3."""
    out = {}
    for row in result["results"]:
        if "env_over_physics" in row:
            out[f"env/physics at {row['num_blimps']}"] = row["env_over_physics"]
    for row in result["training"]:
        if "training_over_env" in row:
            out[f"training/env at {row['num_envs']} on {row['devices']}"] = row["training_over_env"]
    if result.get("side_by_side"):
        out["ours/SB3 training env steps/s"] = result["side_by_side"]["train_steps_per_s_ratio"]
    return out


def main(argv: list[str] | None = None) -> int:
    """The command line: parse the flags and run; a UsageError is one `error:` line and exit status 2."""
    return run_cli(lambda: benchmark(parse(Args, argv)))


def benchmark(args: Args) -> dict:
    _check(args)
    devices = args.devices or os.cpu_count() or 1
    force_host_devices(devices)  # before JAX's first operation
    import jax

    from blimpjax.envs.config import EnvConfig
    from eval.bench.kernels import (
        alternate,
        env_run,
        flops_per_tick,
        machine_limits,
        paired_ratio,
        physics_run,
    )

    backend = jax.default_backend()
    used = jax.devices()[: (devices if backend == "cpu" else 1)]
    print(
        f"blimpjax simulator benchmark: {backend}, {len(used)} device(s), "
        f"{platform.processor() or platform.machine()}"
    )
    from blimpjax.physics.dynamics import DEFAULT_INTEGRATOR

    args = dataclasses.replace(args, integrator=args.integrator or DEFAULT_INTEGRATOR)
    numerics = {"integrator": args.integrator}
    flops = flops_per_tick(**numerics)
    limits = machine_limits(used)
    print(f"cost of one {args.integrator} tick per blimp (XLA cost analysis): {flops['flops']:.0f} FLOPs,")
    print(
        f"  {flops['transcendentals']:.0f} transcendentals, {flops['bytes']:.0f} bytes of fusion "
        f"inputs/outputs"
    )
    print(
        f"this machine on {len(used)} device(s): streams {limits['stream_memory_gb_per_s']:.1f} GB/s from "
        f"memory, {limits['stream_cache_gb_per_s']:.1f} GB/s in cache; "
        f"{limits['matmul_gflop_per_s']:.0f} GFLOP/s in an fp32 matmul"
    )
    if args.residual != "none":
        print(f"env actions: residual {args.residual} (the PID on every tick, the agent's correction on top)")
    rows = []
    header = f"{'blimps':>8} {'physics ticks/s':>16} {'x real time':>12} {'GFLOP/s':>8} {'of matmul':>9}"
    header += f" {'GB/s':>6} {'of cache':>9}"
    if args.env:
        header += f" {'env ticks/s':>12} {'env steps/s':>12} {'env/physics':>11} {'rounds':>9}"
    print(header)
    print("-" * len(header))
    config = EnvConfig(integrator=args.integrator, residual=args.residual)
    for n in progress(args.sizes, "simulator benchmark"):
        shards = len(used) if n % len(used) == 0 else 1
        runs = [physics_run(n, args.ticks, used[:shards], **numerics)]
        if args.env:
            runs.append(env_run(n, args.ticks // 5, used[:shards], config))
        rounds = alternate(runs, args.repeats)
        work = [n * args.ticks, n * (args.ticks // 5) * config.ticks_per_step]
        phys = work[0] / min(r[0] for r in rounds)
        gflops, gbs = phys * flops["flops"] / 1e9, phys * flops["bytes"] / 1e9
        row = {
            "num_blimps": n,
            "devices": shards,
            "physics_ticks_per_s": phys,
            "realtime_factor": phys * 0.1,
            "physics_gflop_per_s": gflops,
            "physics_fusion_gb_per_s": gbs,
            "of_matmul": gflops / limits["matmul_gflop_per_s"],
            "of_cache_stream": gbs / limits["stream_cache_gb_per_s"],
        }
        line = f"{n:>8} {phys:>16,.0f} {phys * 0.1:>12,.0f} {gflops:>8.1f} {row['of_matmul']:>9.0%}"
        line += f" {gbs:>6.1f} {row['of_cache_stream']:>9.0%}"
        if args.env:
            env_ticks = work[1] / min(r[1] for r in rounds)
            paired = paired_ratio(rounds, work, over=1, under=0)
            row |= {
                "env_ticks_per_s": env_ticks,
                "env_steps_per_s": env_ticks / 5,
                "env_over_physics": paired["median"],
                "env_over_physics_rounds": paired,
                "env_over_physics_of_bests": env_ticks / phys,
            }
            line += f" {env_ticks:>12,.0f} {env_ticks / 5:>12,.0f} {paired['median']:>11.2f}"
            line += f" {paired['min']:>5.2f}-{paired['max']:.2f}"
        print(line, flush=True)
        rows.append(row)
    result = {
        "backend": backend,
        "devices": len(used),
        "device_kind": used[0].device_kind,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax_version": jax.__version__,
        "integrator": args.integrator,
        "residual": args.residual,
        "cost_per_tick": flops,
        "machine_limits": limits,
        "results": rows,
        "gym": gym_comparison(args.gym_steps, rows),
        "training": training_throughput(
            args.train_sizes, args.train_iterations, args.train_devices, args.integrator, args.residual
        ),
        "side_by_side": side_by_side(args.peers_budget, args.peers_eval_episodes, args.ours_steps),
    }
    result["ratios"] = ratios(result)
    print("\nratios (this run): " + ", ".join(f"{k} {v:.2f}" for k, v in result["ratios"].items()))
    if args.json is not None:
        write_json(args.json, result, announce=True)
    return result


if __name__ == "__main__":
    raise SystemExit(main())
