"""How far the paper preset can climb and descend: the physics limit behind the trainer's success rate.

    python -m eval.score.descent SUB-COMMAND [FLAGS]   # SUB-COMMAND --help: its flags

Every sub-command prints its table and, with `--json OUT`, writes its numbers; `all` runs every
one in the order below and writes them all in one file (docs/eval/descent.json).

`commands`: constant commands from rest at 100 m (nominal blimp, calm air, no noise): the altitude
after `--seconds`, for thrust m0 = m1 in {0, 0.2, 0.5} and elevator f0 = f1 in {-1, -0.49, 0, +1}
(-0.49: the flaps at their 22 deg stall, the strongest nose-down). The full preset's actuators for
comparison: full thrust with full nose-down, and half thrust vectored straight down (servo -1),
after 60 s.

    python -m eval.score.descent commands --seconds 200

`turning`: the strongest descent while turning: the steady sink rate, airspeed, yaw rate and turn
radius per constant rudder command.

    python -m eval.score.descent turning --json /tmp/turning.json

`balance`: the vertical force balance (NED, + = down) after `--seconds` at thrust 0.5, full
nose-down: gas lift minus weight, the hull, and the fins with the motors, and the pitch moments.

    python -m eval.score.descent balance --seconds 200

`heuristic`: a hand-written heuristic on the paper's task (noise on, the paper's 7 incremental
actions): thrust to 50 %, rudder against the bearing, elevator against the altitude difference,
on `--episodes` episodes. Its success rate per band of target altitude is a reference for what a
simple controller reaches.

    python -m eval.score.descent heuristic --episodes 1000

`low-targets`: how the PID, the trainer's teacher (the PID in the agent's 7 actions) and each
`--policy` fly the low targets of the trainer's evaluation episodes (the first `--episodes` of
PRNGKey(10000), spawn at 100 m, targets below `--low-m`): mean altitude, thrust and elevator
command over the episode, success, and the mean planar distance to the target, the sink rate over
60-140 s, and the mean return under the main job's reward, with the altitude weights at 1 and with
the progress term in place of the tracking term, at discounts 0.98, 0.995 and 1. Where a policy's
thrust falls, the buoyant blimp climbs; where a controller that descends earns less than one that
does not, the reward itself says not to descend.

    python -m eval.score.descent low-targets --policy checkpoints/main-qrdqn/policy.npz --low-m 25

`heavy`: the paper preset's cruise at the thrust cap from rest at 50 m at 90, 85 and 80 % buoyancy,
per constant elevator: the lowest altitude and the altitude after `--seconds` (the robustness cells).

    python -m eval.score.descent heavy --seconds 300

`all`: every one of the above but `heavy`, with the flags of each.

    python -m eval.score.descent all --policy checkpoints/main-qrdqn/policy.npz --json docs/eval/descent.json
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated

import tyro

from blimpjax.physics.params import FLAP_STALL_COMMAND as FLAP_STALL
from eval.score.low_targets import low_targets_report
from train.common.launch import UsageError, check_flags, parse, run_cli
from train.common.rundir import writable_file, write_json

ELEVATORS = (-1.0, -FLAP_STALL, 0.0, 1.0)


@dataclasses.dataclass
class _Json:
    json: Path | None = None
    """Write the results here as JSON."""


@dataclasses.dataclass
class _Seconds:
    seconds: float = 200.0
    """Flight time (s) of the constant commands and before the force balance (the paper's episode: 200 s)."""


@dataclasses.dataclass
class _Episodes:
    episodes: int = 1000
    """Random-target episodes (drawn from PRNGKey(10000), as the trainer's evaluation)."""


@dataclasses.dataclass
class _LowTargets:
    policy: tuple[Path, ...] = ()
    """policy.npz files whose flight to low targets is profiled beside the PID's."""
    low_m: float = 60.0
    """Profile the episodes whose target is below this altitude (m)."""


@dataclasses.dataclass
class Commands(_Json, _Seconds):
    """Altitude after constant commands from rest at 100 m, and the full preset's descents."""


@dataclasses.dataclass
class Heavy(_Json, _Seconds):
    """Cruise at the thrust cap from rest at 50 m for a heavy blimp (90, 85, 80 % buoyancy) per elevator."""


@dataclasses.dataclass
class Turning(_Json):
    """The strongest descent's steady sink rate and turn radius per rudder command."""


@dataclasses.dataclass
class Balance(_Json, _Seconds):
    """The vertical forces and pitch moments after --seconds of the strongest full nose-down."""


@dataclasses.dataclass
class Heuristic(_Json, _Episodes):
    """A hand-written heuristic's success on the paper's task, per band of target altitude."""


@dataclasses.dataclass
class LowTargets(_Json, _LowTargets, _Episodes):
    """How the PID, the teacher and each --policy fly the low targets of the evaluation episodes."""


@dataclasses.dataclass
class All(_Json, _LowTargets, _Episodes, _Seconds):
    """Every investigation, in one JSON file."""


Investigation = Commands | Turning | Balance | Heuristic | LowTargets | Heavy | All

# the command line: one sub-command per investigation
Command = (
    Annotated[Commands, tyro.conf.subcommand("commands")]
    | Annotated[Turning, tyro.conf.subcommand("turning")]
    | Annotated[Balance, tyro.conf.subcommand("balance")]
    | Annotated[Heuristic, tyro.conf.subcommand("heuristic")]
    | Annotated[LowTargets, tyro.conf.subcommand("low-targets")]
    | Annotated[Heavy, tyro.conf.subcommand("heavy")]
    | Annotated[All, tyro.conf.subcommand("all")]
)


def fly(
    thrust, elevator, servo=None, seconds: float = 200.0, rudder=0.0, start=None, buoyancy=1.0, lowest=False
):
    """The nominal blimp (or one at `buoyancy`) after `seconds` of one constant command from rest at 100 m
    (or from the state `start`), calm air. `rudder` drives the rudders f2 = f3 and the tail motor m2 together,
    as the PID. With `lowest`, (the state, the lowest altitude on the way).

    `servo` defaults to the paper preset's fixed angle (thrust 10 deg below the x axis)."""
    import jax
    import jax.numpy as jnp

    from blimpjax import BlimpParams, rest_state, step
    from blimpjax.envs.config import PAPER_SERVO
    from blimpjax.physics.dynamics import F0, F1, F2, F3, M0, M1, M2, SERVO

    servo = PAPER_SERVO if servo is None else servo

    params = BlimpParams(buoyancy=buoyancy)
    command = (
        jnp.zeros(8)
        .at[jnp.array([M0, M1])]
        .set(thrust)
        .at[SERVO]
        .set(servo)
        .at[jnp.array([F0, F1])]
        .set(elevator)
    )
    command = command.at[jnp.array([M2, F2, F3])].set(rudder)
    state = rest_state(jnp.array([0.0, 0.0, -100.0]), 0.0) if start is None else start

    def tick(_, carry):
        s, low = carry
        s = step(params, s, command, 0.1)
        return s, jnp.minimum(low, -s.position_ned[2])

    state, low = jax.lax.fori_loop(0, round(seconds / 0.1), tick, (state, -state.position_ned[2]))
    return (state, low) if lowest else state


HEAVY_BUOYANCIES = (0.9, 0.85, 0.8)
HEAVY_ELEVATORS = (-FLAP_STALL, -0.25, 0.0, 0.25, FLAP_STALL, 1.0)


def heavy_cruise(seconds: float) -> list[dict]:
    """The paper preset's cruise at the thrust cap (0.5) with a constant elevator, from rest at 50 m (the
    square's altitude), for a heavy blimp (buoyancy 0.9, 0.85, 0.8; calm air, no noise): the lowest altitude
    on the way and the altitude after `seconds` (0: on the ground). The commands are set at once, faster
    than the agent's increments can: where this sinks to the ground, no command of the paper's actuators held
    constant keeps the blimp up."""
    import jax
    import jax.numpy as jnp

    from blimpjax import rest_state

    start = rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0)

    def one(buoyancy, elevator):
        end, low = fly(0.5, elevator, seconds=seconds, start=start, buoyancy=buoyancy, lowest=True)
        return jnp.maximum(low, 0.0), jnp.maximum(-end.position_ned[2], 0.0)

    b, e = jnp.array(HEAVY_BUOYANCIES), jnp.array(HEAVY_ELEVATORS)
    low, end = jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))(b, e)
    return [
        {
            "buoyancy": bu,
            "elevator": round(el, 3),
            "lowest_m": float(low[i, j]),
            "altitude_m": float(end[i, j]),
        }
        for i, bu in enumerate(HEAVY_BUOYANCIES)
        for j, el in enumerate(HEAVY_ELEVATORS)
    ]


