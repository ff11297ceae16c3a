"""The reward of `BlimpEnv`'s step, one pure function of what the step measured (docs/environment.md,
"Reward"): the paper's eq. (5)-(9), our progress, crash, altitude-hold and time-to-go terms, each term and
the total. `blimpjax.envs.reward_replay` applies it to flights already flown.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from blimpjax.envs.config import EnvConfig
from blimpjax.onboard.layout import OBS_SCALE

# Every term of the reward, in the order `reward_terms` returns them (state.metrics holds each).
REWARD_TERMS = (
    "reward_success",
    "reward_track",
    "reward_navigate",
    "reward_hover",
    "reward_act",
    "reward_progress",
    "reward_crash",
    "reward_altitude_hold",
    "reward_time_to_go",
)

PROGRESS_SPEED_MPS = 4.0


def reward_terms(
    config: EnvConfig,
    obs: jax.Array,
    distance_m: jax.Array,
    command: jax.Array,
    approach_mps: jax.Array | float = 0.0,
    crashed: jax.Array | bool = False,
    altitude_error_m: jax.Array | float | None = None,
    planar_distance_m: jax.Array | float | None = None,
    time_to_go_s: tuple[jax.Array, jax.Array] | tuple[float, float] = (0.0, 0.0),
) -> dict[str, jax.Array]:
    """Paper eq. (5)-(9) from a (scaled) observation, plus our optional progress and crash terms; every term
    and the total.

    `approach_mps` is the rate the 3-D distance to the target fell over the step. The progress
    term `w_progress * approach_mps / PROGRESS_SPEED_MPS` is a difference of potentials
    (distance), so it sums to about (first distance - last distance) / 2 m over an episode: it
    tells the learner at once that flying toward the target pays, without changing where the
    reward is highest. `w_progress = 0` is the paper's reward (`EnvConfig` defaults to 0.5, the main
    job's).

    `crash_penalty` is paid once on the step that touches the ground, after the clip. Without it
    a crash is the best way out of an episode of negative rewards: it ends the episode (no
    bootstrap), so the returns of the steps that would have followed are never paid. With the
    full preset's reverse thrust and vectoring an agent finds that dive within minutes. A
    penalty of about 1 / (1 - gamma) (50 at gamma 0.98) costs a crash as much as the worst clipped
    reward for ever after. `crash_penalty = 0` (the default) is the paper's reward.

    `w_altitude_hold * exp(-(altitude_error_m / altitude_hold_scale_m)^2)` is paid on every step,
    after the clip, from the true altitude error `altitude_error_m` (+ = above the target; the
    env passes the true one, not the noisy observation's; without it, the observation's). Inside the success
    radius the paper's reward is nearly flat (5 m of altitude error costs 0.015 of the 1 paid for
    being there, and the clip often removes even that), so nothing asks a policy to hold the
    target's altitude rather than a standing offset; this term does. `w_altitude_hold = 0` is
    the paper's reward. With `altitude_hold_planar_m` R > 0 the term is also weighted by
    `exp(-(planar_distance_m / R)^2)` (the true planar distance to the target, as the altitude
    error), so that holding the altitude pays most at the target and never outbids reaching it.

    `w_time_to_go * (time_to_go_s[0] - shaping_gamma * time_to_go_s[1])` is potential-based shaping
    (Ng, Harada and Russell 1999), `gamma * phi(s') - phi(s)` with `phi = -w_time_to_go * time to go`, from
    the time to go before and after the step (`blimpjax.envs.time_to_go`), after the clip. With
    `shaping_gamma` equal to the learner's discount it leaves every policy's ranking under the
    discounted return unchanged; it tells the learner at once which way the target lies, in time,
    as the planner counts it. `w_time_to_go = 0` is the paper's reward.
    """
    z_r, l_r, psi_r = jnp.abs(obs[7]), jnp.abs(obs[5]), jnp.abs(obs[6])
    inside = distance_m <= config.success_radius_m
    r_success = inside.astype(jnp.float32)
    r_navigate = -(config.navigate_z * z_r + config.navigate_l * l_r + config.navigate_psi * psi_r)
    r_hover = -(config.hover_z * z_r + config.hover_l * l_r)
    r_track = jnp.where(inside, r_hover, r_navigate)
    r_act = -config.action_weight * jnp.sqrt(jnp.sum(command[:3] ** 2) + 1e-12)
    r_progress = jnp.asarray(approach_mps, jnp.float32) / PROGRESS_SPEED_MPS
    total = (
        config.w_success * r_success
        + config.w_track * r_track
        + config.w_act * r_act
        + config.w_progress * r_progress
    )
    if config.reward_clip:
        total = jnp.clip(total, -1.0, 1.0)
    r_crash = -jnp.asarray(crashed, jnp.float32)
    # obs[7] is the target's depth below the blimp, scaled: + = above the target
    if altitude_error_m is None:
        altitude_error_m = obs[7] * OBS_SCALE[7]
    r_altitude_hold = jnp.exp(
        -((jnp.asarray(altitude_error_m, jnp.float32) / config.altitude_hold_scale_m) ** 2)
    )
    if planar_distance_m is None:
        planar_distance_m = jnp.abs(obs[5]) * OBS_SCALE[5]
    radius = jnp.maximum(config.altitude_hold_planar_m, 1e-6)
    near = jnp.exp(-((jnp.asarray(planar_distance_m, jnp.float32) / radius) ** 2))
    r_altitude_hold = r_altitude_hold * jnp.where(config.altitude_hold_planar_m > 0, near, 1.0)
    before_s, after_s = (jnp.asarray(t, jnp.float32) for t in time_to_go_s)
    r_time_to_go = before_s - config.shaping_gamma * after_s
    total = total + config.crash_penalty * r_crash + config.w_altitude_hold * r_altitude_hold
    total = total + config.w_time_to_go * r_time_to_go
    terms = (
        r_success,
        r_track,
        r_navigate,
        r_hover,
        r_act,
        r_progress,
        r_crash,
        r_altitude_hold,
        r_time_to_go,
    )
    return {"reward": total, **dict(zip(REWARD_TERMS, terms, strict=True))}
