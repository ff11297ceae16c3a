"""Tests of the evaluation metrics (`eval.score.metrics`) and the robustness table (`eval.score.robustness`).

Every case is hand-made data whose answer is worked out by hand in the test: paths through the
corners of the paper's 100 m square, synthetic registration series, constant actuator commands.
Nothing here compiles a simulation, so the whole module runs in a few seconds.
"""

from __future__ import annotations

import csv
import math

import jax.numpy as jnp
import numpy as np
import pytest

from eval.score.metrics import (
    advance_waypoint,
    distance_to_polygon,
    energy,
    far_start_metrics,
    hover_metrics,
    lap_times,
    registration_times,
    square_metrics,
    target_index,
    waypoint_indices,
)
from eval.score.robustness import PAPER_AGENT, format_cell, grid, markdown, table_rows, wind_enu, write_csv
from eval.score.tasks import FAR, HOVER, SQUARE, Condition

CORNERS = np.asarray(SQUARE.waypoints_enu)  # (50, 50), (-50, 50), (-50, -50), (50, -50), all at 50 m
C0, C1, C2, C3 = (tuple(c) for c in CORNERS)
CENTRE = (0.0, 0.0, 50.0)
RADIUS = SQUARE.switch_radius_m


def _indices(path, total, waypoints=CORNERS):
    return waypoint_indices(np.asarray(path, np.float64), waypoints, RADIUS, total).tolist()


# ----------------------------------------------------------------------------------------------
# Waypoint registration
# ----------------------------------------------------------------------------------------------


def test_square_switch_radius_is_the_papers_15_m():
    assert RADIUS == 15.0
    assert SQUARE.total_registrations == 12


def test_registrations_step_up_at_each_corner_in_order():
    path = [CENTRE, C0, C0, CENTRE, C1, C2, CENTRE, C3, C0, C1]
    assert _indices(path, total=12) == [0, 1, 1, 1, 2, 3, 3, 4, 5, 6]


def test_registration_needs_the_current_target_within_the_radius_in_3d():
    x, y, z = C0
    path = [
        (x + 16.0, y, z),  # 16 m east of the corner: outside
        (x, y, z + 16.0),  # 16 m above: outside (the radius is 3-D)
        (x - 9.6, y + 12.8, z),  # 16 m away diagonally (9.6^2 + 12.8^2 = 16^2): outside
        (x, y, z + 14.0),  # 14 m above: inside
    ]
    assert _indices(path, total=12) == [0, 0, 0, 1]
    # The next corner from 14 m to the side registers too (the check happens at the sample).
    x1, y1, z1 = C1
    assert _indices([C0, (x1, y1 - 14.0, z1)], total=12) == [1, 2]


def test_registration_radius_is_inclusive():
    x, y, z = C0
    assert _indices([(x + 9.0, y + 12.0, z)], total=12) == [1]  # exactly 15 m (9-12-15)


def test_waypoint_out_of_order_does_not_register():
    # After corner 0, the blimp goes to corner 2 (the third) before corner 1: nothing counts
    # until it reaches corner 1, and then corner 2 counts only when it comes back.
    path = [C0, C2, C3, C1, C3, C2]
    assert _indices(path, total=12) == [1, 1, 1, 2, 2, 3]


def test_spawn_near_a_later_corner_does_not_register():
    assert _indices([C1, C2, C3], total=12) == [0, 0, 0]


def test_registrations_stop_at_the_total():
    one_lap_twice = [C0, C1, C2, C3, C0, C1, C2, C3]
    assert _indices(one_lap_twice, total=4) == [1, 2, 3, 4, 4, 4, 4, 4]
    four_laps = [C0, C1, C2, C3] * 4
    indices = _indices(four_laps, total=12)
    assert indices == list(range(1, 13)) + [12, 12, 12, 12]


