"""Task metrics from trajectories (docs/environment.md, "Evaluation tasks"): pure numpy, one run.

A trajectory is sampled once per policy step (0.5 s); positions are world ENU (x east, y north,
z up) like the paper's figures. Waypoint switching itself is `advance_waypoint`, the one rule
that both the simulation (after every 0.5 s policy step) and `waypoint_indices` (replaying a hand-made or
recorded path) use.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def advance_waypoint(
    index: jax.Array, position: jax.Array, waypoints: jax.Array, radius_m: float, total: int
) -> jax.Array:
    """The next waypoint registration: `index` counts registrations, the current target is
    `waypoints[index % k]`; it is registered (index + 1) once the blimp is within `radius_m`
    (3-D) of it, until `total` registrations (laps x k) are done. Any frame, as long as both
    positions use the same one."""
    if total == 0:
        return index
    target = waypoints[jnp.minimum(index, total - 1) % waypoints.shape[0]]
    inside = jnp.sqrt(jnp.sum((position - target) ** 2)) <= radius_m
    return jnp.where(inside & (index < total), index + 1, index)


def target_index(index: jax.Array, num_waypoints: int, total: int) -> jax.Array:
    """Which waypoint is the target after `index` registrations (the last one once all are done)."""
    return jnp.minimum(index, max(total - 1, 0)) % num_waypoints


def waypoint_indices(
    position_enu: np.ndarray, waypoints_enu: np.ndarray, radius_m: float, total: int
) -> np.ndarray:
    """Registrations done after each sample of a path (T, 3): the rule the simulation applies."""

    def body(index, position):
        index = advance_waypoint(index, position, jnp.asarray(waypoints_enu, jnp.float32), radius_m, total)
        return index, index

    _, indices = jax.lax.scan(body, jnp.int32(0), jnp.asarray(position_enu, jnp.float32))
    return np.asarray(indices)


def registration_times(time_s: np.ndarray, index: np.ndarray, total: int) -> list[float]:
    """Time of each registration 1..total that happened (the first sample where the count reaches it)."""
    times = []
    for k in range(1, total + 1):
        hit = np.flatnonzero(index >= k)
        if hit.size == 0:
            break
        times.append(float(time_s[hit[0]]))
    return times


def lap_times(time_s: np.ndarray, index: np.ndarray, waypoints_per_lap: int, laps: int) -> list[float]:
    """Duration of each completed lap; lap k ends at registration k x waypoints_per_lap, the first
    lap starts at t = 0 (so it includes the leg from the spawn point to the first waypoint)."""
    times = registration_times(time_s, index, waypoints_per_lap * laps)
    ends = [
        times[k * waypoints_per_lap - 1] for k in range(1, laps + 1) if k * waypoints_per_lap <= len(times)
    ]
    return [float(d) for d in np.diff([0.0, *ends])]


def distance_to_polygon(point_xy: np.ndarray, vertices_xy: np.ndarray) -> np.ndarray:
    """Planar distance of points (T, 2) to the closed polygon through vertices (k, 2): cross-track error."""
    a = np.asarray(vertices_xy, np.float64)
    b = np.roll(a, -1, axis=0)
    p = np.asarray(point_xy, np.float64)[:, None, :]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.min(np.linalg.norm(p - nearest, axis=-1), axis=-1)


def energy(time_s: np.ndarray, actuators: np.ndarray) -> float:
    """Integral of motor effort ||(m0, m1, m2)|| dt over the samples (the paper's r_act, integrated),
    in normalised-command seconds: 100 s at half thrust on both main motors is 70.7."""
    dt = np.diff(np.concatenate([[0.0], np.asarray(time_s, np.float64)]))
    return float(np.sum(np.linalg.norm(np.asarray(actuators)[:, :3], axis=-1) * dt))


def square_metrics(run: dict, waypoints_enu: np.ndarray, laps: int) -> dict:
    """completed, time_s, lap_times_s and the tracking errors over the flight up to completion."""
    k = len(waypoints_enu)
    laps_done = lap_times(run["time_s"], run["waypoint_index"], k, laps)
    completed = len(laps_done) == laps and not bool(run["crashed"][-1])
    end = end_sample(run, sum(laps_done) if completed else None)
    position = run["position_enu"][:end]
    altitude_error = position[:, 2] - waypoints_enu[0][2]
    return {
        "completed": completed,
        "time_s": float(sum(laps_done)) if completed else None,
        "lap_times_s": laps_done,
        "time_per_square_s": float(sum(laps_done) / laps) if completed else None,
        "registrations": int(run["waypoint_index"][end - 1]),
        "mean_altitude_error_m": float(np.mean(altitude_error)),
        "max_altitude_error_m": float(np.max(np.abs(altitude_error))),
        "mean_cross_track_m": float(np.mean(distance_to_polygon(position[:, :2], waypoints_enu[:, :2]))),
        "energy": energy(run["time_s"][:end], run["actuators"][:end]),
        "crashed": bool(run["crashed"][-1]),
    }


def hover_metrics(run: dict, target_enu: np.ndarray) -> dict:
    """Horizontal distance (mean, 95th percentile) and the signed altitude error (+ = above) over the run."""
    position = run["position_enu"]
    horizontal = np.linalg.norm(position[:, :2] - target_enu[:2], axis=-1)
    crashed = bool(run["crashed"][-1])
    return {
        "completed": not crashed,
        "time_s": float(run["time_s"][-1]),
        "mean_horizontal_distance_m": float(np.mean(horizontal)),
        "p95_horizontal_distance_m": float(np.percentile(horizontal, 95)),
        "mean_altitude_error_m": float(np.mean(position[:, 2] - target_enu[2])),
        "energy": energy(run["time_s"], run["actuators"]),
        "crashed": crashed,
    }


def far_start_metrics(run: dict, target_enu: np.ndarray, reach_radius_m: float = 10.0) -> dict:
    """Time to first come within `reach_radius_m` (3-D) and the largest undershoot below the target
    altitude."""
    position = run["position_enu"]
    distance = np.linalg.norm(position - target_enu, axis=-1)
    hit = np.flatnonzero(distance <= reach_radius_m)
    undershoot = float(max(0.0, np.max(target_enu[2] - position[:, 2])))
    crashed = bool(run["crashed"][-1])
    completed = bool(hit.size) and not crashed
    return {
        "completed": completed,
        "time_s": float(run["time_s"][hit[0]]) if completed else None,
        "time_to_reach_s": float(run["time_s"][hit[0]]) if hit.size else None,
        "max_altitude_undershoot_m": undershoot,
        "mean_altitude_error_m": float(np.mean(position[:, 2] - target_enu[2])),
        "final_distance_m": float(distance[-1]),
        "energy": energy(run["time_s"], run["actuators"]),
        "crashed": crashed,
    }


def end_sample(run: dict, completion_time_s: float | None) -> int:
    """Samples up to and including completion (all of them when the task was not completed)."""
    if completion_time_s is None:
        return len(run["time_s"])
    return int(np.searchsorted(run["time_s"], completion_time_s - 1e-6)) + 1
