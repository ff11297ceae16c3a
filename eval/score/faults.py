"""The onboard numpy controller flies the JAX simulator through a sensor-fault model: a task's metrics, the
faults the controller saw and how long its failsafe flew.

    python -m eval.score.faults checkpoints/main-qrdqn/policy.npz --task square --fault gps-dropout:5@60
    python -m eval.score.faults checkpoints/robust-qrdqn/policy.npz --fault delay:0.3 --json delay.json
    python -m eval.score.faults checkpoints/main-qrdqn/policy.npz --compare-env   # no fault: equals the env's

Each policy step (0.5 s) the simulator's true state becomes the controller's measurements (position and
velocity NED, the attitude quaternion, the target), the faults change them, `OnboardController.step`
decides, and the simulator flies the decision's tick commands through `BlimpEnv.step_with`: the env's own
physics, clip and episode ends. The task's waypoints are `eval.score.tasks`'s. The measurements are the
truth without the env's observation noise, and the actuator noise is off, so that with no fault the flight
is the env's flight of the same policy (`--compare-env` says how close).

Faults (`--fault`, several allowed; times in s of simulated flight, `@START` default 0):
- `gps-dropout:D@T`: no position and no velocity (None, a GPS without a fix) for D s from T;
- `nan:WHAT:D@T`: WHAT (position, velocity, attitude or target) all NaN for D s from T;
- `position-step:M[:D]@T`: the measured position M m north of the truth from T (for D s, or to the end): a
  bias from T = 0, a jump later;
- `delay:S[@T]`: every measurement S s late (in ticks of 0.1 s) from T on;
- `imu-freeze:D@T`: the attitude frozen at its value at T for D s.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from eval.score.tasks import TASKS, Condition, check_condition, cli_main, stack_params, task_metrics
from train.common.launch import UsageError
from train.common.rundir import writable_file, write_json

KINDS = ("gps-dropout", "nan", "position-step", "delay", "imu-freeze")
NAN_TARGETS = ("position", "velocity", "attitude", "target")
GRAMMAR = (
    "gps-dropout:D@T, nan:position|velocity|attitude|target:D@T, position-step:M[:D]@T, delay:S[@T] or "
    "imu-freeze:D@T (s and m; @T defaults to 0)"
)


@dataclasses.dataclass(frozen=True)
class Fault:
    """One fault of the model: `kind` (KINDS) from `start_s` for `duration_s` (inf: to the end), with its
    `what` (nan: the measurement) and `value` (position-step: m north; delay: s)."""

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf
    what: str = ""
    value: float = 0.0

    def active(self, time_s: float) -> bool:
        return self.start_s - 1e-9 <= time_s < self.start_s + self.duration_s - 1e-9


def parse_fault(spec: str) -> Fault:
    """A `--fault` spec as a `Fault`; anything else is a UsageError naming the spec and the grammar."""

    def bad(why: str) -> UsageError:
        return UsageError(f"--fault {spec!r}: {why}; the faults are {GRAMMAR}")

    body, _, start = spec.partition("@")
    kind, *args = body.split(":")
    if kind not in KINDS:
        return _raise(bad(f"unknown fault {kind!r}"))
    try:
        start_s = float(start) if start else 0.0
        numbers = [float(a) for a in args if a not in NAN_TARGETS]
    except ValueError:
        return _raise(bad("a number did not read as one"))
    if not (math.isfinite(start_s) and start_s >= 0.0):
        return _raise(bad("the start must be a time >= 0 s"))
    if any(not math.isfinite(x) for x in numbers):
        return _raise(bad("every number must be finite"))
    if kind in ("gps-dropout", "imu-freeze"):
        if len(args) != 1 or numbers[0] <= 0.0:
            return _raise(bad(f"{kind} takes one duration > 0 s"))
        return Fault(kind, start_s, numbers[0])
    if kind == "nan":
        if len(args) != 2 or args[0] not in NAN_TARGETS or len(numbers) != 1 or numbers[0] <= 0.0:
            return _raise(bad(f"nan takes the measurement ({', '.join(NAN_TARGETS)}) and a duration > 0 s"))
        return Fault(kind, start_s, numbers[0], what=args[0])
    if kind == "position-step":
        if not 1 <= len(args) <= 2 or (len(numbers) == 2 and numbers[1] <= 0.0):
            return _raise(bad("position-step takes metres north and an optional duration > 0 s"))
        return Fault(kind, start_s, numbers[1] if len(numbers) == 2 else math.inf, value=numbers[0])
    if len(args) != 1 or not 0.0 < numbers[0] <= 10.0:  # delay
        return _raise(bad("delay takes one lag in (0, 10] s"))
    return Fault(kind, start_s, value=numbers[0])


def _raise(error: Exception):
    raise error


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What the flight controller is handed: NED m, NED m/s, [w, x, y, z], NED m (None: missing)."""

    position_ned_m: np.ndarray | None
    velocity_ned_mps: np.ndarray | None
    attitude: np.ndarray
    target_ned_m: np.ndarray
    actuators: np.ndarray