def test_target_wraps_to_the_first_corner_after_a_lap():
    assert [int(target_index(jnp.int32(i), 4, 12)) for i in range(13)] == [
        0,
        1,
        2,
        3,
        0,
        1,
        2,
        3,
        0,
        1,
        2,
        3,
        3,
    ]
    # After four registrations the target is corner 0 again: returning there registers the fifth.
    assert _indices([C0, C1, C2, C3, C1, C0], total=12) == [1, 2, 3, 4, 4, 5]


def test_fixed_target_task_never_advances():
    hover = np.asarray(HOVER.waypoints_enu)
    assert HOVER.total_registrations == 0
    assert _indices([CENTRE, CENTRE, CENTRE], total=0, waypoints=hover) == [0, 0, 0]
    index = advance_waypoint(jnp.int32(0), jnp.asarray(CENTRE), jnp.asarray(hover), RADIUS, 0)
    assert int(index) == 0
    assert int(target_index(jnp.int32(0), 1, 0)) == 0


def test_advance_waypoint_one_call():
    waypoints = jnp.asarray(CORNERS, jnp.float32)
    assert int(advance_waypoint(jnp.int32(1), jnp.asarray(C1), waypoints, RADIUS, 12)) == 2
    assert int(advance_waypoint(jnp.int32(1), jnp.asarray(C0), waypoints, RADIUS, 12)) == 1
    assert int(advance_waypoint(jnp.int32(12), jnp.asarray(C3), waypoints, RADIUS, 12)) == 12


# ----------------------------------------------------------------------------------------------
# Registration and lap times
# ----------------------------------------------------------------------------------------------

# Samples every 10 s; registration 1 at 20 s, 2 and 3 together at 40 s (two in one sample),
# 4 at 60 s, 5 at 80 s, 6..8 one per sample to 110 s, 9 at 130 s; then nothing.
TIMES = np.arange(1, 15) * 10.0
INDEX = np.array([0, 1, 1, 3, 3, 4, 4, 5, 6, 7, 8, 8, 9, 9])


def test_registration_times_are_the_first_samples_reaching_each_count():
    assert registration_times(TIMES, INDEX, 12) == [20.0, 40.0, 40.0, 60.0, 80.0, 90.0, 100.0, 110.0, 130.0]
    assert registration_times(TIMES, INDEX, 2) == [20.0, 40.0]
    assert registration_times(TIMES, np.zeros(14, int), 12) == []


def test_lap_times_first_lap_from_zero_incomplete_lap_not_reported():
    # Lap 1 ends at registration 4 (60 s), lap 2 at registration 8 (110 s); lap 3 is not done.
    assert lap_times(TIMES, INDEX, 4, 3) == [60.0, 50.0]
    assert lap_times(TIMES, INDEX, 4, 1) == [60.0]
    assert lap_times(TIMES, np.minimum(INDEX, 3), 4, 3) == []


def test_lap_times_of_three_complete_laps_sum_to_the_last_registration():
    index = np.concatenate([INDEX, [10, 11, 12, 12]])  # registration 12 at 170 s
    times = np.arange(1, 19) * 10.0
    laps = lap_times(times, index, 4, 3)
    assert laps == [60.0, 50.0, 60.0]
    assert sum(laps) == 170.0


# ----------------------------------------------------------------------------------------------
# Cross-track distance and energy
# ----------------------------------------------------------------------------------------------


def test_distance_to_the_square():
    points = np.array(
        [
            [50.0, 0.0],  # on the east edge
            [0.0, 50.0],  # on the north edge
            [-50.0, -20.0],  # on the west edge
            [50.0, -50.0],  # a corner
            [0.0, 0.0],  # the centre: 50 m from every edge
            [20.0, 10.0],  # inside: 30 m from the east edge
            [60.0, 0.0],  # outside the east edge
            [53.0, 54.0],  # outside corner 0: (3, 4) from it
            [-56.0, -58.0],  # outside corner 2: (6, 8) from it
        ]
    )
    expected = [0.0, 0.0, 0.0, 0.0, 50.0, 30.0, 10.0, 5.0, 10.0]
    np.testing.assert_allclose(distance_to_polygon(points, CORNERS[:, :2]), expected, rtol=0, atol=1e-12)