def heavy_report(seconds: float) -> dict:
    """`heavy`: the heavy blimp's cruise table, printed."""
    rows = heavy_cruise(seconds)
    print(f"cruise at the thrust cap from rest at 50 m: lowest altitude / altitude after {seconds:g} s (m)")
    print(f"{'buoyancy':>9}" + "".join(f"{f'f0 = {e:+.2f}':>16}" for e in HEAVY_ELEVATORS))
    for b in HEAVY_BUOYANCIES:
        cells = [f"{r['lowest_m']:.1f} / {r['altitude_m']:.1f}" for r in rows if r["buoyancy"] == b]
        print(f"{b:>9.2f}" + "".join(f"{c:>16}" for c in cells))
    return {"seconds": seconds, "heavy_cruise": rows}


def constant_commands(seconds: float) -> list[dict]:
    import jax
    import jax.numpy as jnp

    def altitude_after(thrust, elevator):
        return -fly(thrust, elevator, seconds=seconds).position_ned[2]

    thrusts, elevators = jnp.array([0.0, 0.2, 0.5]), jnp.array(ELEVATORS)
    grid = jax.jit(jax.vmap(jax.vmap(altitude_after, (None, 0)), (0, None)))(thrusts, elevators)
    return [
        {"thrust": round(float(t), 3), "elevator": round(float(e), 3), "altitude_m": float(grid[i, j])}
        for i, t in enumerate(thrusts)
        for j, e in enumerate(elevators)
    ]


