"""How accurate and how cheap each integrator of `blimpjax.physics.dynamics` is, against RK4 at 1 ms.

    python -m eval.bench.integrators                          # 200 randomised blimps, 60 s of random commands
    python -m eval.bench.integrators --blimps 64 --seconds 30 --json integrators.json

Every scheme of `dynamics.INTEGRATORS` flies the same blimps (the full preset's randomisation:
buoyancy, trim mass, temperature, wind, motor constant; turbulence off, so that the flights are
deterministic) under the same random commands, one uniform draw in the preset's command range held
for each 0.5 s policy step, from rest at the preset's spawn altitudes. The reference is RK4 at
`--reference-dt` (1 ms), twice: with the actuators advanced exactly at every 1 ms step (the
continuous flight), and with them advanced once per 0.1 s tick and held over it, as every tick of
the model does (so the second isolates the integrator's own error from the actuators' hold).
The last rows are RK4 with the hull's strip theory at 8 and 4 stations instead of 16.
Reported per scheme at 0.1 s: the distance from each reference's position and the angle from its
attitude after `--seconds` (median, 90th percentile and largest over the blimps), the hull and fin
evaluations per tick, XLA's cost analysis of one vmapped tick per blimp (FLOPs, bytes of
fusion inputs and outputs), and ticks per second at `--timing-blimps` blimps on this machine
(best of `--repeats`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from train.common.launch import UsageError, check_flags, parse, run_cli
from train.common.rundir import writable_file

# The schemes measured: (integrator, substeps per 0.1 s tick, hull strip-theory stations), and how
# many times each evaluates the hull's strip theory and the fins per tick (the costly part of a
# derivative).
SCHEMES = (
    ("rk4", 1, 16),
    ("rk2", 1, 16),
    ("rk2", 2, 16),
    ("euler", 2, 16),
    ("euler", 4, 16),
    ("rk4-held", 1, 16),
    ("rk4-held", 2, 16),
    ("rk4", 1, 8),
    ("rk4", 1, 4),
)
STAGES = {"rk4": 4, "rk2": 2, "euler": 1, "rk4-held": 1}


@dataclasses.dataclass
class Args:
    """Measure the integrators of blimpjax.physics.dynamics against a fine RK4 reference."""

    blimps: int = 200
    """Randomised blimps (the full preset's randomisation)."""
    seconds: float = 60.0
    """Flight time; the errors are taken at its end."""
    reference_dt: float = 0.001
    """Step of the RK4 reference in s; must divide 0.1 s."""
    seed: int = 0
    """Seed of the blimps and of the commands."""
    timing_blimps: int = 4096
    """Blimps of the throughput timing (0 skips it)."""
    repeats: int = 3
    """Timed runs per scheme; the best is reported."""
    json: Path | None = None
    """Write the results here as JSON."""


def flights(args: Args):
    """(params, start state, commands (ticks, blimps, 8)) of the study."""
    import jax
    import jax.numpy as jnp

    from blimpjax import BlimpEnv, make_config
    from blimpjax.envs.blimp import command_limits

    config = make_config("full")
    env = BlimpEnv(config)
    k_blimps, k_commands = jax.random.split(jax.random.PRNGKey(args.seed))
    blimp, params, _ = jax.vmap(env.sample_episode)(jax.random.split(k_blimps, args.blimps))
    params = params.replace(turbulence=jnp.zeros_like(params.turbulence))
    low, high = command_limits(config)
    steps = round(args.seconds / (config.ticks_per_step * config.dt))
    draws = jax.random.uniform(k_commands, (steps, args.blimps, 8), minval=low, maxval=high)
    commands = jnp.repeat(draws, config.ticks_per_step, axis=0)  # each held for one policy step
    return params, blimp, commands


def fly(
    params: Any,
    start: Any,
    commands: Any,
    dt: float,
    integrator: str,
    substeps: int = 1,
    inner: int = 1,
    stations: int = 16,
) -> Any:
    """The blimps' state after the rows of `commands` (one per 0.1 s tick), each tick `substeps` calls
    of `dynamics.step` over `dt` (actuators advanced each call), each call in `inner` steps."""
    import jax

    from blimpjax.physics import dynamics

    def one(p, state, command_rows):
        def tick(s, command):
            def sub(x, _):
                numerics = {"integrator": integrator, "substeps": inner, "hull_stations": stations}
                return dynamics.step(p, x, command, dt, **numerics), None

            return jax.lax.scan(sub, s, None, length=substeps)[0], None

        return jax.lax.scan(tick, state, command_rows)[0]

    vmapped = jax.vmap(one, in_axes=(0, 0, 1))
    return jax.jit(vmapped)(params, start, commands)


def errors(state: Any, reference: Any) -> dict[str, dict[str, float]]:
    """Position distance (m) and attitude angle (deg) from the reference, over the blimps."""
    position = np.linalg.norm(np.asarray(state.position_ned) - np.asarray(reference.position_ned), axis=-1)
    dot = np.abs(np.sum(np.asarray(state.quaternion) * np.asarray(reference.quaternion), axis=-1))
    angle = np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))

    def summary(x: np.ndarray) -> dict[str, float]:
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(np.max(x))}

    return {"position_m": summary(position), "attitude_deg": summary(angle)}