def _actuators(n, m0=0.0, m1=0.0, m2=0.0, rest=0.0):
    a = np.full((n, 8), rest)
    a[:, 0], a[:, 1], a[:, 2] = m0, m1, m2
    return a


def test_energy_of_half_thrust_on_both_main_motors_for_100_s():
    time_s = 0.5 * (np.arange(200) + 1)  # 0.5 .. 100 s, the first sample covers [0, 0.5]
    # servo and fins at 0.9 do not count
    got = energy(time_s, _actuators(200, m0=0.5, m1=0.5, rest=0.9))
    assert got == pytest.approx(100.0 * math.sqrt(0.5), rel=1e-12)
    assert got == pytest.approx(70.7107, abs=1e-4)


def test_energy_counts_motors_only():
    time_s = 0.5 * (np.arange(200) + 1)
    assert energy(time_s, _actuators(200, rest=1.0)) == 0.0
    # the tail motor, reversed
    assert energy(time_s, _actuators(200, m2=-1.0)) == pytest.approx(100.0, rel=1e-12)
    # 3-4-5
    assert energy(time_s[:20], _actuators(20, m0=0.3, m1=0.0, m2=0.4)) == pytest.approx(10.0 * 0.5, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# Task metrics on hand-made runs
# ----------------------------------------------------------------------------------------------


def _square_run(index, crashed_at_end=False):
    """20 samples, 10 s apart; index from the argument. The first 15 samples fly at 52 m (12 of
    them) and 47 m (3), on the square's edges except one at the centre; the last 5 are at 10 m,
    off the square, with full thrust, so they show whether the metrics stop at completion."""
    n = 20
    time_s = np.arange(1, n + 1) * 10.0
    z = np.array([52.0] * 12 + [47.0] * 3 + [10.0] * 5)
    xy = np.tile([[50.0, 0.0], [0.0, 50.0], [-50.0, 0.0], [0.0, -50.0]], (5, 1))
    xy[7] = [0.0, 0.0]
    xy[15:] = [200.0, 200.0]
    actuators = _actuators(n, m0=0.5, m1=0.5)
    actuators[15:, :3] = 1.0
    crashed = np.zeros(n, bool)
    crashed[-1] = crashed_at_end
    return {
        "time_s": time_s,
        "position_enu": np.column_stack([xy, z]),
        "actuators": actuators,
        "waypoint_index": np.asarray(index),
        "crashed": crashed,
    }


# Registrations 4, 8 and 12 at 50, 100 and 150 s (samples 4, 9 and 14).
THREE_LAPS = [0, 1, 2, 3, 4, 5, 6, 7, 7, 8, 9, 10, 11, 11, 12, 12, 12, 12, 12, 12]


def test_square_metrics_of_a_completed_run():
    m = square_metrics(_square_run(THREE_LAPS), CORNERS, laps=3)
    assert m["completed"] is True
    assert m["crashed"] is False
    assert m["lap_times_s"] == [50.0, 50.0, 50.0]
    assert m["time_s"] == 150.0
    assert m["time_per_square_s"] == 50.0
    assert m["registrations"] == 12
    # Up to completion (15 samples): 12 at +2 m, 3 at -3 m -> mean (24 - 9) / 15 = +1, max |.| = 3.
    assert m["mean_altitude_error_m"] == pytest.approx(1.0, abs=1e-12)
    assert m["max_altitude_error_m"] == 3.0
    # one sample at the centre
    assert m["mean_cross_track_m"] == pytest.approx(50.0 / 15.0, abs=1e-12)
    assert m["energy"] == pytest.approx(15 * 10.0 * math.sqrt(0.5), rel=1e-12)


def test_crashed_run_is_not_completed():
    m = square_metrics(_square_run(THREE_LAPS, crashed_at_end=True), CORNERS, laps=3)
    assert m["completed"] is False
    assert m["crashed"] is True
    assert m["time_s"] is None
    assert m["time_per_square_s"] is None


def test_incomplete_square_has_no_time_and_errors_over_the_whole_run():
    two_laps = np.minimum(THREE_LAPS, 9)
    m = square_metrics(_square_run(two_laps), CORNERS, laps=3)
    assert m["completed"] is False
    assert m["crashed"] is False
    assert m["lap_times_s"] == [50.0, 50.0]
    assert m["time_s"] is None
    assert m["time_per_square_s"] is None
    assert m["registrations"] == 9
    # All 20 samples: (12 * 2 - 3 * 3 - 5 * 40) / 20 = -9.25, max |.| = 40.
    assert m["mean_altitude_error_m"] == pytest.approx(-9.25, abs=1e-12)
    assert m["max_altitude_error_m"] == 40.0
    assert m["energy"] == pytest.approx(150.0 * math.sqrt(0.5) + 50.0 * math.sqrt(3.0), rel=1e-12)


def test_hover_metrics():
    n = 20
    target = np.asarray(HOVER.waypoints_enu[0])  # (0, 0, 50)
    distance = np.arange(1.0, n + 1.0)  # 1 .. 20 m from the target, in every direction
    angle = np.linspace(0.0, 2.0 * np.pi, n)
    z = np.where(np.arange(n) % 2 == 0, 51.0, 47.0)  # +1 and -3 m in turn: mean -1 m (below)
    run = {
        "time_s": np.arange(1, n + 1) * 0.5,
        "position_enu": np.column_stack([distance * np.cos(angle), distance * np.sin(angle), z]),
        "actuators": _actuators(n, m0=0.3, m1=0.4),
        "crashed": np.zeros(n, bool),
    }
    m = hover_metrics(run, target)
    assert m["completed"] is True
    assert m["time_s"] == 10.0
    assert m["mean_horizontal_distance_m"] == pytest.approx(10.5, abs=1e-9)
    # 95th percentile of 1..20, linear interpolation: rank 0.95 * 19 = 18.05 -> 19.05.
    assert m["p95_horizontal_distance_m"] == pytest.approx(19.05, abs=1e-9)
    assert m["mean_altitude_error_m"] == pytest.approx(-1.0, abs=1e-12)
    assert m["energy"] == pytest.approx(10.0 * 0.5, rel=1e-12)
    run["crashed"][-1] = True
    assert hover_metrics(run, target)["completed"] is False


def _far_run(crashed_at_end=False):
    target = np.asarray(FAR.waypoints_enu[0])  # (50, 50, 70); spawn (0, 0, 100)
    position = np.array(
        [
            [0.0, 0.0, 100.0],
            [20.0, 20.0, 80.0],
            [40.0, 40.0, 72.0],  # (10, 10, -2): 14.3 m away
            [44.0, 42.0, 70.0],  # (6, 8, 0): exactly 10 m, reached here at 20 s
            [50.0, 50.0, 64.5],  # 5.5 m below the target
            [50.0, 53.0, 66.0],  # 5 m from the target at the end
        ]
    )
    n = len(position)
    crashed = np.zeros(n, bool)
    crashed[-1] = crashed_at_end
    run = {
        "time_s": np.arange(1, n + 1) * 5.0,
        "position_enu": position,
        "actuators": _actuators(n),
        "crashed": crashed,
    }
    return run, target


def test_far_start_metrics():
    run, target = _far_run()
    m = far_start_metrics(run, target, FAR.reach_radius_m)
    assert FAR.reach_radius_m == 10.0
    assert m["completed"] is True
    assert m["time_s"] == 20.0
    assert m["time_to_reach_s"] == 20.0
    assert m["max_altitude_undershoot_m"] == pytest.approx(5.5, abs=1e-12)  # 70 - 64.5
    # Altitude errors 30, 10, 2, 0, -5.5, -4: mean 32.5 / 6.
    assert m["mean_altitude_error_m"] == pytest.approx(32.5 / 6.0, abs=1e-12)
    assert m["final_distance_m"] == pytest.approx(5.0, abs=1e-12)
    assert m["energy"] == 0.0
    assert m["crashed"] is False


def test_far_start_above_the_target_has_no_undershoot():
    run, target = _far_run()
    run["position_enu"][:, 2] = np.maximum(run["position_enu"][:, 2], 75.0)  # 5 m above at the lowest
    assert far_start_metrics(run, target)["max_altitude_undershoot_m"] == 0.0


def test_far_start_not_reached_or_crashed_is_not_completed():
    run, target = _far_run()
    m = far_start_metrics(run, target, reach_radius_m=4.0)  # never within 4 m
    assert m["completed"] is False
    assert m["time_s"] is None
    assert m["time_to_reach_s"] is None
    run, target = _far_run(crashed_at_end=True)
    m = far_start_metrics(run, target)
    assert m["completed"] is False
    assert m["crashed"] is True
    assert m["time_to_reach_s"] == 20.0


# ----------------------------------------------------------------------------------------------
# The robustness table
# ----------------------------------------------------------------------------------------------


def test_format_cell():
    assert format_cell(False, 237.0) == "NA"
    assert format_cell(True, None) == "NA"
    assert format_cell(False, None) == "NA"
    assert format_cell(True, 237.4) == "237"
    assert format_cell(True, 237.6) == "238"
    assert format_cell(True, 1234.2) == "1234"


def test_wind_enu_is_where_the_air_goes():
    # from the east, blowing west
    assert wind_enu(4.0, 90.0) == pytest.approx((-4.0, 0.0, 0.0), abs=1e-12)
    # from the north, blowing south
    assert wind_enu(2.0, 0.0) == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)
    assert wind_enu(3.0, 180.0) == pytest.approx((0.0, 3.0, 0.0), abs=1e-12)
    assert wind_enu(1.0, 270.0) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


