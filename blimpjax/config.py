"""Environment configuration and its presets (tasks-and-training.md).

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

from blimpjax.validation import check_range, coerce_sequences, is_concrete

PRESETS = ("paper", "full")
# The paper's env pins the servo at one end of its range (AutonomousBlimpDRL v1.0 action.py:
# cur_act[5] = -1, PWM 1000); the reference's mapping (airship_simulation gcs_blimp.py:
# stick_angle = 100 deg * -pwm_channel) turns the stick 100 deg from straight up, i.e. the thrust
# points 10 deg below the body x axis. Our servo is mu = s * 90 deg, + = up.
PAPER_SERVO = -10.0 / 90.0


def _f(value: float) -> Any:
    return struct.field(default_factory=lambda: jnp.float32(value))


def _pair(low: float, high: float) -> Any:
    return struct.field(default_factory=lambda: jnp.array([low, high], jnp.float32))


@struct.dataclass
class EnvConfig:
    """Everything `BlimpEnv` needs besides the physics. Defaults are the paper's setting."""

    # --- shape of the problem (static) ---
    preset: str = struct.field(pytree_node=False, default="paper")  # "paper" or "full"
    continuous: bool = struct.field(pytree_node=False, default=False)  # rates in [-1, 1]^k
    episode_steps: int = struct.field(pytree_node=False, default=400)  # 200 s of policy steps
    ticks_per_step: int = struct.field(pytree_node=False, default=5)  # 0.5 s policy step
    dt: float = struct.field(pytree_node=False, default=0.1)  # physics tick, s
    increment_per_tick: bool = struct.field(pytree_node=False, default=True)  # ref code: on all 5 ticks
    reward_clip: bool = struct.field(pytree_node=False, default=True)  # ref code clips r to [-1, 1]
    reward_from_noisy_obs: bool = struct.field(pytree_node=False, default=True)  # as the ref code
    auto_reset: bool = struct.field(pytree_node=False, default=True)

    # --- reward, paper eq. (5)-(9) ---
    w_success: jax.Array = _f(1.0)  # w0
    w_track: jax.Array = _f(0.95)  # w1
    w_act: jax.Array = _f(0.05)  # w2
    navigate_weights: jax.Array = struct.field(default_factory=lambda: jnp.array([0.1, 0.7, 0.2]))  # i0..i2: z, l, psi
    hover_weights: jax.Array = struct.field(default_factory=lambda: jnp.array([0.3, 0.7]))  # j0, j1: z, l
    action_weight: jax.Array = _f(1.0)  # k0 on ||(m0, m1, m2)||
    # Not in the paper: w_progress * (approach speed / 4 m/s), a shaping term (0 = the paper's reward).
    w_progress: jax.Array = _f(0.0)
    success_radius_m: jax.Array = _f(10.0)  # eps, 3-D distance
    # Not in the paper: paid once, outside the clip, on touching the ground (0 = the paper's reward).
    crash_penalty: jax.Array = _f(0.0)

    # --- noise: std in scaled units, on every observation and actuator command ---
    obs_noise_std: jax.Array = _f(0.05)
    action_noise_std: jax.Array = _f(0.05)

    # --- actions: command change per tick (normalised units) and command ranges ---
    thrust_increment: jax.Array = _f(0.01)
    fin_increment: jax.Array = _f(0.025)
    servo_increment: jax.Array = _f(0.025)
    thrust_range: jax.Array = _pair(0.0, 0.5)  # paper: no reverse thrust, 50 % cap
    servo_range: jax.Array = _pair(PAPER_SERVO, PAPER_SERVO)  # paper: fixed, thrust 10 deg below the x axis

    # --- episodes: spawn at rest at (0, 0, spawn altitude), random heading; all drawn per episode ---
    spawn_altitude_range_m: jax.Array = _pair(100.0, 100.0)  # paper: always 100 m
    target_xy_range_m: jax.Array = _pair(-100.0, 100.0)
    target_altitude_range_m: jax.Array = _pair(5.0, 200.0)

    # --- domain randomisation, drawn afresh at every reset: [low, high] ---
    buoyancy_range: jax.Array = _pair(1.0, 1.0)
    trim_mass_range_kg: jax.Array = _pair(0.0, 0.0)
    temperature_offset_range_k: jax.Array = _pair(0.0, 0.0)
    wind_speed_range_mps: jax.Array = _pair(0.0, 0.0)  # horizontal, any direction
    turbulence_range_mps: jax.Array = _pair(0.0, 0.0)
    motor_constant_range: jax.Array = _pair(1.0, 1.0)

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
    "navigate_weights": (0.0, 100.0),
    "hover_weights": (0.0, 100.0),
    "action_weight": (0.0, 100.0),
    "w_progress": (0.0, 100.0),
    "success_radius_m": (0.1, 1000.0),
    "crash_penalty": (0.0, 10000.0),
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
    if not 0.0 < float(config.dt) <= 1.0:
        raise ValueError(f"EnvConfig.dt must be in (0, 1] s, got {config.dt}")
    for name, (low, high) in _RANGES.items():
        check_range("EnvConfig", name, getattr(config, name), low, high)
    for name in _PAIRS:
        value = getattr(config, name)
        pair = np.asarray(value) if is_concrete(value) else None  # numpy: no tracing even inside jit
        if pair is not None and pair.shape[-1:] == (2,) and bool(np.any(pair[..., 0] > pair[..., 1])):
            raise ValueError(f"EnvConfig.{name} must be [low, high] with low <= high, got {pair.tolist()}")


def paper_config(**overrides: Any) -> EnvConfig:
    """The paper's setting: 7 actions, thrust in [0, 0.5], servo fixed 10 deg down, noise on, no randomisation."""
    return EnvConfig(preset="paper", **overrides)


def full_config(**overrides: Any) -> EnvConfig:
    """Our extension: servo actions and reverse thrust, with the robust randomisation and spawn ranges."""
    defaults: dict[str, Any] = dict(
        thrust_range=jnp.array([-1.0, 1.0]),
        servo_range=jnp.array([-1.0, 1.0]),
        buoyancy_range=jnp.array([0.8, 1.05]),
        trim_mass_range_kg=jnp.array([-0.3, 0.3]),
        temperature_offset_range_k=jnp.array([-15.0, 15.0]),
        wind_speed_range_mps=jnp.array([0.0, 5.0]),
        turbulence_range_mps=jnp.array([0.0, 0.5]),
        motor_constant_range=jnp.array([0.9, 1.1]),
        # Spawn anywhere between 30 and 130 m, targets 20-150 m: the eval tasks start at 50 and
        # 100 m, where the blimp is lighter or heavier than at any single training altitude.
        spawn_altitude_range_m=jnp.array([30.0, 130.0]),
        target_altitude_range_m=jnp.array([20.0, 150.0]),
    )
    defaults.update(overrides)
    return EnvConfig(preset="full", **defaults)


def make_config(preset: str = "paper", **overrides: Any) -> EnvConfig:
    """The named preset with fields overridden; an unknown name is a clear ValueError."""
    builders = {"paper": paper_config, "full": full_config}
    if preset not in builders:
        raise ValueError(f"unknown preset {preset!r}: choose one of {PRESETS}")
    return builders[preset](**overrides)
