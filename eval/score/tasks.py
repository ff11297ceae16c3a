"""The paper's evaluation tasks for any controller: square navigation, hover and far start.

    python -m eval.score.tasks --controller pid --task square
    python -m eval.score.tasks --controller pid checkpoints/main-qrdqn/policy.npz --task hover \
        --plot hover.png
    python -m eval.score.tasks --controller pid --task square --buoyancy 0.9 --wind 2 0 0 --json out.json

Task definitions live here, once (docs/environment.md, "Evaluation tasks"), in world ENU like
the paper's figures; the simulation converts to NED at the edge. `fly_task` flies one controller
through a task under a batch of conditions in one compiled, vectorised program; every run is
deterministic for a given seed, and every condition of a batch sees the same noise stream.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import numpy as np

from blimpjax.control.names import (
    CONTROLLER_NAMES,
    LAZY_PRESETS,
    PID_PRESETS,
    PLANNER_PRESETS,
    TEACHER_PID_PRESETS,
    TEACHERS,
)
from train.common.launch import UsageError, parse, run_cli
from train.common.rundir import writable_file, write_json


@dataclasses.dataclass(frozen=True)
class Task:
    """One evaluation task. `laps = 0` means a fixed target (the first waypoint) for the whole run."""

    name: str
    waypoints_enu: tuple[tuple[float, float, float], ...]
    spawn_enu: tuple[float, float, float]
    duration_s: float
    laps: int = 0
    switch_radius_m: float = 15.0  # paper: the next waypoint is triggered within 15 m (3-D here)
    reach_radius_m: float = 10.0  # far start: "reached" within 10 m
    spawn_heading_deg: float = 0.0  # compass heading at spawn: 0 = north, 90 = east

    @property
    def total_registrations(self) -> int:
        return self.laps * len(self.waypoints_enu)


# Paper, section "Task Suite": a 100 m square at 50 m, counter-clockwise, 3 laps; hover at the
# spawn point; the far start of its reward analysis (Fig. "attack").
SQUARE = Task(
    "square",
    ((50.0, 50.0, 50.0), (-50.0, 50.0, 50.0), (-50.0, -50.0, 50.0), (50.0, -50.0, 50.0)),
    spawn_enu=(0.0, 0.0, 50.0),
    # the time limit for 3 laps: 800 s per square, above the paper agent's 545 s at 95 %
    duration_s=2400.0,
    laps=3,
)
HOVER = Task("hover", ((0.0, 0.0, 50.0),), spawn_enu=(0.0, 0.0, 50.0), duration_s=600.0)
FAR = Task("far", ((50.0, 50.0, 70.0),), spawn_enu=(0.0, 0.0, 100.0), duration_s=400.0)
TASKS = {task.name: task for task in (SQUARE, HOVER, FAR)}


@dataclasses.dataclass(frozen=True)
class Condition:
    """The flight conditions one run changes from the nominal blimp in calm air."""

    buoyancy: float = 1.0
    trim_mass_kg: float = 0.0
    wind_enu_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_mps: float = 0.0
    temperature_offset_k: float = 0.0


def stack_params(conditions: list[Condition]):
    """A `BlimpParams` batch, one row per condition (validated like any user value)."""
    import jax
    import jax.numpy as jnp

    from blimpjax import BlimpParams

    rows = [
        BlimpParams(
            buoyancy=c.buoyancy,
            trim_mass=c.trim_mass_kg,
            # ENU -> NED
            wind=np.array([c.wind_enu_mps[1], c.wind_enu_mps[0], -c.wind_enu_mps[2]], np.float32),
            turbulence=c.turbulence_mps,
            temperature_offset=c.temperature_offset_k,
        )
        for c in conditions
    ]
    return jax.tree.map(lambda *x: jnp.stack(x), *rows)


def fly_task(
    controller, task: Task, conditions: list[Condition], seed: int = 0, duration_s: float | None = None
) -> list[dict]:
    """Fly `controller` through `task` once per condition, all conditions in one vmapped program.

    The flight is `blimpjax.envs.rollout.rollout` through the controller's env (its preset and noise,
    no auto-reset): the env's own step, noise and reward; the task adds its waypoints on top,
    registering the next one after any policy step that ends within `switch_radius_m`.

    Returns one dict of numpy arrays per condition, sampled every policy step (0.5 s):
    `time_s` (T,), `position_enu` (T, 3), `euler_rad` (T, 3: roll, pitch, compass heading),
    `quaternion` (T, 4: body FRD -> NED), `wind_enu_mps` (T, 3: mean wind + gust at the blimp),
    `actuators` (T, 8), `command` (T, 8), `target_enu` (T, 3), `waypoint_index` (T,),
    `altitude_error_m` (T,), `crashed` (T,), and the total `reward` and every reward term
    (`blimpjax.envs.blimp.REWARD_TERMS`) (T,). From the step it touches the ground a blimp stays where it
    crashed.
    """
    import jax

    duration_s = task.duration_s if duration_s is None else duration_s
    base = controller.config
    steps = max(1, round(duration_s / (base.ticks_per_step * base.dt)))
    cfg = base.replace(auto_reset=False, episode_steps=steps)
    fly = _flight_program(controller, task, steps)
    out = jax.tree.map(np.asarray, fly(stack_params(conditions), jax.random.PRNGKey(seed), cfg))
    time_s = (np.arange(steps) + 1) * cfg.ticks_per_step * cfg.dt
    return [
        {"time_s": time_s, **{name: value[i] for name, value in out.items()}} for i in range(len(conditions))
    ]


# The last few flight programs, by (controller, task, steps): a flight that differs from one of them only in
# its seed, its conditions' values or its env config's numbers (the noise) calls the same jitted function,
# which neither traces the controller and the env again nor compiles again. Each entry holds its controller,
# so that the id in its key is not reused while it is kept.
_FLIGHTS: dict[tuple, tuple] = {}
_FLIGHTS_KEPT = 8


def _flight_program(controller, task: Task, steps: int):
    """`fly(params, key, cfg)`: `task` flown by `controller` for `steps` policy steps, vmapped over the
    conditions' `params`, jitted (`fly_task`)."""
    cached = _FLIGHTS.get((id(controller), task, steps))
    if cached is not None and cached[0] is controller:
        return cached[1]
    import jax
    import jax.numpy as jnp

    from blimpjax.envs.blimp import BlimpEnv, idle_command
    from blimpjax.envs.rollout import rollout
    from blimpjax.physics import dynamics
    from blimpjax.physics.frames import enu_to_ned, euler_from_quat
    from eval.score.metrics import advance_waypoint, target_index
    from eval.view.recording import flight_samples

    waypoints_ned = jnp.stack([enu_to_ned(jnp.asarray(w, jnp.float32)) for w in task.waypoints_enu])
    spawn_ned = enu_to_ned(jnp.asarray(task.spawn_enu, jnp.float32))
    total, k = task.total_registrations, len(task.waypoints_enu)

    # The env config and the seed are arguments, not constants: flights that differ only in them
    # (noise, seeds) are one program.
    def one(params, key, cfg):
        env = BlimpEnv(cfg)

        def next_waypoint(state, index):
            index = advance_waypoint(
                index, state.pipeline_state.position_ned, waypoints_ned, task.switch_radius_m, total
            )
            return env.retarget(state, waypoints_ned[target_index(index, k, total)]), index

        def record(state, index, alive):
            roll, pitch, yaw = euler_from_quat(state.pipeline_state.quaternion)
            return {**flight_samples(state, index), "euler_rad": jnp.stack([roll, pitch, yaw])}

        blimp = dynamics.rest_state(spawn_ned, jnp.deg2rad(task.spawn_heading_deg)).replace(
            actuators=idle_command(cfg)
        )
        state = env.start(key, blimp, params, waypoints_ned[0])
        _, samples = rollout(env, controller, state, steps, record, next_waypoint, jnp.int32(0))
        return samples

    fly = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
    if len(_FLIGHTS) >= _FLIGHTS_KEPT:
        del _FLIGHTS[next(iter(_FLIGHTS))]
    _FLIGHTS[(id(controller), task, steps)] = (controller, fly)
    return fly