TURN_RUDDERS = (0.0, 0.02, 0.05, 0.1, 0.2)


def turning_descents(settle_s: float = 120.0, measure_s: float = 30.0) -> list[dict]:
    """The paper preset's strongest descent (thrust 0.5, elevators at the flap stall) while turning:
    per constant rudder command, the steady sink rate, airspeed, yaw rate and turn radius, measured
    over `measure_s` after `settle_s` from rest at 250 m (nominal blimp, calm air, no noise). Turning raises
    the nose, so a descent that circles sinks slower than a straight one."""
    import jax
    import jax.numpy as jnp

    from blimpjax import rest_state

    # high enough to settle and still fly through 100 m
    high = rest_state(jnp.array([0.0, 0.0, -250.0]), 0.0)

    def measure(rudder):
        settled = fly(0.5, -FLAP_STALL, seconds=settle_s, rudder=rudder, start=high)
        end = fly(0.5, -FLAP_STALL, seconds=measure_s, rudder=rudder, start=settled)
        yaw_rate = jnp.abs(end.angular_velocity_body[2])
        return (end.position_ned[2] - settled.position_ned[2]) / measure_s, end.velocity_body[0], yaw_rate

    sink, forward, yaw_rate = jax.jit(jax.vmap(measure))(jnp.array(TURN_RUDDERS))
    return [
        {
            "rudder": r,
            "sink_rate_mps": float(sink[i]),
            "forward_speed_mps": float(forward[i]),
            "yaw_rate_rps": float(yaw_rate[i]),
            "turn_radius_m": float(forward[i] / yaw_rate[i]) if yaw_rate[i] > 1e-4 else None,
        }
        for i, r in enumerate(TURN_RUDDERS)
    ]