def measure(history: list[Measurement], tick_s: float, time_s: float, faults: list[Fault]) -> Measurement:
    """The measurement at `time_s` through `faults`; `history` holds the truth at every tick so far (the
    last at `time_s`)."""
    lag = sum(f.value for f in faults if f.kind == "delay" and f.active(time_s))
    index = max(0, len(history) - 1 - round(lag / tick_s))
    m = history[index]
    position, velocity, attitude, target = m.position_ned_m, m.velocity_ned_mps, m.attitude, m.target_ned_m
    for f in faults:
        if not f.active(time_s):
            continue
        if f.kind == "gps-dropout":
            position = velocity = None
        elif f.kind == "position-step" and position is not None:
            position = position + np.array([f.value, 0.0, 0.0])
        elif f.kind == "imu-freeze":
            attitude = history[min(len(history) - 1, round(f.start_s / tick_s))].attitude
        elif f.kind == "nan":
            nan = {"position": 3, "velocity": 3, "attitude": 4, "target": 3}[f.what]
            values = np.full(nan, np.nan)
            if f.what == "position":
                position = values
            elif f.what == "velocity":
                velocity = values
            elif f.what == "attitude":
                attitude = values
            else:
                target = values
    return Measurement(position, velocity, attitude, target, m.actuators)


