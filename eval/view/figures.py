"""The paper's figures from our runs (PNG, matplotlib): square, hover, far start, wind, robustness.

Colours follow the paper: the reference in red, the PID in black, policies in green, then
other colours. Positions are world ENU, like the paper's plots.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

POLICY_COLOURS = ("tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown")
WIND_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:red", "tab:purple", "tab:brown")


def colours(names: list[str]) -> dict[str, str]:
    """PID black, policies green, blue, ... in order."""
    out, k = {}, 0
    for name in names:
        if name.startswith("pid"):
            out[name] = "black"
        else:
            out[name] = POLICY_COLOURS[k % len(POLICY_COLOURS)]
            k += 1
    return out


def _flown(run: dict, result: dict | None) -> slice:
    """Samples up to the square's completion, so a finished run does not trail its hover after the last
    lap."""
    from eval.score.metrics import end_sample

    if result and result.get("completed") and result.get("lap_times_s"):
        return slice(0, end_sample(run, result["time_s"]))
    return slice(None)


def _reference(ax_xy, ax_alt, task) -> None:
    waypoints = np.asarray(task.waypoints_enu)
    if task.laps:
        loop = np.vstack([waypoints, waypoints[:1]])
        ax_xy.plot(loop[:, 0], loop[:, 1], "r-", lw=1.5, label="reference")
    ax_xy.plot(waypoints[:, 0], waypoints[:, 1], "r*", ms=12, label=None if task.laps else "target")
    ax_alt.axhline(waypoints[0, 2], color="r", lw=1.5, label="reference")


def task_figure(task, runs: dict[str, dict], results: list[dict], path: Path) -> None:
    """Square and hover: planar trajectory and altitude against time. Far start: also the reward terms."""
    by_name = {r["controller"]: r for r in results}
    far = task.name == "far"
    fig, axes = plt.subplots(1, 3 if far else 2, figsize=(16 if far else 12, 5))
    ax_xy, ax_alt = axes[0], axes[1]
    _reference(ax_xy, ax_alt, task)
    palette = colours(list(runs))
    for name, run in runs.items():
        s = _flown(run, by_name.get(name))
        p = run["position_enu"][s]
        ax_xy.plot(p[:, 0], p[:, 1], color=palette[name], lw=1, label=name)
        ax_alt.plot(run["time_s"][s], p[:, 2], color=palette[name], lw=1, label=name)
    ax_xy.plot(*task.spawn_enu[:2], "ko", mfc="none", label="spawn")
    ax_xy.set(
        xlabel="x east (m)", ylabel="y north (m)", title=f"{task.name}: planar trajectory", aspect="equal"
    )
    ax_alt.set(xlabel="time (s)", ylabel="altitude (m)", title=f"{task.name}: altitude")
    ax_xy.legend(fontsize=8)
    ax_alt.legend(fontsize=8)
    if far:
        ax = axes[2]
        styles = {"reward": "-", "reward_success": "--", "reward_track": ":", "reward_act": "-."}
        for name, run in runs.items():
            for term, style in styles.items():
                label = f"{name}: {term.replace('reward_', '') if term != 'reward' else 'total'}"
                ax.plot(run["time_s"], run[term], style, color=palette[name], lw=1, label=label)
        ax.set(xlabel="time (s)", ylabel="reward per step", title="far start: reward terms (paper eq. 5-9)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def wind_figure(
    controller: str, winds: list[tuple[float, dict]], path: Path, task, wind_from_deg: float | None = None
) -> None:
    """The wind study for one controller on `task` (the square): trajectories per wind speed, motor
    command and distance to the target."""

    fig = plt.figure(figsize=(13, 6))
    ax_xy = fig.add_subplot(1, 2, 1)
    ax_m = fig.add_subplot(2, 2, 2)
    ax_d = fig.add_subplot(2, 2, 4, sharex=ax_m)
    corners = np.asarray(task.waypoints_enu)
    loop = np.vstack([corners, corners[:1]])
    ax_xy.plot(loop[:, 0], loop[:, 1], "r-", lw=1.5, label="reference")
    for k, (speed, run) in enumerate(sorted(winds, key=lambda w: w[0])):
        colour = WIND_COLOURS[k % len(WIND_COLOURS)]
        p = run["position_enu"]
        done = int(run["waypoint_index"][-1]) >= task.total_registrations
        end = int(np.argmax(run["waypoint_index"] >= task.total_registrations)) + 1 if done else len(p)
        label = f"{speed:g} m/s" + ("" if done else " (not completed)")
        ax_xy.plot(p[:end, 0], p[:end, 1], color=colour, lw=1, label=label)
        ax_m.plot(run["time_s"][:end], 100 * run["actuators"][:end, 0], color=colour, lw=1, label=label)
        distance = np.linalg.norm(run["target_enu"] - p, axis=-1)
        ax_d.plot(run["time_s"][:end], distance[:end], color=colour, lw=1, label=label)
    if wind_from_deg is not None:  # the dark arrow of the paper's figure: the direction the air moves
        to = np.radians(wind_from_deg + 180.0)
        tip = np.array([0.85, 0.85]) + 0.08 * np.array([np.sin(to), np.cos(to)])
        ax_xy.annotate(
            "", xy=tip, xytext=(0.85, 0.85), xycoords="axes fraction", arrowprops=dict(color="black", width=2)
        )
        ax_xy.text(0.85, 0.97, "wind", transform=ax_xy.transAxes, ha="center")
    ax_xy.set(
        xlabel="x east (m)",
        ylabel="y north (m)",
        title=f"{controller}: square in a constant wind",
        aspect="equal",
    )
    ax_xy.legend(fontsize=8)
    ax_m.set(ylabel="motor m0 (%)", title="motor command and distance to the current waypoint")
    ax_d.axhline(task.switch_radius_m, color="grey", lw=0.8, ls="--", label="15 m switch")
    ax_d.set(xlabel="time (s)", ylabel="distance to waypoint (m)")
    ax_d.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def robustness_chart(
    rows: list[dict], path: Path, time_limit_s: float, paper_agent: dict, units: dict[str, str]
) -> None:
    """Time per square for each condition and controller, the paper's agent (`paper_agent`, its
    Table I) included; NA as a hatched bar. `units` labels each condition's axis."""

    groups = list(dict.fromkeys(r["condition"] for r in rows))
    controllers = ["paper's agent", *dict.fromkeys(r["controller"] for r in rows)]
    palette = {"paper's agent": "tab:grey", **colours(controllers[1:])}
    lookup = {(r["controller"], r["condition"], r["value"], r.get("wind_from_deg")): r for r in rows}
    cap = time_limit_s / 3.0  # the height of an NA bar: the time limit per square
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4.5), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        keys = list(
            dict.fromkeys((r["value"], r.get("wind_from_deg")) for r in rows if r["condition"] == group)
        )
        width = 0.8 / len(controllers)
        for j, name in enumerate(controllers):
            for i, (value, direction) in enumerate(keys):
                if name == "paper's agent":
                    paper = paper_agent.get((group, float(value)), "-")
                    if paper == "-" or paper is True:
                        continue  # not in the paper, or done without a time
                    completed, seconds = paper is not None, paper
                else:
                    row = lookup[(name, group, value, direction)]
                    completed, seconds = row["completed"], row["time_per_square_s"]
                x = i + (j - (len(controllers) - 1) / 2) * width
                if completed:
                    ax.bar(x, seconds, width, color=palette[name], label=name if i == 0 else None)
                else:
                    ax.bar(
                        x,
                        cap,
                        width,
                        color="white",
                        edgecolor=palette[name],
                        hatch="//",
                        label=name if i == 0 else None,
                    )
                    ax.text(x, cap, "NA", ha="center", va="bottom", fontsize=7)
        ax.set_xticks(
            range(len(keys)), [f"{v:g}" + (f"\n{d:g} deg" if d is not None and v else "") for v, d in keys]
        )
        ax.set(xlabel=units[group], ylabel="time per square (s)", ylim=(0, cap * 1.12))
        ax.axhline(cap, color="grey", lw=0.6, ls=":")
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"Robustness: time per square (NA = 3 laps not done in {time_limit_s:.0f} s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