def full_preset_descents(seconds: float = 60.0) -> list[dict]:
    """Altitude after `seconds` from rest at 100 m with the full preset's thrust and servo."""
    import jax

    cases = [(1.0, 0.0, -1.0), (0.5, -1.0, 0.0)]  # (thrust, servo, elevator)
    altitude_after = jax.jit(lambda t, sv, e: -fly(t, e, servo=sv, seconds=seconds).position_ned[2])
    return [
        {
            "thrust": t,
            "servo": sv,
            "elevator": e,
            "seconds": seconds,
            "altitude_m": float(altitude_after(t, sv, e)),
        }
        for t, sv, e in cases
    ]


def force_balance(seconds: float, thrust: float = 0.5, elevator: float = -1.0) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from blimpjax import BlimpParams
    from blimpjax.physics.atmosphere import isa
    from blimpjax.physics.forces import actuator_forces, hull_forces, restoring_forces
    from blimpjax.physics.frames import euler_from_quat, rotation_matrix

    params = BlimpParams()
    state = jax.jit(lambda: fly(thrust, elevator, seconds=seconds))()
    rot = rotation_matrix(state.quaternion)
    rho_air, rho_helium = isa(-state.position_ned[2], params.temperature_offset)
    v, w = state.velocity_body, state.angular_velocity_body  # calm air: airspeed = ground speed
    parts = {
        "lift_minus_weight": restoring_forces(params, rho_air, rho_helium, rot[2]),
        "hull": hull_forces(params, rho_air, v, w),
        "fins_and_motors": actuator_forces(params, rho_air, state.actuators, v, w),
    }
    out = {
        "thrust": thrust,
        "elevator": elevator,
        "pitch_deg": float(np.degrees(euler_from_quat(state.quaternion)[1])),
        "sink_rate_mps": float((rot @ v)[2]),
        "airspeed_mps": float(jnp.linalg.norm(v)),
    }
    for name, (force, moment) in parts.items():
        out[f"{name}_down_n"] = float((rot @ force)[2])
        out[f"{name}_pitch_moment_nm"] = float(moment[1])
    return out


def heuristic_action(obs):
    """Paper actions: move the actuator that is furthest from where the heuristic wants it."""
    import jax.numpy as jnp

    from blimpjax.envs.blimp import action_toward

    thrust, elevator, rudder = obs[0], obs[3], obs[4]
    bearing, altitude_difference = obs[6], obs[7]  # + = target to the right / below
    # nose down toward a target below, within the flap's stall (past it the flaps lose lift)
    wanted_elevator = jnp.clip(-5.0 * altitude_difference, -FLAP_STALL, FLAP_STALL)
    want = jnp.array([0.5, wanted_elevator, jnp.clip(-4.0 * bearing, -1, 1)])
    error = want - jnp.array([thrust, elevator, rudder])
    return action_toward(error, jnp.array([0.05, 0.125, 0.125]))  # in increments per 0.5 s step


def heuristic_success(episodes: int) -> dict:
    import jax
    import numpy as np

    from blimpjax import EnvConfig
    from train.common.evaluate import evaluate_policy, success_by_altitude

    run = jax.jit(lambda key: evaluate_policy(heuristic_action, EnvConfig(), key, episodes))
    out = run(jax.random.PRNGKey(10_000))
    reached, altitude = np.asarray(out["reached"]), np.asarray(out["target_altitude_m"])
    return {
        "success_rate": float(reached.mean()),
        "success_by_target_altitude": success_by_altitude(reached, altitude),
    }


def commands_report(seconds: float) -> dict:
    """`commands`: the constant-command table and the full preset's descents, printed."""
    rows = constant_commands(seconds)
    print(f"altitude (m) after {seconds:g} s of a constant command, from rest at 100 m (nominal, calm air):")
    print(f"{'thrust':>8}" + "".join(f"{f'f0 = {e:+.2f}':>12}" for e in ELEVATORS))
    for t in (0.0, 0.2, 0.5):
        print(f"{t:>8.1f}" + "".join(f"{r['altitude_m']:>12.1f}" for r in rows if r["thrust"] == t))
    full = full_preset_descents()
    for r in full:
        print(
            f"full preset: thrust {r['thrust']:.1f}, servo {r['servo']:+.0f}, f0 {r['elevator']:+.0f}: "
            f"{r['altitude_m']:.1f} m after {r['seconds']:g} s"
        )
    return {"seconds": seconds, "constant_commands": rows, "full_preset": full}