def task_metrics(task: Task, run: dict) -> dict:
    """The task's metrics for one run (eval.score.metrics)."""
    from eval.score import metrics

    waypoints = np.asarray(task.waypoints_enu, np.float64)
    if task.name == "square" or task.laps:
        return metrics.square_metrics(run, waypoints, task.laps)
    if task.name == "far":
        return metrics.far_start_metrics(run, waypoints[0], task.reach_radius_m)
    return metrics.hover_metrics(run, waypoints[0])


# ----------------------------------------------------------------------------------------------
# Controllers from the command line
# ----------------------------------------------------------------------------------------------

# The planner's specs (blimpjax.control.planner): privileged, noise-free search through the env's own step.


@dataclasses.dataclass(kw_only=True)
class PlannerFlags:
    """The budget of the planner (`planner`: the paper preset's 7 actions, `planner-full`: the full
    preset's 9), shared by every evaluation tool."""

    planner_samples: int = 64
    """Action sequences the planner compares per search (its warm start and the teacher's among them)."""
    planner_horizon: int = 40
    """Policy steps (0.5 s each) of every planner sequence."""
    planner_every: int = 2
    """The planner searches every this many policy steps and flies its plan in between."""
    planner_centre_s: float = 1.0
    """Inside the success sphere, the planner's cost pulls toward its centre by up to this many s per s."""


