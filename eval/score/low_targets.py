"""The `low-targets` investigation of `eval.score.descent` (its docstring says what it measures): how the
PID, the trainer's teacher (the PID in the agent's 7 actions) and policies fly the low targets of the
trainer's evaluation episodes.

    python -m eval.score.descent low-targets --policy checkpoints/main-qrdqn/policy.npz --low-m 25
"""

from __future__ import annotations

from pathlib import Path

from blimpjax.control.teacher import TeacherController
from train.common.launch import UsageError

# the times (s) of the profile, and the window of its sink rate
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

    from blimpjax.control.controllers import PIDController, load_controller
    from blimpjax.envs.blimp import BlimpEnv
    from blimpjax.envs.config import make_config
    from blimpjax.envs.rollout import rollout

    config = make_config("paper")
    env = BlimpEnv(config.replace(auto_reset=False))
    start = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(10_000), episodes))
    low = np.flatnonzero(-np.asarray(start.info["target_ned"][:, 2]) < low_m)
    if not len(low):
        raise UsageError(f"--low-m {low_m:g}: no target of the {episodes} episodes is below it")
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

    def step_at(t):
        return min(round(t / (config.ticks_per_step * config.dt)), config.episode_steps) - 1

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


def low_targets_report(policies: tuple[Path, ...], episodes: int, low_m: float) -> dict:
    """`low-targets`: the profile of the controllers and `policies` on the low targets, printed."""
    profile = low_target_profile(policies, episodes, low_m)
    print(
        f"\nflying the {profile['episodes']} targets below {low_m:g} m (mean "
        f"{profile['mean_target_altitude_m']:.1f} m) "
        "from 100 m: mean altitude / thrust / elevator at"
    )
    print(f"{'':>40}" + "".join(f"{f'{t} s':>18}" for t in PROFILE_S))
    names = ["pid", "teacher", *map(str, policies)]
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
    return {"low_target_profile": profile}
