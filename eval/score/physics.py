"""The model's behaviour targets (`docs/physics.md`, "Behaviour targets"), flown and measured in one batch.

    python -m eval.score.physics [--json docs/physics/behaviour.json] [--plot docs/physics/behaviour.png]
    python -m eval.score.physics --set munk_moment_factor=1.0 cg_body_m=-0.01,0,0.33   # an ablation

Every scenario is one blimp released at rest with a per-tick command schedule, 300 s at the
0.1 s tick; all of them (and the grids the trim searches fly) run in one `vmap`ped `scan`.
`tests/physics/test_behaviour_targets.py` asserts on the same numbers, so what `docs/physics.md`
shows is what the tests check. The static derivatives come from `blimpjax.physics.derivatives`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro

from blimpjax.envs.config import PAPER_SERVO
from blimpjax.physics.params import FLAP_STALL_COMMAND as FLAP_STALL

DT = 0.1
TICKS = 3000  # 300 s
# [m0, m1, m2, s, f0, f1, f2, f3]
IDLE = np.zeros(8, np.float32)
# the paper preset at its 50 % cap
CRUISE = np.array([0.5, 0.5, 0, PAPER_SERVO, 0, 0, 0, 0], np.float32)
FULL_THROTTLE = np.array([1.0, 1.0, 0, 0, 0, 0, 0, 0], np.float32)  # full preset, servo forward
NOSE_DOWN = np.array([0, 0, 0, 0, -1, -1, 0, 0], np.float32)
NOSE_UP = -NOSE_DOWN
NOSE_LEFT = np.array([0, 0, 1, 0, 0, 0, 1, 1], np.float32)
ELEVATOR = np.array([0, 0, 0, 0, 1, 1, 0, 0], np.float32)
# Level-trim search at cruise: every elevator setting on this grid is flown.
TRIM_GRID = np.round(np.arange(-0.40, 0.4001, 0.005), 3).astype(np.float32)
# Target 7 (full preset, buoyancy 0.9): 85 % thrust vectored 72 deg up, elevator half nose-down (found on a
# grid).
LOW_BUOYANCY_HOLD = np.array([0.85, 0.85, 0, 0.8, -0.5, -0.5, 0, 0], np.float32)
WIND_DIRECTIONS_DEG = (0.0, 90.0, 135.0, 225.0)  # where the wind blows towards, from north
WIND_SPEED_MPS = 3.0


@dataclasses.dataclass(frozen=True)
class Scenario:
    params: dict
    altitude_m: float
    command: np.ndarray  # (8,) constant, or (TICKS, 8)
    neutral: bool = False  # structure mass set so that net lift is 0 at the start altitude


def scenarios(overrides: dict | None = None) -> dict[str, Scenario]:
    """Every flight the targets need; `overrides` (BlimpParams fields) apply to all of them."""
    out = {
        "idle": Scenario({}, 50.0, IDLE),
        "buoyancy_0.8": Scenario({"buoyancy": 0.8}, 150.0, IDLE),
        "buoyancy_0.7": Scenario({"buoyancy": 0.7}, 150.0, IDLE),
        "cruise": Scenario({}, 50.0, CRUISE),
        "full_throttle": Scenario({}, 50.0, FULL_THROTTLE),
        "trim_+250g": Scenario({"trim_mass": 0.25}, 100.0, IDLE),
        "trim_-250g": Scenario({"trim_mass": -0.25}, 100.0, IDLE),
        "dive": Scenario({}, 100.0, CRUISE + NOSE_DOWN),
        "dive_flap_stall": Scenario({}, 100.0, CRUISE + FLAP_STALL * NOSE_DOWN),
        "climb": Scenario({}, 50.0, CRUISE + NOSE_UP),
        "b0.9_hold": Scenario({"buoyancy": 0.9}, 100.0, LOW_BUOYANCY_HOLD),
        "b0.9_paper_cap": Scenario({"buoyancy": 0.9}, 100.0, CRUISE),
    }
    for heading in WIND_DIRECTIONS_DEG:
        rad = np.radians(heading)
        wind = [WIND_SPEED_MPS * np.cos(rad), WIND_SPEED_MPS * np.sin(rad), 0.0]
        out[f"wind_{heading:g}"] = Scenario({"wind": wind}, 100.0, IDLE, neutral=True)
    for e in TRIM_GRID:
        out[f"level_{e:+.3f}"] = Scenario({}, 50.0, CRUISE + e * ELEVATOR)
        out[f"turn_{e:+.3f}"] = Scenario({}, 50.0, CRUISE + e * ELEVATOR + NOSE_LEFT)
    if overrides:
        out = {name: dataclasses.replace(s, params={**overrides, **s.params}) for name, s in out.items()}
    return out


def parse_overrides(items: tuple[str, ...]) -> dict:
    """`field=value` or `field=x,y,z` into BlimpParams overrides, checked against its ranges."""
    from blimpjax import BlimpParams

    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not hasattr(BlimpParams(), name):
            raise SystemExit(f"error: --set {item}: expected FIELD=VALUE with a BlimpParams field")
        try:
            numbers = [float(v) for v in value.split(",")]
        except ValueError:
            raise SystemExit(
                f"error: --set {item}: {value!r} is not a number or a comma list of numbers"
            ) from None
        out[name] = numbers[0] if len(numbers) == 1 else numbers
    try:
        BlimpParams(**{k: np.asarray(v, np.float32) for k, v in out.items()})
    except ValueError as error:
        raise SystemExit(f"error: --set: {error}") from None
    return out


def fly(
    named: dict[str, Scenario], integrator: str | None = None, substeps: int = 1, hull_stations: int = 16
) -> dict[str, dict[str, np.ndarray]]:
    """Fly every scenario for TICKS ticks (`dynamics.step`'s `integrator` in `substeps` per tick); per
    scenario `position` (NED), `velocity` (body), `euler` (rad)."""
    import jax
    import jax.numpy as jnp

    from blimpjax import BlimpParams, rest_state, step
    from blimpjax.physics.dynamics import DEFAULT_INTEGRATOR, euler_angles
    from blimpjax.physics.params import neutral_structure_mass

    def make_params(s: Scenario) -> BlimpParams:
        p = BlimpParams().replace(**{k: jnp.asarray(v, jnp.float32) for k, v in s.params.items()})
        if s.neutral:
            p = p.replace(structure_mass_kg=neutral_structure_mass(p, s.altitude_m) + p.trim_mass)
        return p

    names = list(named)
    params = jax.tree.map(lambda *x: jnp.stack(x), *[make_params(named[n]) for n in names])
    states = jax.tree.map(
        lambda *x: jnp.stack(x), *[rest_state(jnp.array([0.0, 0.0, -named[n].altitude_m])) for n in names]
    )
    commands = jnp.asarray(np.stack([np.broadcast_to(named[n].command, (8,)) for n in names]), jnp.float32)

    def rollout(p, s, command):
        def tick(s, _):
            s = step(
                p,
                s,
                command,
                DT,
                integrator=integrator or DEFAULT_INTEGRATOR,
                substeps=substeps,
                hull_stations=hull_stations,
            )
            roll, pitch, yaw = euler_angles(s)
            return s, (s.position_ned, s.velocity_body, jnp.stack([roll, pitch, yaw]))

        return jax.lax.scan(tick, s, None, length=TICKS)[1]

    position, velocity, euler = jax.jit(jax.vmap(rollout))(params, states, commands)
    position, velocity, euler = np.asarray(position), np.asarray(velocity), np.asarray(euler)
    return {
        n: {"position": position[i], "velocity": velocity[i], "euler": euler[i]} for i, n in enumerate(names)
    }


def at(seconds: float) -> int:
    """Index of the sample taken at `seconds` after release (sample i is after tick i + 1)."""
    return int(round(seconds / DT)) - 1


def altitude(run: dict) -> np.ndarray:
    return -run["position"][:, 2]


def mean_climb_mps(run: dict, t0: float, t1: float) -> float:
    h = altitude(run)
    return float((h[at(t1)] - h[at(t0)]) / (t1 - t0))


def level_trim(runs: dict) -> tuple[float, dict]:
    """The cruise elevator that flies most level: within 15 m of the start for 120 s, least drift 60-120 s."""
    best, best_key = None, (np.inf, np.inf)
    for e in TRIM_GRID:
        h = altitude(runs[f"level_{e:+.3f}"])[: at(120) + 1]
        excursion = float(np.abs(h - 50.0).max())
        drift = float(abs(h[at(120)] - h[at(60)]))
        key = (excursion > 15.0, drift)
        if key < best_key:
            best, best_key = float(e), key
    h = altitude(runs[f"level_{best:+.3f}"])[: at(120) + 1]
    return best, {
        "max_excursion_m": float(np.abs(h - 50.0).max()),
        "drift_60_120_m": float(abs(h[at(120)] - h[at(60)])),
    }


def measure(runs: dict) -> dict:
    """Every behaviour target's quantity (`docs/physics.md`, "Behaviour targets"), in plain floats."""
    out: dict = {}
    idle = runs["idle"]
    minute = slice(0, at(60) + 1)
    out["1_idle_max_pitch_deg"] = float(np.degrees(np.abs(idle["euler"][minute, 1])).max())
    out["1_idle_max_roll_deg"] = float(np.degrees(np.abs(idle["euler"][minute, 0])).max())
    out["1_idle_climb_at_60s_mps"] = float((altitude(idle)[at(60)] - altitude(idle)[at(60) - 1]) / DT)
    out["2_sink_b0.8_mps"] = -mean_climb_mps(runs["buoyancy_0.8"], 10, 30)
    out["2_sink_b0.7_mps"] = -mean_climb_mps(runs["buoyancy_0.7"], 10, 30)
    out["3_cruise_airspeed_mps"] = float(np.linalg.norm(runs["cruise"]["velocity"][at(120)]))
    out["3_full_throttle_airspeed_mps"] = float(np.linalg.norm(runs["full_throttle"]["velocity"][at(120)]))
    errors = []
    for heading in WIND_DIRECTIONS_DEG:
        run = runs[f"wind_{heading:g}"]
        ground_xy = (run["position"][at(300), :2] - run["position"][at(300) - 10, :2]) / (10 * DT)
        rad = np.radians(heading)
        wind_xy = WIND_SPEED_MPS * np.array([np.cos(rad), np.sin(rad)])
        errors.append(float(np.linalg.norm(ground_xy - wind_xy) / WIND_SPEED_MPS))
    out["4_wind_drift_worst_relative_error"] = max(errors)
    last_30 = slice(at(90), at(120) + 1)
    out["5_trim_+250g_pitch_deg"] = float(np.degrees(runs["trim_+250g"]["euler"][last_30, 1].mean()))
    out["5_trim_-250g_pitch_deg"] = float(np.degrees(runs["trim_-250g"]["euler"][last_30, 1].mean()))
    trim, level = level_trim(runs)
    turn = runs[f"turn_{trim:+.3f}"]
    yaw = np.unwrap(turn["euler"][:, 2])
    out["9_level_trim_elevator"] = trim
    out["9_level_max_excursion_m"] = level["max_excursion_m"]
    out["9_level_drift_60_120s_m"] = level["drift_60_120_m"]
    out["6_turn_heading_change_60s_deg"] = float(np.degrees(yaw[at(60)] - yaw[0]))  # NED: - = left
    out["6_turn_altitude_change_60s_m"] = float(np.abs(altitude(turn)[: at(60) + 1] - 50.0).max())
    hold = runs["b0.9_hold"]
    out["7_b0.9_hold_max_altitude_error_m"] = float(np.abs(altitude(hold)[: at(120) + 1] - 100.0).max())
    out["7_b0.9_hold_max_pitch_deg"] = float(np.degrees(np.abs(hold["euler"][: at(120) + 1, 1])).max())
    out["7_b0.9_paper_cap_altitude_change_120s_m"] = float(altitude(runs["b0.9_paper_cap"])[at(120)] - 100.0)
    for prefix, name in (("9_dive", "dive"), ("9_stall_dive", "dive_flap_stall")):
        run = runs[name]
        pitch = np.degrees(run["euler"][at(30) : at(80) + 1, 1])
        out[f"{prefix}_sink_20_80s_mps"] = -mean_climb_mps(run, 20, 80)
        out[f"{prefix}_pitch_mean_deg"] = float(pitch.mean())
        out[f"{prefix}_pitch_span_30_80s_deg"] = float(pitch.max() - pitch.min())
    out["9_climb_20_80s_mps"] = mean_climb_mps(runs["climb"], 20, 80)
    out["cruise_pitch_deg"] = float(np.degrees(runs["cruise"]["euler"][at(120), 1]))
    out["cruise_climb_20_80s_mps"] = mean_climb_mps(runs["cruise"], 20, 80)
    return out


def plot(runs: dict, results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = DT * (1 + np.arange(TICKS))
    trim = results["9_level_trim_elevator"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    ax = axes[0, 0]
    named = (
        ("dive", "full nose-down, from 100 m"),
        ("dive_flap_stall", "nose-down at the flap stall (f = -0.49)"),
        ("climb", "full nose-up, from 50 m"),
        ("cruise", "neutral elevator"),
    )
    for name, label in named:
        ax.plot(t, altitude(runs[name]), label=label)
    ax.plot(t, altitude(runs[f"level_{trim:+.3f}"]), label=f"level trim (elevator {trim:+.3f})")
    ax.set(
        title="Paper preset at cruise (50 % thrust, servo 10 deg down)",
        xlabel="time (s)",
        ylabel="altitude (m)",
    )
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    for name, label in named:
        ax.plot(t, np.degrees(runs[name]["euler"][:, 1]), label=label.split(",")[0])
    ax.plot(t, np.degrees(runs[f"level_{trim:+.3f}"]["euler"][:, 1]), label="level trim")
    ax.set(title="Pitch at cruise", xlabel="time (s)", ylabel="pitch (deg)")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    for name in ("idle", "buoyancy_0.8", "buoyancy_0.7", "b0.9_hold", "b0.9_paper_cap"):
        h = altitude(runs[name])
        ax.plot(t, h - h[0], label=name)
    ax.set(title="Idle and low buoyancy (altitude change)", xlabel="time (s)", ylabel="m", ylim=(-150, 60))
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    for name in ("cruise", "full_throttle"):
        ax.plot(t, np.linalg.norm(runs[name]["velocity"], axis=-1), label=name)
    ax.set(title="Airspeed from rest, calm air", xlabel="time (s)", ylabel="m/s")
    ax.legend(fontsize=8)
    ax = axes[0, 2]
    turn = runs[f"turn_{trim:+.3f}"]
    ax.plot(turn["position"][:, 1], turn["position"][:, 0], label="full nose-left at level trim")
    for heading in WIND_DIRECTIONS_DEG:
        run = runs[f"wind_{heading:g}"]
        ax.plot(
            run["position"][:, 1],
            run["position"][:, 0],
            label=f"neutral, idle, 3 m/s wind to {heading:g} deg",
        )
    ax.set(title="Ground track (300 s)", xlabel="east (m)", ylabel="north (m)", aspect="equal")
    ax.legend(fontsize=7)
    ax = axes[1, 2]
    for name in ("trim_+250g", "trim_-250g", "idle"):
        ax.plot(t, np.degrees(runs[name]["euler"][:, 1]), label=name)
    ax.set(title="Pitch, idle, with trim mass", xlabel="time (s)", ylabel="pitch (deg)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


@dataclasses.dataclass
class Args:
    """Fly the physics spec's behaviour targets and print what each measured."""

    json: Path | None = None
    """Write the measurements and the static derivatives here as JSON."""
    plot: Path | None = None
    """Draw the behaviour-target flights here (PNG)."""
    set: tuple[str, ...] = ()
    """BlimpParams overrides for every flight, FIELD=VALUE or FIELD=X,Y,Z (an ablation)."""
    integrator: str | None = None
    """The integrator of every tick (blimpjax.physics.dynamics.INTEGRATORS; eval.bench.integrators compares
    them); default: the model's (DEFAULT_INTEGRATOR)."""
    substeps: int = 1
    """Steps of the integrator per 0.1 s tick."""
    hull_stations: int = 16
    """Gauss-Legendre stations of the hull's strip theory."""


def main(args: Args) -> dict:
    from blimpjax import BlimpParams
    from blimpjax.physics.derivatives import static_derivatives

    for path in (args.json, args.plot):  # fail before the flight, not after it
        if path is None:
            continue
        if path.is_dir():
            raise SystemExit(f"error: {path} is a folder; give a file name")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise SystemExit(f"error: cannot write {path}: {error.strerror}") from None
    from blimpjax.physics.dynamics import DEFAULT_INTEGRATOR, INTEGRATORS

    integrator = args.integrator or DEFAULT_INTEGRATOR
    if integrator not in INTEGRATORS or args.substeps < 1 or args.hull_stations < 1:
        raise SystemExit(
            f"error: --integrator must be one of {INTEGRATORS}, --substeps and --hull-stations >= 1"
        )
    overrides = parse_overrides(args.set)
    runs = fly(scenarios(overrides), integrator, args.substeps, args.hull_stations)
    results = measure(runs)
    params = BlimpParams(**{k: np.asarray(v, np.float32) for k, v in overrides.items()})
    results["10_static_derivatives_6mps"] = static_derivatives(params, airspeed_mps=6.0)
    if overrides:
        results["overrides"] = overrides
    if (integrator, args.substeps, args.hull_stations) != (DEFAULT_INTEGRATOR, 1, 16):
        numerics = {"integrator": integrator, "substeps": args.substeps}
        results["integrator"] = numerics | {"hull_stations": args.hull_stations}
    for name, value in results.items():
        if name in ("overrides", "integrator"):
            print(f"{name}: {value}")
        elif isinstance(value, dict):
            print(name + ": " + ", ".join(f"{k} {v:.3f}" for k, v in value.items()))
        else:
            print(f"{name:45s} {value:+.3f}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    if args.plot is not None:
        plot(runs, results, args.plot)
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