def planner_settings(flags: PlannerFlags):
    """The flags as `PlannerSettings`; a bad value is a UsageError naming its flag."""
    from blimpjax.control.planner import PlannerSettings

    settings = PlannerSettings(
        samples=flags.planner_samples,
        horizon=flags.planner_horizon,
        every=flags.planner_every,
        centre_s=flags.planner_centre_s,
    )
    try:
        settings.check()
    except ValueError as error:
        message = str(error)
        for name in ("samples", "horizon", "every", "centre_s"):
            message = message.replace(f"planner {name}", f"--planner-{name.replace('_', '-')}")
        raise UsageError(message) from None
    return settings


def make_planner(spec: str, config, settings):
    """The planner of a `planner` / `planner-full` spec on `config` (the preset's, noise as the task's)."""
    from blimpjax.control.planner import Planner

    return Planner(config, settings, name=spec)


def make_controllers(
    specs: tuple[str, ...],
    noise: bool,
    backend: str = "jax",
    obs_noise: float | None = None,
    planner=None,
) -> list:
    """`pid` / `pid-full` (the PID on the paper / full preset), `teacher` (the trainer's teacher: the PID
    with its own gains in the paper preset's 7 actions), `teacher-pid` / `teacher-pid-full` (the same PID
    with its continuous commands: what a residual agent corrects), `planner` / `planner-full`
    (`blimpjax.control.planner`, with the `PlannerSettings` `planner`), `lazy-pid` (the PID at the blimp's own
    altitude, `OwnAltitude`) or PATH.npz each; the config
    carries the noise setting (the preset's; `obs_noise` replaces the observation noise's std).
    UsageError for bad input."""
    from blimpjax.control.controllers import OwnAltitude, PIDController, load_controller, with_noise
    from blimpjax.control.teacher import TEACHER_GAINS, TeacherController
    from blimpjax.envs.config import make_config
    from blimpjax.envs.pid import TEACHER_GAIN_SETS

    if not specs:
        raise UsageError("give at least one --controller (pid, teacher, planner or a path to a policy .npz)")
    try:  # EnvConfig's own range for the std, before anything is loaded
        with_noise(make_config("paper"), noise, obs_noise)
    except ValueError as error:
        raise UsageError(str(error).replace("EnvConfig.obs_noise_std", "--obs-noise")) from None
    controllers = []
    for spec in specs:
        if spec in TEACHERS:
            config = with_noise(make_config("paper"), noise, obs_noise)
            controllers.append(TeacherController(config, TEACHER_GAIN_SETS[TEACHERS[spec]], spec))
            continue
        if spec in TEACHER_PID_PRESETS:  # what a residual agent corrects: the PID with the teacher's gains
            config = with_noise(make_config(TEACHER_PID_PRESETS[spec]), noise, obs_noise)
            controllers.append(PIDController(config, TEACHER_GAINS))
            controllers[-1].name = spec
            continue
        if spec in LAZY_PRESETS:  # the PID at the blimp's own altitude
            config = with_noise(make_config(LAZY_PRESETS[spec]), noise, obs_noise)
            controllers.append(OwnAltitude(PIDController(config), spec))
            continue
        if spec in PLANNER_PRESETS:
            config = with_noise(make_config(PLANNER_PRESETS[spec]), noise, obs_noise)
            controllers.append(make_planner(spec, config, planner or planner_settings(PlannerFlags())))
            continue
        if spec not in PID_PRESETS and not Path(spec).is_file():
            raise UsageError(f"--controller {spec}: not {', '.join(CONTROLLER_NAMES)}, and no such file")
        # The preset's randomisation ranges do not apply: a task sets its conditions explicitly.
        try:
            controllers.append(load_controller(spec, backend, noise, obs_noise))
        except ValueError as error:  # a policy file's problem names the file already
            named = str(error).startswith(spec)
            raise UsageError(f"--controller {error}" if named else f"--controller {spec}: {error}") from error
    names = [c.name for c in controllers]
    for i, name in enumerate(names):  # two policies from directories of the same name stay apart
        if names.count(name) > 1:
            controllers[i].name = f"{name}-{i}"
    return controllers


