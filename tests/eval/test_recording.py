"""Flights people can watch: Rerun recordings (`eval.view.recording`, `--rerun` on eval.score.tasks and
eval.score.success), read back with rerun's own reader, and the animation (`eval.score.tasks --animate`),
checked frame by frame."""

import sys

import numpy as np
import pytest

from eval.score import success, tasks
from eval.view.recording import ACTUATOR_NAMES, REWARD_SERIES, reward_series_name, write_recording

rerun_chunk = pytest.importorskip("rerun.chunk")

# What every flight's tree holds, under /NAME: time-varying entities (one row per policy step), then static.
TIMED = (
    "world/blimp",
    "world/trail",
    "world/target",
    "world/target/sphere",
    "world/wind",
    "altitude_error_m",
    *(f"actuators/{kind}/{name}" for kind in ("command", "position") for name in ACTUATOR_NAMES),
    *(f"reward/{reward_series_name(name)}" for name in REWARD_SERIES),
)
STATIC = ("world", "world/blimp/hull", "world/blimp/gondola", "world/blimp/motors")


def read_rrd(path) -> dict[str, dict]:
    """Entity path -> {"static": bool, "time": the `time` timeline's values in s, "columns": {name: values}}
    from the file's recording, through `rerun.chunk.RrdReader`."""
    store = rerun_chunk.RrdReader(str(path)).store()
    entities: dict[str, dict] = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        entry = entities.setdefault(
            str(chunk.entity_path), {"static": chunk.is_static, "time": [], "columns": {}}
        )
        for name, column in zip(batch.schema.names, batch.columns, strict=True):
            values = column.to_pylist()
            if name == "time":
                entry["time"] += [v.total_seconds() for v in values]  # a duration timeline
            else:
                entry["columns"].setdefault(name, []).extend(values)
    return entities


def check_tree(entities: dict, root: str, steps: int, step_s: float = 0.5) -> None:
    for part in TIMED:
        entry = entities.get(f"/{root}/{part}")
        assert entry is not None, f"/{root}/{part} missing"
        assert not entry["static"]
        np.testing.assert_allclose(sorted(entry["time"]), (np.arange(steps) + 1) * step_s, atol=1e-6)
    for part in STATIC:
        assert entities[f"/{root}/{part}"]["static"], part


@pytest.fixture(scope="module")
def task_outputs(tmp_path_factory):
    """One eval.score.tasks run: the PID twice (two trees; the second flight the first's program)
    through 5 s of hover, recorded and animated."""
    out = tmp_path_factory.mktemp("task")
    argv = ["--controller", "pid", "pid", "--task", "hover", "--duration", "5", "--wind", "2", "0", "0"]
    argv += ["--rerun", str(out / "hover.rrd"), "--animate", str(out / "hover.gif"), "--animate-frames", "4"]
    assert tasks.main(argv) == 0
    return out


def test_task_recording_has_one_tree_per_controller_and_a_frame_per_step(task_outputs):
    entities = read_rrd(task_outputs / "hover.rrd")
    for root in ("pid-0", "pid-1"):
        check_tree(entities, root, steps=10)
        assert f"/{root}/world/waypoints" in entities
    # the world frame is ENU, right-handed: rerun's RIGHT_HAND_Z_UP (x right/east, y forward/north, z up)
    import rerun as rr

    up = rr.ViewCoordinates.RIGHT_HAND_Z_UP.as_component_batches()[0].as_arrow_array().to_pylist()
    assert entities["/"]["columns"]["ViewCoordinates:xyz"] == [up]
    # the wind flown (ENU, 2 m/s east, no gusts) is the arrow's, at 8 s of air travel
    vectors = np.asarray(entities["/pid-0/world/wind"]["columns"]["Arrows3D:vectors"], float).reshape(-1, 3)
    np.testing.assert_allclose(vectors, np.tile([16.0, 0.0, 0.0], (10, 1)), atol=1e-5)