def fly(
    policy: str,
    task_name: str,
    faults: list[Fault],
    condition: Condition,
    seed: int = 0,
    duration_s: float | None = None,
    failsafe=None,
) -> dict:
    """One onboard flight of `policy` through `task_name` under `faults`: the flight's samples (as
    `eval.score.tasks.fly_task` returns them) and the controller's decisions (`mode`, `fault`, per step)."""
    import jax
    import jax.numpy as jnp
    from flax import struct

    from blimpjax.control.controllers import load_controller
    from blimpjax.envs.blimp import BlimpEnv, idle_command
    from blimpjax.onboard.loop import OnboardController
    from blimpjax.physics import dynamics
    from blimpjax.physics.frames import enu_to_ned, euler_from_quat, rotation_matrix
    from eval.score.metrics import advance_waypoint, target_index
    from eval.view.recording import flight_samples

    task = TASKS[task_name]
    onboard = OnboardController.from_npz(policy, failsafe=failsafe)
    if onboard.residual:
        raise UsageError(
            f"{policy}: a residual policy sends a PID command every tick; eval.score.faults flies policies "
            "that move the command once per step"
        )
    base = load_controller(policy, noise=False).config
    duration_s = task.duration_s if duration_s is None else duration_s
    steps = max(1, round(duration_s / (base.ticks_per_step * base.dt)))
    cfg = base.replace(auto_reset=False, episode_steps=steps)
    env = BlimpEnv(cfg)
    waypoints_ned = jnp.stack([enu_to_ned(jnp.asarray(w, jnp.float32)) for w in task.waypoints_enu])
    total, k = task.total_registrations, len(task.waypoints_enu)

    def sensed(blimp, target_ned):
        """What the sensors see of a blimp (JAX): the `Measurement`'s fields, truthfully."""
        velocity_ned = rotation_matrix(blimp.quaternion) @ blimp.velocity_body
        return (blimp.position_ned, velocity_ned, blimp.quaternion, target_ned, blimp.actuators)

    @struct.dataclass
    class Replay:
        """A tick controller that sends the onboard decision's tick commands, one per tick, and records the
        truth at each tick's start (the measurements at 0.1 s resolution)."""

        commands: jax.Array

        def tick(self, carry, blimp, target_ned, command):
            i, seen = carry
            seen = jax.tree.map(lambda s, v: s.at[i].set(v), seen, sensed(blimp, target_ned))
            return (i + 1, seen), self.commands[i]

    @jax.jit
    def advance(state, commands, index):
        now = sensed(state.pipeline_state, state.info["target_ned"])
        empty = jax.tree.map(lambda v: jnp.zeros((cfg.ticks_per_step, *v.shape)), now)
        new, (_, seen) = env.step_with(state, Replay(commands), (jnp.int32(0), empty))
        index = advance_waypoint(
            index, new.pipeline_state.position_ned, waypoints_ned, task.switch_radius_m, total
        )
        new = env.retarget(new, waypoints_ned[target_index(index, k, total)])
        roll, pitch, yaw = euler_from_quat(new.pipeline_state.quaternion)
        sample = {**flight_samples(new, index), "euler_rad": jnp.stack([roll, pitch, yaw])}
        return new, index, seen, sensed(new.pipeline_state, new.info["target_ned"]), sample

    spawn_ned = enu_to_ned(jnp.asarray(task.spawn_enu, jnp.float32))
    blimp = dynamics.rest_state(spawn_ned, jnp.deg2rad(task.spawn_heading_deg)).replace(
        actuators=idle_command(cfg)
    )
    params = jax.tree.map(lambda x: x[0], stack_params([condition]))
    state = env.start(jax.random.PRNGKey(seed), blimp, params, waypoints_ned[0])
    index = jnp.int32(0)

    def truth(values) -> Measurement:
        return Measurement(*(np.asarray(a, np.float64) for a in values))

    history = [truth(sensed(state.pipeline_state, state.info["target_ned"]))]  # one per tick, from 0 s
    onboard.reset()
    command = onboard.idle_command()
    samples, modes, reasons, non_finite = [], [], [], 0
    step_s, tick_s = cfg.ticks_per_step * cfg.dt, cfg.dt
    for step in range(steps):
        m = measure(history, tick_s, step * step_s, faults)
        decision = onboard.step(
            m.position_ned_m, m.velocity_ned_mps, m.attitude, command, m.target_ned_m, m.actuators
        )
        non_finite += int(not np.all(np.isfinite(decision.tick_commands)))
        modes.append(decision.mode)
        reasons.append(decision.fault)
        state, index, seen, end, sample = advance(state, jnp.asarray(decision.tick_commands), index)
        samples.append(sample)
        # the truth at every tick of the step but its first (already held), and at the step's end
        seen = [np.asarray(a) for a in seen]
        history += [truth([a[i] for a in seen]) for i in range(1, cfg.ticks_per_step)] + [truth(end)]
        command = decision.command
        if bool(state.done):
            break
    run = {name: np.stack([np.asarray(s[name]) for s in samples]) for name in samples[0]}
    run["time_s"] = (np.arange(len(samples)) + 1) * step_s
    return {
        "run": run,
        "modes": modes,
        "faults": reasons,
        "non_finite_commands": non_finite,
        "step_s": step_s,
    }


def failsafe_summary(flight: dict) -> dict:
    """Time in each mode, the longest failsafe (hold or safe, in a row) and the faults seen (their reasons
    without the numbers, with the steps each was reported)."""
    step_s, modes = flight["step_s"], flight["modes"]
    longest = run_ = 0
    for mode in modes:
        run_ = run_ + 1 if mode in ("hold", "safe") else 0
        longest = max(longest, run_)
    seen = Counter()
    for reason in flight["faults"]:
        for part in (reason or "").split("; "):
            if part:  # the reason without its numbers: "position_ned_m missing: dead-reckoned"
                seen[_NUMBER.sub("", part).strip()] += 1
    counts = Counter(modes)
    return {
        "seconds_in_mode": {
            mode: counts[mode] * step_s for mode in ("policy", "dead-reckoning", "hold", "safe")
        },
        "longest_failsafe_s": longest * step_s,
        "faults_seen": dict(seen),
        "non_finite_commands": flight["non_finite_commands"],
    }


_NUMBER = re.compile(r"\s*\([^)]*\)")  # a reason's numbers are in brackets