def check_condition(condition: Condition) -> None:
    """Range errors in the user's terms, before anything is compiled."""
    try:
        stack_params([condition])
    except ValueError as error:
        raise UsageError(str(error).replace("BlimpParams.", "condition ")) from error


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Args(PlannerFlags):
    """Fly controllers through one of the paper's tasks and report its metrics."""

    controller: tuple[str, ...] = ("pid",)
    """pid / pid-full (the PID on the paper / full preset), teacher (the trainer's PID teacher),
    teacher-pid / teacher-pid-full (its PID's continuous commands: what a residual agent corrects),
    planner / planner-full (the privileged planner: a ceiling, not a controller for the blimp) or a
    policy.npz from train.qrdqn / train.ppo; several fly side by side. A bare name flies the paper preset,
    `-full` the full one (thrust vectoring, up to 100 % thrust); a policy flies its own."""
    task: Literal["square", "hover", "far"] = "square"
    """square: 3 laps of the 100 m square at 50 m; hover at (0, 0, 50) for 600 s; far: (0, 0, 100) to (50,
    50, 70)."""
    buoyancy: float = 1.0
    """Fraction of the nominal gas lift (0.8 = 80 %)."""
    trim_mass: float = 0.0
    """Trim mass in kg at the front of the gondola, + = nose heavy."""
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean wind in m/s, world ENU (east, north, up): the direction the air moves."""
    turbulence: float = 0.0
    """Dryden gust standard deviation per axis, m/s."""
    temperature_offset: float = 0.0
    """K added to the ISA temperature."""
    seed: int = 0
    """Seed of the observation, actuator and gust noise."""
    noise: bool = True
    """Observation and actuator noise, the task's 5 % for every controller (whatever a policy was
    trained with: train.qrdqn trains at 0.02 on the observations); --no-noise for none."""
    obs_noise: float | None = None
    """Observation noise std in scaled units in place of the task's 0.05 (the actuator noise stays;
    docs/environment.md#noise-settings)."""
    duration: float | None = None
    """Simulated seconds (default: the task's, 2400 s for the square = its time limit)."""
    backend: Literal["jax", "numpy"] = "jax"
    """Run policies in JAX, or through blimpjax.NumpyPolicy (the exported, numpy-only code)."""
    json: Path | None = None
    """Write the metrics here (one controller: an object; several: a list of objects)."""
    plot: Path | None = None
    """Write the task's figure here (PNG)."""
    rerun: Path | None = None
    """Write the flights here as a Rerun recording (.rrd; the viz extra): open it with `rerun FILE`."""
    animate: Path | None = None
    """Write the flights here as an animation, side by side in 3-D (.gif, or an APNG .png)."""
    animate_frames: int = 100
    """Frames of the animation, spread evenly over the flight."""
    animate_fps: float = 10.0
    """Frames per second of the animation."""