def test_grid_flies_the_nominal_once_and_maps_the_nominal_rows_to_it():
    cells, rows = grid((1.0, 0.9), (0.0, 100.0), (0.0, 2.0), (90.0, 0.0))
    assert [c.flight for c in cells].count(Condition()) == 1
    assert cells[0].condition == "nominal" and cells[0].flight == Condition()
    assert [(c.condition, c.value, c.wind_from_deg) for c in cells] == [
        ("nominal", 0.0, None),
        ("buoyancy", 0.9, None),
        ("trim_mass_g", 100.0, None),
        ("wind_mps", 2.0, 90.0),
        ("wind_mps", 2.0, 0.0),
    ]
    assert rows == [
        ("buoyancy", 1.0, 0, None),
        ("buoyancy", 0.9, 1, None),
        ("trim_mass_g", 0.0, 0, None),
        ("trim_mass_g", 100.0, 2, None),
        ("wind_mps", 0.0, 0, 90.0),
        ("wind_mps", 2.0, 3, 90.0),  # calm air is one row, not one per direction
        ("wind_mps", 2.0, 4, 0.0),
    ]
    assert cells[1].flight == Condition(buoyancy=0.9)
    assert cells[2].flight.trim_mass_kg == pytest.approx(0.1)  # g -> kg
    assert cells[3].flight.wind_enu_mps == pytest.approx((-2.0, 0.0, 0.0), abs=1e-12)
    assert cells[4].flight.wind_enu_mps == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)