def turning_report() -> dict:
    """`turning`: the strongest descent while turning, printed."""
    turning = turning_descents()
    print(
        "\nthe strongest descent (thrust 0.5, f0 at the flap stall) while turning, steady state "
        "(nominal, calm air):"
    )
    for r in turning:
        radius = "straight" if r["turn_radius_m"] is None else f"radius {r['turn_radius_m']:.0f} m"
        print(
            f"  rudder {r['rudder']:.2f}: sinks {r['sink_rate_mps']:.2f} m/s at "
            f"{r['forward_speed_mps']:.2f} m/s, "
            f"yaw rate {r['yaw_rate_rps']:.3f} rad/s, {radius}"
        )
    return {"turning_descents": turning}


def balance_report(seconds: float) -> dict:
    """`balance`: the force balance after `seconds` at thrust 0.5, full nose-down, printed."""
    balance = force_balance(seconds)
    print(
        f"\nafter {seconds:g} s at thrust 0.5, f0 = -1: pitch {balance['pitch_deg']:.1f} deg, "
        f"airspeed {balance['airspeed_mps']:.2f} m/s, sinking {balance['sink_rate_mps']:.2f} m/s"
    )
    for name in ("lift_minus_weight", "hull", "fins_and_motors"):
        print(
            f"  {name:18s} vertical force {balance[f'{name}_down_n']:+6.2f} N (+ = down), "
            f"pitch moment {balance[f'{name}_pitch_moment_nm']:+6.2f} N m (+ = nose up)"
        )
    return {"seconds": seconds, "force_balance": balance}


def heuristic_report(episodes: int) -> dict:
    """`heuristic`: the heuristic's success on `episodes` episodes, printed."""
    heuristic = heuristic_success(episodes)
    print(
        f"\nheuristic on the paper task ({episodes} episodes, noise on): success "
        f"{heuristic['success_rate']:.1%}"
    )
    print(
        "  by target altitude: "
        + "  ".join(f"{k} m {v:.0%}" for k, v in heuristic["success_by_target_altitude"].items())
    )
    return {"heuristic": heuristic}


def check(args: Investigation) -> None:
    """The flags' values, before anything flies: one UsageError for the first bad one."""
    if isinstance(args, _Seconds):
        check_flags(args, ["seconds"], lambda v: 0 < v < math.inf, "> 0 and finite")
    if isinstance(args, _Episodes):
        check_flags(args, ["episodes"], lambda v: v >= 1, ">= 1")
    if isinstance(args, _LowTargets):
        from blimpjax.envs.config import make_config

        lowest = float(make_config("paper").target_altitude_range_m[0])
        check_flags(args, ["low_m"], lambda v: v > lowest, f"above the lowest target altitude, {lowest:g} m")
        for path in args.policy:
            if not path.is_file():
                raise UsageError(f"--policy {path} does not exist")
    if args.json is not None:
        writable_file(args.json, "--json")


def main(args: Investigation) -> dict:
    """Run the sub-command `args` names (every investigation for `all`) and write its JSON."""
    check(args)
    every = isinstance(args, All)
    result = {}
    if every or isinstance(args, Commands):
        result |= commands_report(args.seconds)
    if every or isinstance(args, Turning):
        result |= turning_report()
    if every or isinstance(args, Balance):
        result |= balance_report(args.seconds)
    if every or isinstance(args, Heuristic):
        result |= heuristic_report(args.episodes)
    if every or isinstance(args, LowTargets):
        result |= low_targets_report(args.policy, args.episodes, args.low_m)
    if isinstance(args, Heavy):
        result |= heavy_report(args.seconds)
    if args.json is not None:
        write_json(args.json, result)
    return result


def cli(argv: list[str] | None = None) -> int:
    """The command line: exit status 0, or 2 with one `error:` line for a bad flag."""
    return run_cli(lambda: main(parse(Command, argv)))


if __name__ == "__main__":
    raise SystemExit(cli())