def env_difference_m(policy: str, task_name: str, flight: dict, condition: Condition, seed: int) -> float:
    """The largest distance (m) between the onboard flight and the env's own flight of the same policy
    (`eval.score.tasks.fly_task`, JAX, no noise) over the steps both flew."""
    from blimpjax.control.controllers import load_controller
    from eval.score.tasks import fly_task

    run = flight["run"]
    reference = fly_task(
        load_controller(policy, noise=False),
        TASKS[task_name],
        [condition],
        seed,
        duration_s=float(run["time_s"][-1]),
    )[0]
    n = min(len(run["time_s"]), len(reference["time_s"]))
    return float(np.max(np.linalg.norm(run["position_enu"][:n] - reference["position_enu"][:n], axis=1)))


@dataclasses.dataclass
class Args:
    """Fly a policy with the onboard numpy controller through a task, under sensor faults."""

    policy: tyro.conf.Positional[Path]
    """The policy.npz (train.qrdqn or train.ppo; not a residual one)."""
    task: Literal["square", "hover", "far"] = "square"
    """square: 3 laps of the 100 m square at 50 m; hover at (0, 0, 50) for 600 s; far: (0, 0, 100) to (50,
    50, 70)."""
    fault: tuple[str, ...] = ()
    """The faults (module docstring): gps-dropout:D@T, nan:WHAT:D@T, position-step:M[:D]@T, delay:S[@T],
    imu-freeze:D@T."""
    buoyancy: float = 1.0
    """Fraction of the nominal gas lift (0.8 = 80 %)."""
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean wind in m/s, world ENU (east, north, up): the direction the air moves."""
    seed: int = 0
    """Seed of the simulator's key stream (no noise is drawn: the flights are the same on every seed)."""
    duration: float | None = None
    """Simulated seconds (default: the task's, 2400 s for the square = its time limit; the flight stops when
    the task is done)."""
    hold_s: float = 2.0
    """The failsafe holds the last good command this long after a fault (s)."""
    dead_reckoning_s: float = 5.0
    """A missing position or velocity is dead-reckoned this long (s) before it is a fault."""
    frozen_s: float | None = None
    """Treat an attitude unchanged for this long (s) as a frozen IMU (default: not checked)."""
    compare_env: bool = False
    """Fly the env's own flight of the policy too and print the largest distance between the two."""
    json: Path | None = None
    """Write the metrics, the faults seen and the failsafe's times here."""


def run(args: Args) -> dict:
    from blimpjax.onboard.checks import Failsafe

    faults = [parse_fault(spec) for spec in args.fault]
    if not args.policy.is_file():
        raise UsageError(f"{args.policy}: no such policy file")
    if args.duration is not None and not 1.0 <= args.duration <= 36000.0:
        raise UsageError(f"--duration must be in [1, 36000] s, got {args.duration}")
    condition = Condition(buoyancy=args.buoyancy, wind_enu_mps=tuple(args.wind))
    check_condition(condition)
    try:
        failsafe = Failsafe(
            hold_s=args.hold_s, dead_reckoning_s=args.dead_reckoning_s, frozen_s=args.frozen_s
        )
    except ValueError as error:
        raise UsageError(str(error).replace("Failsafe.", "--").replace("_", "-")) from None
    if args.json is not None:
        writable_file(args.json, "--json")
    print(
        f"flying {args.policy} through {args.task} on the onboard controller, faults: "
        f"{', '.join(args.fault) or 'none'} ...",
        flush=True,
    )
    try:
        flight = fly(str(args.policy), args.task, faults, condition, args.seed, args.duration, failsafe)
    except ValueError as error:
        raise UsageError(str(error)) from None
    metrics = task_metrics(TASKS[args.task], flight["run"])
    result = {
        "policy": str(args.policy),
        "task": args.task,
        "faults": list(args.fault),
        **metrics,
        **failsafe_summary(flight),
    }
    if args.compare_env:
        result["env_difference_m"] = env_difference_m(
            str(args.policy), args.task, flight, condition, args.seed
        )
    for key, value in result.items():
        print(f"{key:>22}  {value}")
    if args.json is not None:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    return result


def main(argv: list[str] | None = None) -> int:
    return cli_main(Args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