def _metric(completed, time_per_square_s, registrations=12):
    return {"completed": completed, "time_per_square_s": time_per_square_s, "registrations": registrations}


def test_table_rows_copy_completion_and_time():
    _, rows = grid((1.0, 0.9), (), (0.0, 2.0), (90.0,))
    metrics = [_metric(True, 237.0), _metric(False, None, 7), _metric(False, 300.0, 11)]
    out = table_rows("pid", metrics, rows)
    assert out == [
        {
            "controller": "pid",
            "condition": "buoyancy",
            "value": 1.0,
            "completed": True,
            "time_per_square_s": 237.0,
            "registrations": 12,
        },
        {
            "controller": "pid",
            "condition": "buoyancy",
            "value": 0.9,
            "completed": False,
            "time_per_square_s": None,
            "registrations": 7,
        },
        {
            "controller": "pid",
            "condition": "wind_mps",
            "value": 0.0,
            "completed": True,
            "time_per_square_s": 237.0,
            "registrations": 12,
            "wind_from_deg": 90.0,
        },
        {
            "controller": "pid",
            "condition": "wind_mps",
            "value": 2.0,
            "completed": False,  # a time without completion is not reported
            "time_per_square_s": None,
            "registrations": 11,
            "wind_from_deg": 90.0,
        },
    ]


