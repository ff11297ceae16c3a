"""Flights as an animated figure (GIF, or APNG for a `.png` path): the controllers side by side, each in
its own 3-D view of the same box, drawn by `blimpjax.integrations.render.FlightView` (matplotlib, Agg).

    python -m eval.score.tasks --controller pid checkpoints/robust-qrdqn/policy.npz --task square \\
        --wind -4 0 0 --duration 720 --animate square-wind4.gif
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from blimpjax.integrations.render import FlightView, body_to_enu
from eval.progress import progress

FORMATS = (".gif", ".png")


def animate_flights(
    path: Path,
    flights: dict[str, dict],
    waypoints_enu: np.ndarray,
    total_waypoints: int = 0,
    frames: int = 100,
    fps: float = 10.0,
    size_px: tuple[int, int] | None = None,
    success_radius_m: float = 10.0,
    caption: str = "",
) -> int:
    """Write `flights` (name -> `eval.score.tasks.fly_task` samples, all of one length) as `frames` frames
    spread evenly over the flight, `fps` per second. Returns the file's size in bytes."""
    names = list(flights)
    steps = len(next(iter(flights.values()))["time_s"])
    size_px = size_px or (480 * len(names), 400)
    view = FlightView(size_px=size_px, panels=len(names), success_radius_m=success_radius_m, zoom=1.4)
    waypoints = np.asarray(waypoints_enu, np.float64).reshape(-1, 3)
    points = np.vstack([waypoints, *(f["position_enu"] for f in flights.values())])
    limits = (points.min(0) - success_radius_m, points.max(0) + success_radius_m)
    rotations = {name: body_to_enu(f["quaternion"]) for name, f in flights.items()}
    done_at = {name: completion_time(f, total_waypoints) for name, f in flights.items()}
    images = []
    for k in progress(np.unique(np.linspace(0, steps - 1, frames).round().astype(int)), "frames"):
        panels = []
        for name in names:
            f = flights[name]
            status = ""
            if "crashed" in f and bool(f["crashed"][k]):
                status = "crashed"
            elif done_at[name] is not None and f["time_s"][k] >= done_at[name]:
                status = f"done in {done_at[name]:.0f} s"
            elif total_waypoints and "waypoint_index" in f:
                status = f"{min(int(f['waypoint_index'][k]), total_waypoints)}/{total_waypoints} waypoints"
            panels.append(
                dict(
                    position_enu=f["position_enu"][k],
                    body_to_enu_matrix=rotations[name][k],
                    trail_enu=f["position_enu"][: k + 1],
                    target_enu=f["target_enu"][k],
                    wind_enu_mps=f["wind_enu_mps"][k],
                    title=f"{name}  {status}".strip(),
                )
            )
        time_s = float(flights[names[0]]["time_s"][k])
        label = f"{caption}  t = {time_s:.0f} s".strip()
        images.append(view.draw_panels(panels, limits=limits, waypoints_enu=waypoints, caption=label))
    return write_frames(path, images, fps)


def completion_time(flight: dict, total_waypoints: int) -> float | None:
    """When the flight registered its last waypoint (s), or None."""
    if not total_waypoints or "waypoint_index" not in flight:
        return None
    done = np.flatnonzero(np.asarray(flight["waypoint_index"]) >= total_waypoints)
    return float(flight["time_s"][done[0]]) if len(done) else None


def wind_words(wind_enu_mps) -> str:
    """'calm', or '4 m/s from 90 deg' (the compass direction the wind blows from)."""
    east, north = float(wind_enu_mps[0]), float(wind_enu_mps[1])
    speed = float(np.linalg.norm(wind_enu_mps))
    if speed < 1e-6:
        return "calm"
    return f"wind {speed:.3g} m/s from {np.degrees(np.arctan2(-east, -north)) % 360:.0f} deg"


def write_frames(path: Path, images: list[np.ndarray], fps: float) -> int:
    """RGB frames (h, w, 3) uint8 to an animated GIF (one shared 64-colour palette) or APNG; its size in
    bytes."""
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"{path}: an animation is a .gif or an (A)PNG .png")
    duration_ms = int(round(1000.0 / fps))
    if path.suffix.lower() == ".gif":
        palette = Image.fromarray(images[len(images) // 2]).quantize(
            colors=64, method=Image.Quantize.MEDIANCUT
        )
        frames = [Image.fromarray(a).quantize(palette=palette, dither=Image.Dither.NONE) for a in images]
    else:
        frames = [Image.fromarray(a) for a in images]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0, optimize=True)
    return path.stat().st_size