def test_animation_has_the_frames_asked_for(task_outputs):
    from PIL import Image

    path = task_outputs / "hover.gif"
    assert path.stat().st_size < 3e6
    with Image.open(path) as image:
        assert image.n_frames == 4 and image.size == (960, 400)
        frames = []
        for k in range(image.n_frames):
            image.seek(k)
            frames.append(np.asarray(image.convert("RGB")))
    assert not np.array_equal(frames[0], frames[-1])  # the clock and the blimp move


def test_recording_round_trips_the_flight(tmp_path):
    """A made-up flight, written and read back: the pose, the trail's segments, a series."""
    steps = 6
    time_s = (np.arange(steps) + 1) * 0.5
    position = np.stack([np.arange(steps) * 2.0, np.zeros(steps), 50.0 + np.arange(steps)], -1)
    yaw = np.pi / 2  # heading east: FRD -> NED quaternion about z
    flight = {
        "time_s": time_s,
        "position_enu": position,
        "quaternion": np.tile([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)], (steps, 1)),
        "wind_enu_mps": np.zeros((steps, 3)),
        "actuators": np.tile(np.linspace(-1, 1, 8), (steps, 1)),
        "command": np.tile(np.linspace(1, -1, 8), (steps, 1)),
        "target_enu": np.tile([10.0, 20.0, 60.0], (steps, 1)),
        "altitude_error_m": np.arange(steps, dtype=float),
        **{name: np.full(steps, 0.1) for name in REWARD_SERIES},
    }
    path = tmp_path / "made-up.rrd"
    write_recording(path, {"made up/one": flight})
    entities = read_rrd(path)
    check_tree(entities, "made_up_one", steps)
    assert len(rerun_chunk.RrdReader(str(path)).blueprints()) == 1  # the side-by-side layout travels along
    blimp = entities["/made_up_one/world/blimp"]["columns"]
    np.testing.assert_allclose(np.asarray(blimp["Transform3D:translation"], float).reshape(-1, 3), position)
    # heading east: the body's forward axis (FLU x) is ENU east, its up axis is up
    matrix = np.asarray(blimp["Transform3D:mat3x3"][0], float).reshape(3, 3).T  # rerun stores columns
    np.testing.assert_allclose(matrix @ [1, 0, 0], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(matrix @ [0, 0, 1], [0, 0, 1], atol=1e-6)
    strips = entities["/made_up_one/world/trail"]["columns"]["LineStrips3D:strips"]
    np.testing.assert_allclose(np.asarray(strips[3][0], float).reshape(2, 3), position[2:4])
    series = entities["/made_up_one/actuators/command/servo"]["columns"]["Scalars:scalars"]
    np.testing.assert_allclose(np.ravel(series), flight["command"][:, 3])


def test_success_records_the_first_episodes(tmp_path, capsys):
    path = tmp_path / "episodes.rrd"
    argv = ["pid", "--episodes", "3", "--episode-steps", "6", "--rerun", str(path), "--rerun-episodes", "2"]
    assert success.main(argv) == 0
    entities = read_rrd(path)
    for k in range(2):
        check_tree(entities, f"pid-episode-{k}", steps=6)
    assert "/pid-episode-2/world/blimp" not in entities
    assert "2 episodes" in capsys.readouterr().out


def test_without_the_extra_the_flag_names_it(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    assert tasks.main(["--controller", "pid", "--rerun", str(tmp_path / "a.rrd")]) == 2
    assert success.main(["pid", "--rerun", str(tmp_path / "b.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all('".[viz]"' in line and "--rerun" in line for line in err)


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--rerun", "flight.txt"], "--rerun"),
        (["--animate", "flight.mp4"], "--animate"),
        (["--animate", "flight.gif", "--animate-frames", "1"], "--animate-frames"),
        (["--animate", "flight.gif", "--animate-fps", "0"], "--animate-fps"),
    ],
)
def test_bad_output_flags_are_one_line(flags, named, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert tasks.main(["--controller", "pid", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0]
    assert success.main(["pid", "--rerun", "x.rrd", "--rerun-episodes", "0"]) == 2
    assert "--rerun-episodes" in capsys.readouterr().err