def check_outputs(args: Args) -> None:
    """Every output path, and what writing it needs, checked before the flight."""
    for flag, path in (("--json", args.json), ("--plot", args.plot), ("--animate", args.animate)):
        if path is not None:
            writable_file(path, flag)
    if args.rerun is not None:
        from eval.view.recording import check_recording_path

        check_recording_path(args.rerun)
    if args.animate is not None:
        from eval.view.animation import FORMATS

        if args.animate.suffix.lower() not in FORMATS:
            raise UsageError(f"--animate {args.animate}: the animation is a .gif or an APNG .png")
        if not 2 <= args.animate_frames <= 2000:
            raise UsageError(f"--animate-frames must be in [2, 2000], got {args.animate_frames}")
        if not 0.5 <= args.animate_fps <= 60.0:
            raise UsageError(f"--animate-fps must be in [0.5, 60], got {args.animate_fps}")


def run(args: Args) -> list[dict]:
    task = TASKS[args.task]
    if args.duration is not None and not 1.0 <= args.duration <= 36000.0:
        raise UsageError(f"--duration must be in [1, 36000] s, got {args.duration}")
    condition = Condition(
        args.buoyancy, args.trim_mass, tuple(args.wind), args.turbulence, args.temperature_offset
    )
    check_condition(condition)
    check_outputs(args)  # before the flight, not after it
    controllers = make_controllers(
        args.controller, args.noise, args.backend, args.obs_noise, planner_settings(args)
    )
    results, runs = [], {}
    for controller in controllers:
        print(f"flying {controller.name} through {task.name} ...", flush=True)
        run_ = fly_task(controller, task, [condition], seed=args.seed, duration_s=args.duration)[0]
        runs[controller.name] = run_
        results.append({"controller": controller.name, "task": task.name, **task_metrics(task, run_)})
    print_metrics(results)
    if args.json is not None:
        write_json(args.json, results[0] if len(results) == 1 else results)
        print(f"wrote {args.json}")
    if args.plot is not None:
        from eval.view import figures

        figures.task_figure(task, runs, results, args.plot)
        print(f"wrote {args.plot}")
    if args.rerun is not None:
        from eval.view.recording import write_recording

        write_recording(
            args.rerun, runs, np.asarray(task.waypoints_enu), application_id=f"blimpjax-{task.name}"
        )
        print(f"wrote {args.rerun} (open it with: rerun {args.rerun})")
    if args.animate is not None:
        from eval.view.animation import animate_flights, wind_words

        size = animate_flights(
            args.animate,
            runs,
            np.asarray(task.waypoints_enu),
            task.total_registrations,
            frames=args.animate_frames,
            fps=args.animate_fps,
            caption=f"{task.name}, {wind_words(args.wind)}, buoyancy {args.buoyancy:g}",
        )
        print(f"wrote {args.animate} ({size / 1e6:.2f} MB)")
    return results


def print_metrics(results: list[dict]) -> None:
    keys = [k for k in results[0] if k not in ("controller", "task")]
    width = max(len(k) for k in keys)
    print(f"{'':{width}}  " + "  ".join(f"{r['controller']:>14}" for r in results))
    for key in keys:
        cells = []
        for r in results:
            value = r.get(key)
            if isinstance(value, list):
                cells.append(" ".join(f"{v:.0f}" for v in value) or "-")
            elif isinstance(value, float):
                cells.append(f"{value:.2f}")
            else:
                cells.append("-" if value is None else str(value))
        print(f"{key:{width}}  " + "  ".join(f"{c:>14}" for c in cells))


def cli_main(args_type: type, run_fn, argv: list[str] | None) -> int:
    """Parse the flags, run, and turn a UsageError into one `error:` line and exit status 2."""
    return run_cli(lambda: run_fn(parse(args_type, argv)))


def main(argv: list[str] | None = None) -> int:
    return cli_main(Args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
