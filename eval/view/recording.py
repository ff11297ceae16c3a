"""Flights as Rerun recordings (`.rrd`), to watch in the Rerun viewer: `rerun FILE.rrd`.

    python -m eval.score.tasks --controller pid checkpoints/robust-qrdqn/policy.npz --task square \
        --rerun square.rrd
    python -m eval.score.success checkpoints/main-qrdqn/policy.npz pid --rerun episodes.rrd --rerun-episodes 3

Needs the `viz` extra (`pip install -e ".[viz]"`, rerun-sdk). Each flight is one entity tree, named
after its controller (and episode), on the timeline `time` in seconds of flight, sampled at every
policy step (0.5 s):

    /FLIGHT/world                  world ENU (x east, y north, z up, right-handed; ViewCoordinates)
    /FLIGHT/world/blimp            the blimp's pose (Transform3D: position, body FLU -> ENU rotation)
    /FLIGHT/world/blimp/hull       the hull ellipsoid, 5 m x 2 m (the model's), and /gondola, a box
    /FLIGHT/world/blimp/motors     the two main motors and the tail motor (points)
    /FLIGHT/world/trail            one segment per step: the viewer shows every segment up to the cursor
    /FLIGHT/world/target           the current target, with /sphere the success radius (10 m)
    /FLIGHT/world/waypoints        a task's waypoints (static)
    /FLIGHT/world/wind             the wind at the blimp (mean + gust), an arrow of 8 s of air travel
    /FLIGHT/actuators/command/NAME the 8 actuator commands, normalised (m0 m1 m2 servo f0 f1 f2 f3)
    /FLIGHT/actuators/position/NAME their lagged positions
    /FLIGHT/reward/NAME            `total`, and each of the env's reward terms (success, track, ...)
    /FLIGHT/altitude_error_m       + = above the target

The file carries a blueprint that puts the flights side by side (a 3-D view above the actuator, reward
and altitude series of each).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from blimpjax.envs.blimp import REWARD_TERMS
from blimpjax.integrations.render import BodyShape, body_to_enu
from train.common.launch import UsageError

ACTUATOR_NAMES = ("m0", "m1", "m2", "servo", "f0", "f1", "f2", "f3")
REWARD_SERIES = ("reward", *REWARD_TERMS)
WIND_ARROW_S = 8.0
TIMELINE = "time"


def require_rerun(flag: str = "--rerun"):
    """The rerun module, or a UsageError naming the extra that installs it."""
    try:
        import rerun
    except ImportError:
        raise UsageError(f'{flag} needs rerun-sdk, in the viz extra: pip install -e ".[viz]"') from None
    return rerun


def check_recording_path(path: Path, flag: str = "--rerun") -> None:
    """Before any flight: the file can be written, is named .rrd, and rerun-sdk is installed (UsageError)."""
    from train.common.rundir import writable_file

    writable_file(path, flag)
    if path.suffix != ".rrd":
        raise UsageError(f"{flag} {path}: a Rerun recording's name ends in .rrd")
    require_rerun(flag)


def entity_name(name: str) -> str:
    """A controller's name as one entity path part (letters, digits, `_`, `-`, `.`)."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", name).strip("_") or "flight"


def reward_series_name(metric: str) -> str:
    """The series' name of a reward metric: `total` for the reward, the term's own name for the others."""
    return "total" if metric == "reward" else metric.removeprefix("reward_")


def flight_samples(state, index=None) -> dict:
    """What a recording or an animation needs of one env state (JAX, inside the flight's scan): the
    pose, the wind at the blimp, the actuators, the target and every reward term, in world ENU."""
    import jax.numpy as jnp

    from blimpjax.physics.frames import ned_to_enu

    blimp = state.pipeline_state
    return {
        "position_enu": ned_to_enu(blimp.position_ned),
        "quaternion": blimp.quaternion,
        "wind_enu_mps": ned_to_enu(state.info["params"].wind + blimp.gust_ned),
        "actuators": blimp.actuators,
        "command": state.info["command"],
        "target_enu": ned_to_enu(state.info["target_ned"]),
        "altitude_error_m": state.metrics["altitude_error_m"],
        "crashed": state.metrics["crashed"] > 0.0,
        **{name: state.metrics[name] for name in REWARD_SERIES},
        **({} if index is None else {"waypoint_index": jnp.asarray(index)}),
    }


def write_recording(
    path: Path,
    flights: dict[str, dict],
    waypoints_enu: np.ndarray | None = None,
    success_radius_m: float = 10.0,
    shape: BodyShape | None = None,
    application_id: str = "blimpjax",
) -> None:
    """Write `flights` (name -> a flight's samples, numpy: `time_s` (T,) and `flight_samples`' fields
    stacked over the steps) to the Rerun file `path`, one entity tree per flight."""
    rr = require_rerun()
    import rerun.blueprint as rrb

    shape = shape or BodyShape()
    strict = rr.strict_mode()
    rr.set_strict_mode(True)  # a logging call rerun cannot take raises, instead of a warning and a gap
    try:
        _write(rr, rrb, path, flights, waypoints_enu, success_radius_m, shape, application_id)
    finally:
        rr.set_strict_mode(strict)