def main(args: Args) -> dict:
    import jax

    from eval.bench import kernels as bench_core
    from eval.progress import progress

    check_flags(args, ["blimps", "repeats"], lambda v: v >= 1, ">= 1")
    check_flags(args, ["timing_blimps"], lambda v: v >= 0, ">= 0")
    if not 0.5 <= args.seconds <= 600.0:
        raise UsageError(f"--seconds must be in [0.5, 600], got {args.seconds}")
    substeps = round(0.1 / args.reference_dt) if args.reference_dt > 0 else 0
    if substeps < 1 or abs(substeps * args.reference_dt - 0.1) > 1e-9:
        raise UsageError(f"--reference-dt must divide 0.1 s, got {args.reference_dt}")
    if args.json is not None:
        writable_file(args.json, "--json")

    params, start, commands = flights(args)
    t0 = time.perf_counter()
    continuous = fly(params, start, commands, args.reference_dt, "rk4", substeps=substeps)
    held = fly(params, start, commands, 0.1, "rk4", inner=substeps)
    print(
        f"references: RK4 at {args.reference_dt * 1000:g} ms, actuators continuous and held per tick, "
        f"{args.blimps} blimps, {args.seconds:g} s ({time.perf_counter() - t0:.0f} s to fly)"
    )
    rows = []
    for integrator, inner, stations in progress(SCHEMES, "schemes"):
        name = integrator + ("" if inner == 1 else f" x{inner}") + ("" if stations == 16 else f" s{stations}")
        row: dict[str, Any] = {"scheme": name, "integrator": integrator, "substeps": inner}
        row |= {"hull_stations": stations, "hull_evaluations_per_tick": STAGES[integrator] * inner}
        flown = fly(params, start, commands, 0.1, integrator, inner=inner, stations=stations)
        row["against_continuous"], row["against_held"] = errors(flown, continuous), errors(flown, held)
        numerics = {"integrator": integrator, "substeps": inner, "hull_stations": stations}
        cost = bench_core.flops_per_tick(**numerics)
        row |= {"flops": cost["flops"], "bytes": cost["bytes"]}
        if args.timing_blimps:
            devices = jax.devices()[:1]
            rate = bench_core.physics_ticks_per_second(
                args.timing_blimps, 100, args.repeats, devices, **numerics
            )
            row["ticks_per_s"] = rate
        rows.append(row)
    base = rows[0]
    print(
        f"\nafter {args.seconds:g} s of 0.1 s ticks: position error (m) and attitude error (deg) against the "
        "references, median / 90th percentile / largest over the blimps; cost per blimp and tick"
    )
    print(
        f"{'scheme':>12} {'hull':>4}  {'vs held: position m':>21}  {'attitude deg':>20}  "
        f"{'vs continuous: m':>20}  {'kFLOP':>6} {'kB':>5} {'ticks/s':>10} {'x rk4':>5}"
    )
    for r in rows:
        p, a, c = r["against_held"]["position_m"], r["against_held"]["attitude_deg"], r["against_continuous"]
        rate = r.get("ticks_per_s", float("nan"))
        cp = c["position_m"]
        print(
            f"{r['scheme']:>12} {r['hull_evaluations_per_tick']:>4}  "
            f"{p['median']:6.3f} {p['p90']:6.3f} {p['max']:7.3f}  {a['median']:6.3f} {a['p90']:6.3f} "
            f"{a['max']:6.2f}  {cp['median']:6.3f} {cp['p90']:6.3f} {cp['max']:6.2f}  "
            f"{r['flops'] / 1e3:6.1f} {r['bytes'] / 1e3:5.1f} {rate:>10,.0f} "
            f"{rate / base.get('ticks_per_s', float('nan')):5.2f}"
        )
    result = {
        "blimps": args.blimps,
        "seconds": args.seconds,
        "reference_dt_s": args.reference_dt,
        "seed": args.seed,
        "timing_blimps": args.timing_blimps,
        "integrators": rows,
    }
    if args.json is not None:
        from blimpjax.onboard.files import atomic_write

        with atomic_write(args.json) as f:
            f.write(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    raise SystemExit(run_cli(lambda: main(parse(Args, None))))
