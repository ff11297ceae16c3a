"""What a flight looks like: the blimp's shape in its body frame, and a small 3-D view drawn with
matplotlib's Agg backend (no display needed).

    from blimpjax.integrations.render import BodyShape, FlightView, body_to_enu

    view = FlightView(size_px=(480, 360))
    frame = view.draw(position_enu, body_to_enu(quaternion), trail_enu, target_enu, wind_enu)
    frame.shape  # (360, 480, 3) uint8

`BlimpGymEnv(render_mode="rgb_array")` and `python -m eval.score.tasks --animate` draw with it; the
Rerun recordings (`eval.view.recording`) use `BodyShape` and `body_to_enu`. Everything here is numpy
(matplotlib is imported when a view is made), in the world ENU frame of the tasks and plots: x east,
y north, z up, right-handed. The body frame drawn is FLU (forward, left, up), the simulator's FRD
with y and z turned over.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

# NED -> ENU and FLU -> FRD: each its own inverse.
_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_FRD = np.diag([1.0, -1.0, -1.0])
# The model gives the gondola's front and its motors' station, not its height or width: a drawing's.
GONDOLA_HEIGHT_M, GONDOLA_WIDTH_M = 0.25, 0.3


def ned_to_enu(v_ned: Any) -> np.ndarray:
    """Positions or vectors (..., 3) NED -> ENU, in numpy."""
    return np.asarray(v_ned, np.float64) @ _NED_ENU.T


def body_to_enu(quaternion: Any) -> np.ndarray:
    """The rotation (..., 3, 3) with v_enu = R @ v_flu, from the simulator's quaternion [w, x, y, z]
    (body FRD -> NED, `BlimpState.quaternion`)."""
    q = np.asarray(quaternion, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    ned_frd = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return _NED_ENU @ ned_frd @ _FLU_FRD


@dataclasses.dataclass(frozen=True)
class BodyShape:
    """The blimp's outline in its body frame FLU (m), from the model's own numbers (`BlimpParams`).

    The hull is the prolate ellipsoid of `hull_length_m` x `hull_diameter_m` about the centre of
    volume. The gondola is a box under the hull from its front (the trim mass's point, 1.21 m ahead)
    to as far behind the main motors' station (0.92 m); the model gives no height or width, so
    those (0.25 m, its top on the hull, and 0.3 m) are a drawing's.
    """

    hull_half_sizes_m: tuple[float, float, float] = (2.5, 1.0, 1.0)
    gondola_center_m: tuple[float, float, float] = (0.92, 0.0, -1.125)
    gondola_half_sizes_m: tuple[float, float, float] = (0.29, 0.15, 0.125)
    motors_m: tuple[tuple[float, float, float], ...] = ((0.92, -0.375, -1.10), (0.92, 0.375, -1.10))
    tail_motor_m: tuple[float, float, float] = (-1.57, 0.0, -0.86)

    @classmethod
    def from_params(cls, params: Any = None) -> BodyShape:
        """The shape of `params` (a `BlimpParams`; default: the nominal blimp's)."""
        if params is None:
            from blimpjax.physics.params import BlimpParams

            params = BlimpParams()

        def flu(v: Any) -> tuple[float, float, float]:
            x, y, z = (float(c) for c in np.asarray(v, np.float64).reshape(3))
            return (x, -y, -z)

        length, diameter = float(params.hull_length_m), float(params.hull_diameter_m)
        front = flu(params.trim_position_m)
        motor = flu(params.motor_position_m)
        back = 2 * motor[0] - front[0]  # as far behind the motors as the front is ahead
        top = -diameter / 2
        return cls(
            hull_half_sizes_m=(length / 2, diameter / 2, diameter / 2),
            gondola_center_m=((front[0] + back) / 2, 0.0, top - GONDOLA_HEIGHT_M / 2),
            gondola_half_sizes_m=((front[0] - back) / 2, GONDOLA_WIDTH_M / 2, GONDOLA_HEIGHT_M / 2),
            motors_m=((motor[0], motor[1], motor[2]), (motor[0], -motor[1], motor[2])),
            tail_motor_m=flu(params.tail_motor_position_m),
        )

    def outline(self, points_per_ring: int = 48) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Polylines (k, 3) in FLU: the hull's (its waterline, keel line and three frames across it) and the
        gondola's edges."""
        a, b, c = self.hull_half_sizes_m
        t = np.linspace(0.0, 2 * math.pi, points_per_ring + 1)
        zero = np.zeros_like(t)
        lines = [
            np.stack([a * np.cos(t), b * np.sin(t), zero], -1),  # waterline
            np.stack([a * np.cos(t), zero, c * np.sin(t)], -1),  # keel line
        ]
        for x in (0.0, 0.5 * a, -0.5 * a):  # frames across the hull
            r = math.sqrt(max(1.0 - (x / a) ** 2, 0.0))
            lines.append(np.stack([np.full_like(t, x), b * r * np.cos(t), c * r * np.sin(t)], -1))
        edges = []
        centre, half = np.asarray(self.gondola_center_m), np.asarray(self.gondola_half_sizes_m)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        points = centre + corners * half
        for i in range(8):
            for j in range(i + 1, 8):
                if np.sum(corners[i] != corners[j]) == 1:  # an edge: one coordinate differs
                    edges.append(points[[i, j]])
        return lines, edges


@dataclasses.dataclass
class FlightView:
    """A 3-D view of one or more blimps, drawn to RGB arrays with matplotlib's Agg backend.

    `scale` draws the blimp that many times its size (1: to scale); None picks one that makes its
    length about a tenth of the view, since a 5 m blimp in a 200 m scene is a dot. The figure is
    made once and redrawn per frame.
    """

    size_px: tuple[int, int] = (480, 360)
    panels: int = 1
    shape: BodyShape = dataclasses.field(default_factory=BodyShape)
    success_radius_m: float = 10.0
    scale: float | None = None
    zoom: float = 1.0  # matplotlib's 3-D zoom: above 1 for flat boxes (a task's square), which leave room
    wind_arrow_s: float = 8.0  # the wind arrow is the distance the air moves in this long
    _figure: Any = dataclasses.field(default=None, repr=False)

    def __post_init__(self) -> None:
        # Drawn in every frame, made once: the blimp's outline and the success sphere's three rings.
        self._hull, self._gondola = self.shape.outline()
        t, r = np.linspace(0.0, 2 * math.pi, 49), self.success_radius_m
        zero = 0 * t
        self._rings = [
            np.stack([r * np.cos(t), r * np.sin(t), zero], -1),
            np.stack([r * np.cos(t), zero, r * np.sin(t)], -1),
            np.stack([zero, r * np.cos(t), r * np.sin(t)], -1),
        ]

    def _axes(self):
        if self._figure is None:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            dpi = 100
            figure = Figure(figsize=(self.size_px[0] / dpi, self.size_px[1] / dpi), dpi=dpi)
            FigureCanvasAgg(figure)
            figure.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.92, wspace=0.0)
            self._figure = figure
        figure = self._figure
        figure.clear()
        axes = [figure.add_subplot(1, self.panels, i + 1, projection="3d") for i in range(self.panels)]
        return figure, axes

    def draw(
        self,
        position_enu: Any,
        body_to_enu_matrix: Any,
        trail_enu: Any,
        target_enu: Any,
        wind_enu_mps: Any,
        title: str = "",
        limits: tuple[np.ndarray, np.ndarray] | None = None,
        waypoints_enu: Any = None,
    ) -> np.ndarray:
        """One panel's frame (height, width, 3) uint8; see `draw_panels` for its arguments."""
        panel = {
            "position_enu": position_enu,
            "body_to_enu_matrix": body_to_enu_matrix,
            "trail_enu": trail_enu,
            "target_enu": target_enu,
            "wind_enu_mps": wind_enu_mps,
            "title": title,
        }
        return self.draw_panels([panel], limits=limits, waypoints_enu=waypoints_enu)

    def draw_panels(
        self,
        panels: list[dict],
        limits: tuple[np.ndarray, np.ndarray] | None = None,
        waypoints_enu: Any = None,
        caption: str = "",
    ) -> np.ndarray:
        """A frame of `self.panels` side-by-side views, one dict per panel with: `position_enu` (3,),
        `body_to_enu_matrix` (3, 3), `trail_enu` (k, 3), `target_enu` (3,), `wind_enu_mps` (3,) and
        `title`. `limits` (low (3,), high (3,)) fixes the box shown (default: the panel's trail, blimp and
        target, with a margin); `waypoints_enu` (n, 3) are drawn in every panel."""
        if len(panels) != self.panels:
            raise ValueError(f"this view draws {self.panels} panels, got {len(panels)}")
        figure, axes = self._axes()
        for ax, panel in zip(axes, panels, strict=True):
            self._panel(ax, panel, limits, waypoints_enu)
        if caption:
            figure.suptitle(caption, fontsize=9, y=0.995)
        canvas = figure.canvas
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def _panel(self, ax, panel: dict, limits, waypoints_enu) -> None:
        from matplotlib.ticker import MaxNLocator

        position = np.asarray(panel["position_enu"], np.float64).reshape(3)
        rotation = np.asarray(panel["body_to_enu_matrix"], np.float64).reshape(3, 3)
        trail = np.asarray(panel["trail_enu"], np.float64).reshape(-1, 3)
        target = np.asarray(panel["target_enu"], np.float64).reshape(3)
        wind = np.asarray(panel["wind_enu_mps"], np.float64).reshape(3)
        if limits is None:
            points = np.vstack([trail, position[None], target[None]])
            low, high = points.min(0) - self.success_radius_m, points.max(0) + self.success_radius_m
        else:
            low, high = (np.asarray(v, np.float64) for v in limits)
        # Each axis its own range, none under a third of the widest, so a flat flight stays readable.
        centre = (low + high) / 2
        spans = np.maximum(high - low, np.max(high - low) / 3)
        low, high = centre - spans / 2, centre + spans / 2
        span = float(np.max(spans))
        length = 2 * self.shape.hull_half_sizes_m[0]
        scale = self.scale if self.scale is not None else max(1.0, span / 10 / length)
        if waypoints_enu is not None:
            w = np.asarray(waypoints_enu, np.float64).reshape(-1, 3)
            ax.plot(*np.vstack([w, w[:1]]).T, color="tab:red", lw=0.8, ls=":")
        if len(trail) > 1:
            ax.plot(*trail.T, color="tab:blue", lw=1.0)
        ax.plot(*target, marker="*", color="tab:red", ms=9, ls="")
        for ring in self._rings:
            ax.plot(*(target + ring).T, color="tab:red", lw=0.5, alpha=0.6)
        for lines, colour, width in ((self._hull, "0.35", 0.7), (self._gondola, "0.05", 1.0)):
            for line in lines:
                world = position + (line * scale) @ rotation.T
                ax.plot(*world.T, color=colour, lw=width)
        nose = position + rotation @ np.array([self.shape.hull_half_sizes_m[0] * scale * 1.4, 0.0, 0.0])
        ax.plot(*np.stack([position, nose]).T, color="tab:orange", lw=1.5)
        speed = float(np.linalg.norm(wind))
        if speed > 1e-3:
            arrow = wind * self.wind_arrow_s
            ax.quiver(*position, *arrow, color="tab:cyan", lw=2.0, arrow_length_ratio=0.25)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_zlim(low[2], high[2])
        ax.set_box_aspect(tuple(spans / span), zoom=self.zoom)
        ax.set_xlabel("east (m)", fontsize=7, labelpad=-6)
        ax.set_ylabel("north (m)", fontsize=7, labelpad=-6)
        ax.set_zlabel("up (m)", fontsize=7, labelpad=-6)
        ax.tick_params(labelsize=6, pad=-2)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        ax.view_init(elev=30.0, azim=-60.0)
        words = [panel.get("title", "")]
        words.append(f"wind {speed:.1f} m/s" if speed > 1e-3 else "calm")
        if scale >= 1.5:
            words.append(f"blimp x{scale:.0f}")
        ax.set_title("  ".join(w for w in words if w), fontsize=8, pad=0)
