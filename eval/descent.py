"""How far the paper preset can climb and descend: the physics limit behind the trainer's success rate.

    python -m eval.descent [--seconds 200] [--episodes 1000] [--json OUT]

1. Constant commands from rest at 100 m (nominal blimp, calm air, no noise): the altitude after
   `--seconds`, for thrust m0 = m1 in {0, 0.2, 0.5} and elevator f0 = f1 in {-1, -0.49, 0, +1}
   (-0.49: the flaps at their 22 deg stall, the strongest nose-down).
   The full preset's actuators for comparison: full thrust with full nose-down, and half thrust
   vectored straight down (servo -1), after 60 s.
   The strongest descent while turning: the steady sink rate per constant rudder command.
2. The vertical force balance (NED, + = down) after 200 s at thrust 0.5, full nose-down: gas lift
   minus weight, the hull, and the fins with the motors, and the pitch moments.
3. A hand-written heuristic on the paper's task (noise on, the paper's 7 incremental actions):
   thrust to 50 %, rudder against the bearing, elevator against the altitude difference. Its
   success rate per band of target altitude is a reference for what a simple controller reaches.
4. How the PID, the trainer's teacher (the PID in the agent's 7 actions) and each `--policy` fly
   the low targets of the trainer's evaluation episodes (PRNGKey(10000), spawn at 100 m, targets
   below `--low-m`): mean altitude, thrust and elevator command over the episode, success, and
   the mean planar distance to the target, the sink rate over 60-140 s, and
   the mean return under the main job's reward, with the altitude weights at 1 and with the
   progress term in place of the tracking term, at discounts
   0.98, 0.995 and 1. Where a policy's thrust falls, the buoyant blimp climbs; where a controller
   that descends earns less than one that does not, the reward itself says not to descend.

    python -m eval.descent --policy checkpoints/main-qrdqn/policy.npz --json docs/eval/descent.json
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from blimpjax.params import FLAP_STALL_COMMAND as FLAP_STALL
from train.explore import TeacherController
from train.launch import UsageError, parse, run_cli
from train.rundir import writable_file, write_json

ELEVATORS = (-1.0, -FLAP_STALL, 0.0, 1.0)


@dataclasses.dataclass
class Args:
    """Measure the climb and descent the paper preset allows."""

    seconds: float = 200.0
    """Flight time of the constant-command runs (the paper's episode is 200 s)."""
    episodes: int = 1000
    """Random-target episodes for the heuristic."""
    json: Path | None = None
    """Write the results here as JSON."""
    policy: tuple[Path, ...] = ()
    """policy.npz files whose flight to low targets is profiled beside the PID's."""
    low_m: float = 60.0
    """Profile the episodes whose target is below this altitude."""


def fly(thrust, elevator, servo=None, seconds: float = 200.0, rudder=0.0, start=None):
    """The nominal blimp after `seconds` of one constant command from rest at 100 m (or from the
    state `start`), calm air. `rudder` drives the rudders f2 = f3 and the tail motor m2 together, as the PID.

    `servo` defaults to the paper preset's fixed angle (thrust 10 deg below the x axis)."""
    import jax
    import jax.numpy as jnp

    from blimpjax import BlimpParams, rest_state, step
    from blimpjax.config import PAPER_SERVO
    from blimpjax.dynamics import F0, F1, F2, F3, M0, M1, M2, SERVO

    servo = PAPER_SERVO if servo is None else servo

    params = BlimpParams()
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
    return jax.lax.fori_loop(0, round(seconds / 0.1), lambda _, s: step(params, s, command, 0.1), state)


def constant_commands(seconds: float) -> list[dict]:
    import jax
    import jax.numpy as jnp

    altitude_after = lambda thrust, elevator: -fly(thrust, elevator, seconds=seconds).position_ned[2]  # noqa: E731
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
    from blimpjax.atmosphere import isa
    from blimpjax.forces import actuator_forces, hull_forces, restoring_forces
    from blimpjax.frames import euler_from_quat, rotation_matrix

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

    thrust, elevator, rudder = obs[0], obs[3], obs[4]
    bearing, altitude_difference = obs[6], obs[7]  # + = target to the right / below
    # past it the flaps lose lift
    elevator = jnp.clip(-5.0 * altitude_difference, -FLAP_STALL, FLAP_STALL)
    want = jnp.array([0.5, elevator, jnp.clip(-4.0 * bearing, -1, 1)])
    error = want - jnp.array([thrust, elevator, rudder])
    scaled = jnp.abs(error) / jnp.array([0.05, 0.125, 0.125])  # in increments per 0.5 s step
    channel = jnp.argmax(scaled)
    up = error[channel] > 0
    action = jnp.where(
        channel == 0, jnp.where(up, 1, 2), jnp.where(channel == 1, jnp.where(up, 3, 4), jnp.where(up, 5, 6))
    )
    return jnp.where(scaled[channel] < 0.5, 0, action)


def heuristic_success(episodes: int) -> dict:
    import jax
    import numpy as np

    from blimpjax import EnvConfig
    from train.evaluate import evaluate_policy, success_by_altitude

    run = jax.jit(lambda key: evaluate_policy(heuristic_action, EnvConfig(), key, episodes))
    out = run(jax.random.PRNGKey(10_000))
    reached, altitude = np.asarray(out["reached"]), np.asarray(out["target_altitude_m"])
    return {
        "success_rate": float(reached.mean()),
        "success_by_target_altitude": success_by_altitude(reached, altitude),
    }


PROFILE_S = (0, 10, 20, 40, 60, 100, 150, 200)
SINK_WINDOW_S = (60, 140)


# The rewards whose returns the profile reports: the main job's, with the altitude weights at 1,
# and the progress term alone (no tracking term: success, action penalty and approach speed).
RETURN_REWARDS = {
    "main job": {},
    "navigate_z = hover_z = 1": {"navigate_z": 1.0, "hover_z": 1.0},
    "w_track = 0, w_progress = 1": {"w_track": 0.0, "w_progress": 1.0},
}
RETURN_GAMMAS = (0.98, 0.995, 1.0)


def low_target_profile(policies: tuple[Path, ...], episodes: int, low_m: float) -> dict:
    """Per controller ("pid", "teacher": the PID in the agent's actions, and each policy file), the
    mean altitude, thrust m0 and elevator f0 at the times PROFILE_S over the evaluation episodes
    whose target is below `low_m`, their success rate, and their mean return under each of
    RETURN_REWARDS discounted by each of RETURN_GAMMAS (the objective a Q-learner maximises)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from blimpjax.config import make_config
    from blimpjax.controllers import PIDController, load_controller
    from blimpjax.env import BlimpEnv
    from blimpjax.rollout import rollout

    config = make_config("paper")
    env = BlimpEnv(config.replace(auto_reset=False))
    start = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(10_000), episodes))
    low = np.flatnonzero(-np.asarray(start.info["target_ned"][:, 2]) < low_m)
    start = jax.tree.map(lambda x: x[low], start)

    def record(state, extra, alive):
        command = state.info["command"]
        altitude = -state.pipeline_state.position_ned[2]
        planar = jnp.linalg.norm(state.pipeline_state.position_ned[:2] - state.info["target_ned"][:2])
        reached = state.metrics["reward_success"] * alive
        return jnp.stack([altitude, command[0], command[4], state.reward * alive, reached, planar])

    def fly(controller, config_):  # the reward weights change the returns, not the flight
        env = BlimpEnv(config_.replace(auto_reset=False))
        return jax.vmap(lambda s: rollout(env, controller, s, config.episode_steps, record)[1])(start)

    controllers = {"pid": PIDController(env.config), "teacher": TeacherController(env.config)}
    try:
        controllers |= {str(p): load_controller(str(p), backend="jax", noise=True) for p in policies}
    except ValueError as error:
        raise UsageError(str(error)) from None
    step_at = lambda t: min(round(t / (config.ticks_per_step * config.dt)), config.episode_steps) - 1  # noqa: E731
    steps, sink_steps = [step_at(t) for t in PROFILE_S], [step_at(t) for t in SINK_WINDOW_S]
    result = {
        "episodes": int(len(low)),
        "mean_target_altitude_m": float(np.mean(-np.asarray(start.info["target_ned"][:, 2]))),
    }
    for name, controller in controllers.items():
        flown = jax.jit(lambda cfg, c=controller: fly(c, cfg))
        returns = {}
        for label, weights in RETURN_REWARDS.items():
            full = np.asarray(flown(make_config("paper", **weights)))  # (episodes, steps, 6)
            rewards = full[..., 3]
            returns[label] = {
                f"{g:g}": float(np.mean(rewards @ g ** np.arange(rewards.shape[1]))) for g in RETURN_GAMMAS
            }
        trace = full[:, np.maximum(steps, 0)]
        result[name] = {
            "time_s": list(PROFILE_S),
            "altitude_m": trace[..., 0].mean(0).round(1).tolist(),
            "thrust": trace[..., 1].mean(0).round(3).tolist(),
            "elevator": trace[..., 2].mean(0).round(3).tolist(),
            "planar_distance_m": trace[..., 5].mean(0).round(1).tolist(),
            # the mean sink rate over SINK_WINDOW_S, where every controller here holds its descent
            "sink_rate_mps": float(
                np.mean(full[:, sink_steps[0], 0] - full[:, sink_steps[1], 0]) / np.diff(SINK_WINDOW_S)[0]
            ),
            "success_rate": float(np.mean(full[..., 4].max(axis=1))),
            "returns": returns,
        }
    return result


def main(args: Args) -> dict:
    if args.seconds <= 0 or args.episodes < 1:
        raise UsageError("--seconds must be > 0 and --episodes >= 1")
    if args.json is not None:
        writable_file(args.json, "--json")
    for path in args.policy:
        if not path.is_file():
            raise UsageError(f"--policy {path} does not exist")
    rows = constant_commands(args.seconds)
    print(
        f"altitude (m) after {args.seconds:g} s of a constant command, from rest at 100 m (nominal, "
        f"calm air):"
    )
    print(f"{'thrust':>8}" + "".join(f"{f'f0 = {e:+.2f}':>12}" for e in ELEVATORS))
    for t in (0.0, 0.2, 0.5):
        print(f"{t:>8.1f}" + "".join(f"{r['altitude_m']:>12.1f}" for r in rows if r["thrust"] == t))
    full = full_preset_descents()
    for r in full:
        print(
            f"full preset: thrust {r['thrust']:.1f}, servo {r['servo']:+.0f}, f0 {r['elevator']:+.0f}: "
            f"{r['altitude_m']:.1f} m after {r['seconds']:g} s"
        )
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
    balance = force_balance(args.seconds)
    print(
        f"\nafter {args.seconds:g} s at thrust 0.5, f0 = -1: pitch {balance['pitch_deg']:.1f} deg, "
        f"airspeed {balance['airspeed_mps']:.2f} m/s, sinking {balance['sink_rate_mps']:.2f} m/s"
    )
    for name in ("lift_minus_weight", "hull", "fins_and_motors"):
        print(
            f"  {name:18s} vertical force {balance[f'{name}_down_n']:+6.2f} N (+ = down), "
            f"pitch moment {balance[f'{name}_pitch_moment_nm']:+6.2f} N m (+ = nose up)"
        )
    heuristic = heuristic_success(args.episodes)
    print(
        f"\nheuristic on the paper task ({args.episodes} episodes, noise on): success "
        f"{heuristic['success_rate']:.1%}"
    )
    print(
        "  by target altitude: "
        + "  ".join(f"{k} m {v:.0%}" for k, v in heuristic["success_by_target_altitude"].items())
    )
    profile = low_target_profile(args.policy, args.episodes, args.low_m)
    print(
        f"\nflying the {profile['episodes']} targets below {args.low_m:g} m (mean "
        f"{profile['mean_target_altitude_m']:.1f} m) "
        "from 100 m: mean altitude / thrust / elevator at"
    )
    print(f"{'':>40}" + "".join(f"{f'{t} s':>18}" for t in PROFILE_S))
    names = ["pid", "teacher", *map(str, args.policy)]
    for name in names:
        row = profile[name]
        cells = (
            f"{a:5.1f} {m:.2f} {e:+.2f}"
            for a, m, e in zip(row["altitude_m"], row["thrust"], row["elevator"], strict=True)
        )
        print(f"{name[-40:]:>40}" + "".join(f"{c:>18}" for c in cells))
    window = f"{SINK_WINDOW_S[0]}-{SINK_WINDOW_S[1]} s"
    print(f"mean planar distance to the target (m) at the same times, and the sink rate over {window}:")
    for name in names:
        row = profile[name]
        cells = "".join(f"{d:>18.1f}" for d in row["planar_distance_m"])
        print(f"{name[-40:]:>40}{cells}   sink {row['sink_rate_mps']:.2f} m/s")
    print(
        "\nsuccess, and mean return (discount "
        + " / ".join(f"{g:g}" for g in RETURN_GAMMAS)
        + ") on those episodes:"
    )
    for name in names:
        row = profile[name]
        cells = "".join(
            f"  {label}: " + " / ".join(f"{v:7.1f}" for v in row["returns"][label].values())
            for label in RETURN_REWARDS
        )
        print(f"{name[-40:]:>40}  success {row['success_rate']:5.1%}{cells}")
    result = {
        "seconds": args.seconds,
        "constant_commands": rows,
        "full_preset": full,
        "turning_descents": turning,
        "force_balance": balance,
        "heuristic": heuristic,
        "low_target_profile": profile,
    }
    if args.json is not None:
        write_json(args.json, result)
    return result


if __name__ == "__main__":
    raise SystemExit(run_cli(lambda: main(parse(Args, None))))
