"""Environment configuration and its presets (docs/environment.md).

`EnvConfig` is a `flax.struct` dataclass: the fields that change the shape of the problem
(preset, action set, episode length) are static; every number (reward weights, noise, radii,
randomisation ranges) is a pytree leaf, so a trainer can `vmap` a sweep over reward weights.
Presets are plain functions: `paper_config()`, `full_config()`, or `make_config("full", ...)`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from blimpjax.physics.dynamics import DEFAULT_INTEGRATOR, INTEGRATORS
from blimpjax.physics.validation import check_range, coerce_sequences, is_concrete

PRESETS = ("paper", "full")
# What the agent's actions move: the commands themselves, or a correction on the PID's (EnvConfig.residual).
RESIDUALS = ("none", "pid")
# The paper's env pins the servo at one end of its range (AutonomousBlimpDRL v1.0 action.py:
# cur_act[5] = -1, PWM 1000); the reference's mapping (airship_simulation gcs_blimp.py:
# stick_angle = 100 deg * -pwm_channel) turns the stick 100 deg from straight up, i.e. the thrust
# points 10 deg below the body x axis. Our servo is mu = s * 90 deg, + = up.
PAPER_SERVO = -10.0 / 90.0


# Each field's metadata keeps its default as a plain value too, so that a command line can read the
# defaults without building an EnvConfig, i.e. before JAX starts its backends
# (train.common.sweep.task_default).
def _f(value: float, help: str) -> Any:
    return struct.field(default_factory=lambda: jnp.float32(value), metadata={"help": help, "default": value})


def _pair(low: float, high: float, help: str) -> Any:
    return struct.field(
        default_factory=lambda: jnp.array([low, high], jnp.float32),
        metadata={"help": help, "default": (low, high)},
    )


def _static(default: Any, help: str) -> Any:
    return struct.field(pytree_node=False, default=default, metadata={"help": help})


@struct.dataclass
class EnvConfig:
    """Everything `BlimpEnv` needs besides the physics. `EnvConfig()` is the main job's environment:
    the paper's setting (preset "paper") with our progress term in the reward (`w_progress`);
    `make_config(reward="paper")` is the paper's exact reward.

    Every field's `help` is the documentation of the trainers' flag of the same name
    (`train.common.sweep.env_flags`)."""

    # --- shape of the problem (static) ---
    preset: str = _static(
        "paper", "paper: 7 actions, thrust [0, 0.5], servo fixed; full: servo and reverse thrust, randomised."
    )
    continuous: bool = _static(
        False, "Continuous actions: a rate in [-1, 1] per channel instead of 7 / 9 discrete actions."
    )
    episode_steps: int = _static(400, "Policy steps per episode (400 x 0.5 s = 200 s).")
    held_window_s: float = _static(
        60.0,
        "'Held': the share of an episode's last this-many seconds spent inside the success radius "
        "(after a crash: outside).",
    )
    ticks_per_step: int = _static(5, "Physics ticks per policy step.")
    dt: float = _static(0.1, "Physics tick in s.")
    integrator: str = _static(
        DEFAULT_INTEGRATOR,
        "The physics tick's integration scheme: rk4, rk2, euler or rk4-held (docs/physics.md, 'Numerics').",
    )
    increment_per_tick: bool = _static(
        True, "Apply the action's command change on every tick (the reference code) or once per step."
    )
    reward_clip: bool = _static(True, "Clip the reward to [-1, 1] (the reference code).")
    reward_from_noisy_obs: bool = _static(
        True, "Compute the reward from the noisy observation (the reference code)."
    )
    auto_reset: bool = _static(True, "Start a fresh episode in the step an episode ends.")
    residual: str = _static(
        "none",
        "none: the agent's increments move the actuator commands (the paper); pid: they move a "
        "correction that is added to the teacher-gain PID's command on every tick (residual RL).",
    )

    # --- reward, paper eq. (5)-(9) ---
    w_success: jax.Array = _f(1.0, "w0, weight of the success reward (paper 1).")
    w_track: jax.Array = _f(0.95, "w1, weight of the tracking reward (paper 0.95).")
    w_act: jax.Array = _f(0.05, "w2, weight of the action penalty (paper 0.05).")
    navigate_z: jax.Array = _f(0.1, "i0, altitude weight of the navigate reward (paper 0.1).")
    navigate_l: jax.Array = _f(0.7, "i1, planar-distance weight of the navigate reward (paper 0.7).")
    navigate_psi: jax.Array = _f(0.2, "i2, bearing weight of the navigate reward (paper 0.2).")
    hover_z: jax.Array = _f(0.3, "j0, altitude weight of the hover reward (paper 0.3).")
    hover_l: jax.Array = _f(0.7, "j1, planar-distance weight of the hover reward (paper 0.7).")
    action_weight: jax.Array = _f(1.0, "k0, weight on ||(m0, m1, m2)|| inside the action penalty (paper 1).")
    w_progress: jax.Array = _f(
        0.5, "Weight of our progress term, approach speed / 4 m/s (not in the paper, which has 0)."
    )
    success_radius_m: jax.Array = _f(10.0, "eps, success radius in m (3-D distance; paper 10).")
    crash_penalty: jax.Array = _f(
        0.0, "Paid once on touching the ground, outside the clip (not in the paper, which has 0)."
    )
    w_altitude_hold: jax.Array = _f(
        0.0,
        "Weight of our altitude-hold term exp(-(true altitude error / scale)^2), outside the clip (paper 0).",
    )
    altitude_hold_scale_m: jax.Array = _f(2.0, "Width in m of the altitude-hold term.")
    altitude_hold_planar_m: jax.Array = _f(
        0.0,
        "The altitude-hold term times exp(-(planar distance / this)^2): paid near the target only "
        "(0: everywhere).",
    )

    w_time_to_go: jax.Array = _f(
        0.0,
        "Weight of our potential shaping, time to go before the step - shaping_gamma x time to go after "
        "(s; the planner's, privileged), outside the clip (paper 0).",
    )
    shaping_gamma: jax.Array = _f(
        0.995, "The discount of the time-to-go shaping: the learner's own (train.qrdqn's --gamma)."
    )

    correction_limit: jax.Array = _f(
        0.25, "With --residual pid: the bound of the correction on every actuator (normalised units)."
    )

    # --- noise: std in scaled units, on every observation and actuator command ---
    obs_noise_std: jax.Array = _f(
        0.05, "Observation noise std (scaled units; docs/environment.md#noise-settings)."
    )
    action_noise_std: jax.Array = _f(
        0.05, "Actuator command noise std (normalised units; docs/environment.md#noise-settings)."
    )

    # --- actions: command change per tick (normalised units) and command ranges ---
    thrust_increment: jax.Array = _f(0.01, "Thrust command change per tick of a THRUST action.")
    fin_increment: jax.Array = _f(0.025, "Fin command change per tick of a NOSE action.")
    servo_increment: jax.Array = _f(0.025, "Servo command change per tick of a SERVO action.")
    thrust_range: jax.Array = _pair(
        0.0, 0.5, "Thrust command range [low high] (paper: no reverse thrust, 50 % cap)."
    )
    servo_range: jax.Array = _pair(
        PAPER_SERVO, PAPER_SERVO, "Servo command range [low high] (paper: fixed, thrust 10 deg down)."
    )

    # --- episodes: spawn at rest at (0, 0, spawn altitude), random heading; all drawn per episode ---
    spawn_altitude_range_m: jax.Array = _pair(
        100.0, 100.0, "Spawn altitude in m drawn per episode (paper: always 100)."
    )
    target_xy_range_m: jax.Array = _pair(-100.0, 100.0, "Target x and y in m drawn per episode.")
    target_altitude_range_m: jax.Array = _pair(5.0, 200.0, "Target altitude in m drawn per episode.")
    on_target_share: jax.Array = _f(
        0.0,
        "Share of the episodes that start on their target (the target at the spawn: the hover task's start); "
        "the trainers evaluate on the task's episodes (0) whatever they train with.",
    )

    # --- domain randomisation, drawn afresh at every reset: [low, high] ---
    buoyancy_range: jax.Array = _pair(1.0, 1.0, "Buoyancy fraction drawn per episode.")
    trim_mass_range_kg: jax.Array = _pair(0.0, 0.0, "Trim mass in kg drawn per episode (+ = nose heavy).")
    temperature_offset_range_k: jax.Array = _pair(0.0, 0.0, "ISA temperature offset in K drawn per episode.")
    wind_speed_range_mps: jax.Array = _pair(
        0.0, 0.0, "Horizontal wind speed in m/s drawn per episode, any direction."
    )
    turbulence_range_mps: jax.Array = _pair(0.0, 0.0, "Gust standard deviation in m/s drawn per episode.")
    motor_constant_range: jax.Array = _pair(
        1.0, 1.0, "Scale on the motors' thrust constants drawn per episode."
    )

    def __post_init__(self) -> None:
        coerce_sequences(self)
        _validate(self)

    @property
    def num_actions(self) -> int:
        """Discrete actions (7 paper, 9 full) or continuous channels (3 paper, 4 full)."""
        if self.continuous:
            return 3 if self.preset == "paper" else 4
        return 7 if self.preset == "paper" else 9


# Ranges a user may set, (low, high) inclusive, for every numeric field.
_RANGES: dict[str, tuple[float, float]] = {
    "w_success": (0.0, 100.0),
    "w_track": (0.0, 100.0),
    "w_act": (0.0, 100.0),
    "navigate_z": (0.0, 100.0),
    "navigate_l": (0.0, 100.0),
    "navigate_psi": (0.0, 100.0),
    "hover_z": (0.0, 100.0),
    "hover_l": (0.0, 100.0),
    "action_weight": (0.0, 100.0),
    "w_progress": (0.0, 100.0),
    "success_radius_m": (0.1, 1000.0),
    "crash_penalty": (0.0, 10000.0),
    "w_altitude_hold": (0.0, 100.0),
    "altitude_hold_scale_m": (0.1, 100.0),
    "altitude_hold_planar_m": (0.0, 1000.0),
    "w_time_to_go": (0.0, 100.0),
    "shaping_gamma": (0.0, 1.0),
    "correction_limit": (0.0, 2.0),
    "obs_noise_std": (0.0, 1.0),
    "action_noise_std": (0.0, 1.0),
    "thrust_increment": (0.0, 1.0),
    "fin_increment": (0.0, 1.0),
    "servo_increment": (0.0, 1.0),
    "thrust_range": (-1.0, 1.0),
    "servo_range": (-1.0, 1.0),
    "spawn_altitude_range_m": (1.0, 5000.0),
    "target_xy_range_m": (-10000.0, 10000.0),
    "target_altitude_range_m": (1.0, 5000.0),
    "on_target_share": (0.0, 1.0),
    "buoyancy_range": (0.0, 2.0),
    "trim_mass_range_kg": (-3.0, 3.0),
    "temperature_offset_range_k": (-60.0, 60.0),
    "wind_speed_range_mps": (0.0, 30.0),
    "turbulence_range_mps": (0.0, 10.0),
    "motor_constant_range": (0.0, 5.0),
}
_PAIRS = [name for name in _RANGES if name.endswith("range") or "_range_" in name]


def _validate(config: EnvConfig) -> None:
    if config.preset not in PRESETS:
        raise ValueError(f"EnvConfig.preset must be one of {PRESETS}, got {config.preset!r}")
    for name, low in (("episode_steps", 1), ("ticks_per_step", 1)):
        if int(getattr(config, name)) < low:
            raise ValueError(f"EnvConfig.{name} must be >= {low}, got {getattr(config, name)}")
    if config.residual not in RESIDUALS:
        raise ValueError(f"EnvConfig.residual must be one of {RESIDUALS}, got {config.residual!r}")
    if config.integrator not in INTEGRATORS:
        raise ValueError(f"EnvConfig.integrator must be one of {INTEGRATORS}, got {config.integrator!r}")
    if not 0.0 < float(config.dt) <= 1.0:
        raise ValueError(f"EnvConfig.dt must be in (0, 1] s, got {config.dt}")
    for name, (low, high) in _RANGES.items():
        check_range("EnvConfig", name, getattr(config, name), low, high)
    for name in _PAIRS:
        value = getattr(config, name)
        pair = np.asarray(value) if is_concrete(value) else None  # numpy: no tracing even inside jit
        if pair is not None and pair.shape[-1:] == (2,) and bool(np.any(pair[..., 0] > pair[..., 1])):
            raise ValueError(f"EnvConfig.{name} must be [low, high] with low <= high, got {pair.tolist()}")


# Where a preset departs from `EnvConfig()`'s fields (plain numbers: the one statement of each preset).
PRESET_FIELDS: dict[str, dict[str, Any]] = {
    "paper": {},
    "full": {
        "thrust_range": (-1.0, 1.0),
        "servo_range": (-1.0, 1.0),
        "buoyancy_range": (0.8, 1.05),
        "trim_mass_range_kg": (-0.3, 0.3),
        "temperature_offset_range_k": (-15.0, 15.0),
        "wind_speed_range_mps": (0.0, 5.0),
        "turbulence_range_mps": (0.0, 0.5),
        "motor_constant_range": (0.9, 1.1),
        # Spawn anywhere between 30 and 130 m, targets 20-150 m: the eval tasks start at 50 and
        # 100 m, where the blimp is lighter or heavier than at any single training altitude.
        "spawn_altitude_range_m": (30.0, 130.0),
        "target_altitude_range_m": (20.0, 150.0),
    },
}
# Where a reward departs from `EnvConfig()`'s: "ours" is EnvConfig()'s and the shipped agents' before
# "task" (the paper's eq. (5)-(9) plus the progress term, which the trainer's reward sweep chose), "paper"
# the paper's exactly. "task", train.qrdqn's default, pays time inside the sphere and the target's altitude
# held near it (within 2 m, weighted by exp(-(planar distance / 10 m)^2)), charges a crash and shapes with
# the time to go: the only one whose returns rank controllers as the task does (eval.score.reward_check).
# Without the altitude term a controller that enters the sphere sooner and holds less outranks one that
# reaches more targets and holds more of the last minute (the discount pays for sooner).
# "altitude" is ours with the altitude error weighed as much as the planar distance (navigate_z, hover_z
# 1), a crash penalty and the success term doubled: the residual recipe's (docs/training.md, "Residual
# actions"). Under "ours" an agent that the teacher does not hold flies to its own altitude and stays there.
REWARDS: dict[str, dict[str, Any]] = {
    "ours": {},
    "paper": {"w_progress": 0.0, "crash_penalty": 0.0, "w_altitude_hold": 0.0, "w_time_to_go": 0.0},
    "altitude": {"navigate_z": 1.0, "hover_z": 1.0, "crash_penalty": 50.0, "w_success": 2.0},
    "task": {
        "w_track": 0.0,
        "w_act": 0.0,
        "w_progress": 0.0,
        "w_success": 1.0,
        "crash_penalty": 50.0,
        "w_time_to_go": 0.1,
        "w_altitude_hold": 0.5,
        "altitude_hold_planar_m": 10.0,
    },
}


def make_config(preset: str = "paper", reward: str = "ours", **overrides: Any) -> EnvConfig:
    """The named preset and reward with fields overridden; an unknown name is a clear ValueError."""
    if preset not in PRESET_FIELDS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {PRESETS}")
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}: choose one of {tuple(REWARDS)}")
    return EnvConfig(preset=preset, **(PRESET_FIELDS[preset] | REWARDS[reward] | overrides))


def paper_config(**overrides: Any) -> EnvConfig:
    """The paper's actuators: 7 actions, thrust in [0, 0.5], servo fixed 10 deg down, noise on, no
    randomisation."""
    return make_config("paper", **overrides)


def full_config(**overrides: Any) -> EnvConfig:
    """Our extension: servo actions and reverse thrust, with the robust randomisation and spawn ranges."""
    return make_config("full", **overrides)