def _hand_rows():
    _, rows = grid((1.0, 0.95, 0.9), (), (2.0,), (90.0,))
    pid = table_rows(
        "pid",
        [_metric(True, 237.4), _metric(True, 301.6), _metric(False, None, 5), _metric(True, 250.0)],
        rows,
    )
    policy = table_rows(
        "policy",
        [_metric(True, 260.0), _metric(False, None, 9), _metric(False, None, 2), _metric(False, None, 10)],
        rows,
    )
    return pid + policy


def test_markdown_table_has_the_papers_column_and_one_column_per_controller():
    text = markdown(_hand_rows(), 2400.0)
    lines = text.splitlines()
    assert "2400 s" in lines[0]
    assert lines[2] == "| condition | paper's agent | pid | policy |"
    assert lines[3] == "|---|---:|---:|---:|"
    assert lines[4:] == [
        "| buoyancy 1 | 238 | 237 | 260 |",
        "| buoyancy 0.95 | 545 | 302 | NA |",
        "| buoyancy 0.9 | NA | NA | NA |",
        "| wind (m/s) 2 from 90 deg | done | 250 | NA |",
    ]
    assert text.endswith("\n")


def test_papers_numbers_are_table_one():
    assert PAPER_AGENT[("buoyancy", 1.0)] == 238
    assert PAPER_AGENT[("buoyancy", 0.95)] == 545
    assert PAPER_AGENT[("buoyancy", 0.9)] is None
    assert PAPER_AGENT[("wind_mps", 2.0)] is True


def test_markdown_other_wind_direction_has_no_paper_value():
    _, rows = grid((), (), (2.0,), (0.0,))
    lines = markdown(
        table_rows("pid", [_metric(True, 250.0), _metric(True, 250.0)], rows), 2400.0
    ).splitlines()
    assert lines[-1] == "| wind (m/s) 2 from 0 deg | - | 250 |"


def test_write_csv_writes_na_for_a_missing_time(tmp_path):
    path = tmp_path / "robustness.csv"
    write_csv(_hand_rows(), path)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "controller",
        "condition",
        "value",
        "wind_from_deg",
        "completed",
        "time_per_square_s",
        "registrations",
    ]
    assert len(rows) == 8
    assert rows[0] == {
        "controller": "pid",
        "condition": "buoyancy",
        "value": "1.0",
        "wind_from_deg": "",
        "completed": "True",
        "time_per_square_s": "237.4",
        "registrations": "12",
    }
    assert rows[2]["time_per_square_s"] == "NA"
    assert rows[2]["completed"] == "False"
    assert rows[3]["wind_from_deg"] == "90.0"
    assert [r["time_per_square_s"] for r in rows[4:]] == ["260.0", "NA", "NA", "NA"]