def _write(rr, rrb, path, flights, waypoints_enu, success_radius_m, shape, application_id) -> None:
    names = {name: entity_name(name) for name in flights}
    if len(set(names.values())) != len(names):  # two names that read the same as entity paths
        names = {name: f"{entity}-{i}" for i, (name, entity) in enumerate(names.items())}
    recording = rr.RecordingStream(application_id)
    recording.save(str(path), default_blueprint=_blueprint(rr, rrb, list(names.values())))
    recording.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for name, flight in flights.items():
        _log_flight(rr, recording, names[name], flight, waypoints_enu, success_radius_m, shape)
    recording.flush()
    recording.disconnect()


def _blueprint(rr, rrb, roots: list[str]):
    columns = []
    for root in roots:
        trail = [
            rrb.VisibleTimeRange(
                TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
            ),
            rr.LineStrips3D.from_fields(radii=[0.4]),
        ]
        columns.append(
            rrb.Vertical(
                rrb.Spatial3DView(
                    origin=f"/{root}/world", name=root, overrides={f"/{root}/world/trail": trail}
                ),
                rrb.TimeSeriesView(origin=f"/{root}/actuators", name=f"{root}: actuators"),
                rrb.TimeSeriesView(origin=f"/{root}/reward", name=f"{root}: reward"),
                rrb.TimeSeriesView(origin=f"/{root}/altitude_error_m", name=f"{root}: altitude error (m)"),
                row_shares=[3, 1, 1, 1],
            )
        )
    layout = rrb.Horizontal(*columns) if len(columns) <= 3 else rrb.Tabs(*columns)
    return rrb.Blueprint(layout, collapse_panels=False)


def _log_flight(rr, recording, root, flight, waypoints_enu, success_radius_m, shape) -> None:
    time_s = np.asarray(flight["time_s"], np.float64)
    times = [rr.TimeColumn(TIMELINE, duration=time_s)]
    steps = len(time_s)
    position = np.asarray(flight["position_enu"], np.float64)
    world = f"{root}/world"

    recording.log(world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    recording.log(
        f"{world}/blimp/hull",
        rr.Ellipsoids3D(half_sizes=[shape.hull_half_sizes_m], colors=[(200, 200, 210)], fill_mode="solid"),
        static=True,
    )
    recording.log(
        f"{world}/blimp/gondola",
        rr.Boxes3D(
            centers=[shape.gondola_center_m], half_sizes=[shape.gondola_half_sizes_m], colors=[(80, 80, 90)]
        ),
        static=True,
    )
    recording.log(
        f"{world}/blimp/motors",
        rr.Points3D([*shape.motors_m, shape.tail_motor_m], radii=0.12, colors=[(230, 120, 20)]),
        static=True,
    )
    if waypoints_enu is not None:
        w = np.asarray(waypoints_enu, np.float64).reshape(-1, 3)
        recording.log(
            f"{world}/waypoints",
            rr.Points3D(w, radii=1.0, colors=[(220, 40, 40)], labels=[f"{i + 1}" for i in range(len(w))]),
            static=True,
        )

    recording.send_columns(
        f"{world}/blimp",
        indexes=times,
        columns=rr.Transform3D.columns(translation=position, mat3x3=body_to_enu(flight["quaternion"])),
    )
    previous = np.vstack([position[:1], position[:-1]])
    segments = np.stack([previous, position], axis=1)  # (T, 2, 3): where the blimp went in each step
    recording.send_columns(
        f"{world}/trail",
        indexes=times,
        columns=rr.LineStrips3D.columns(strips=list(segments), colors=np.tile([[40, 110, 220]], (steps, 1))),
    )
    target = np.asarray(flight["target_enu"], np.float64)
    wind = np.asarray(flight["wind_enu_mps"], np.float64)
    one_per_step = np.ones(steps, int)  # one instance per row: each step's own batch
    per_step = {
        "world/target": rr.Points3D.columns(positions=target),
        "world/target/sphere": rr.Ellipsoids3D.columns(
            centers=target, half_sizes=np.full((steps, 3), float(success_radius_m))
        ),
        "world/wind": rr.Arrows3D.columns(origins=position, vectors=wind * WIND_ARROW_S),
    }
    for path, columns in per_step.items():
        recording.send_columns(f"{root}/{path}", indexes=times, columns=columns.partition(one_per_step))

    series = {}
    for kind, key in (("command", "command"), ("position", "actuators")):
        for i, name in enumerate(ACTUATOR_NAMES):
            series[f"actuators/{kind}/{name}"] = np.asarray(flight[key])[:, i]
    for name in REWARD_SERIES:
        if name in flight:
            series[f"reward/{reward_series_name(name)}"] = flight[name]
    series["altitude_error_m"] = flight["altitude_error_m"]
    for path, values in series.items():
        columns = rr.Scalars.columns(scalars=np.asarray(values, np.float64))
        recording.send_columns(f"{root}/{path}", indexes=times, columns=columns)
