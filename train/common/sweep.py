"""The environment and reward flags of the trainers, generated from `EnvConfig`, and the sweep grid.

Every numeric `EnvConfig` field is the flag of the same name (`w_progress` -> `--w-progress`),
with the field's own help and its default read from `EnvConfig` itself, never a copy: a flag
whose value depends on `--preset` or `--reward` defaults to "the preset's" and its help says what
that is. Renamed flags keep their old spelling as an alias (`ALIASES`). With `sweep=True`
(train.qrdqn) every scalar field takes several values and the run trains every combination:

    python -m train.qrdqn --navigate-z 1 2 --hover-z 1 3      # four agents, one compiled program
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from blimpjax.envs.config import PRESET_FIELDS, PRESETS, RESIDUALS, REWARDS, EnvConfig, make_config
from blimpjax.physics.dynamics import INTEGRATORS
from train.common.launch import UsageError

# Not flags: set by the trainer (continuous actions for PPO, auto-reset in training) or by --preset.
NOT_FLAGS = ("preset", "continuous", "auto_reset")
# Earlier spellings, still accepted on the command line and in a saved config.json.
ALIASES = {
    "success_radius_m": "eps",
    "obs_noise_std": "obs_noise",
    "action_noise_std": "action_noise",
    "trim_mass_range_kg": "trim_mass_range",
    "temperature_offset_range_k": "temperature_offset_range",
    "wind_speed_range_mps": "wind_speed_range",
    "turbulence_range_mps": "turbulence_range",
    "spawn_altitude_range_m": "spawn_altitude_range",
    "target_altitude_range_m": "target_altitude_range",
}
# train.qrdqn trains with less observation noise than the task's 0.05 and is evaluated under the
# task's (docs/training.md, "Observation noise in training").
QRDQN_TRAINING_DEFAULTS = {"obs_noise_std": 0.02}


def _fields() -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(EnvConfig) if f.name not in NOT_FLAGS]


# The static string fields' values: their flags are choices, listed in --help.
CHOICES = {"integrator": INTEGRATORS, "residual": RESIDUALS}


def _is_static(field: dataclasses.Field) -> bool:
    return not field.metadata.get("pytree_node", True)


def _value(config: EnvConfig, name: str) -> Any:
    value = getattr(config, name)
    return value if isinstance(value, bool | int | float | str) else _float32(value)


def _float32(value: Any) -> Any:
    """A number or a pair as the env holds it, float32, written as its shortest decimal (0.95)."""
    array = np.asarray(value, np.float32)
    return float(str(array)) if array.ndim == 0 else tuple(float(str(x)) for x in array)


def declared_default(name: str, preset: str = "paper", reward: str = "ours") -> Any:
    """A field's value in `make_config(preset, reward)`, as `_value` writes it, read from the
    declarations (the field's default, the preset's and the reward's values) without building an
    EnvConfig: the flags are made at import, and a module import must not start JAX's backends, or
    `--devices N` could no longer make N host devices (tests/envs/test_config.py checks them equal)."""
    overrides = {"preset": preset} | PRESET_FIELDS[preset] | REWARDS[reward]
    field = EnvConfig.__dataclass_fields__[name]
    raw = overrides.get(name, field.metadata.get("default", field.default))
    return raw if _is_static(field) or isinstance(raw, bool | str) else _float32(raw)


def task_default(name: str) -> Any:
    """EnvConfig's own value of a field: the task's, what the evaluations fly."""
    return declared_default(name)


def _flag_text(value: Any) -> str:
    return " ".join(f"{x:g}" for x in value) if isinstance(value, tuple) else f"{value:g}"


def varying_defaults(name: str) -> dict[str, Any] | None:
    """The field's value under each preset and reward where they differ (else None: one default)."""
    presets = {f"--preset {p}": declared_default(name, p) for p in PRESETS}
    rewards = {f"--reward {r}": declared_default(name, reward=r) for r in REWARDS}
    values = {k: v for axis in (presets, rewards) if len(set(axis.values())) > 1 for k, v in axis.items()}
    return values or None


def env_flags(sweep: bool, trainer_defaults: dict[str, float] | None = None, reward: str = "task") -> type:
    """A dataclass of the env flags for tyro: preset, reward and one field per numeric EnvConfig field.

    `trainer_defaults` gives a scalar field a training default of the trainer's own in place of
    EnvConfig's (which stays the task's, what the evaluations fly); its help names both. `reward` is the
    trainer's default `--reward`."""
    trainer_defaults = trainer_defaults or {}
    paper_reward = ", ".join(f"{k} {v:g}" for k, v in REWARDS["paper"].items())
    altitude_reward = ", ".join(f"{k} {v:g}" for k, v in REWARDS["altitude"].items())
    preset_help = tyro.conf.arg(help=EnvConfig.__dataclass_fields__["preset"].metadata["help"])
    task_reward = ", ".join(f"{k} {v:g}" for k, v in REWARDS["task"].items())
    reward_help = tyro.conf.arg(
        help=f"ours: the paper's eq. (5)-(9) plus our progress term; paper: the paper's reward "
        f"exactly ({paper_reward}); altitude: ours with {altitude_reward} (the residual recipe's); "
        f"task: time inside the sphere, the target's altitude held near it, a crash penalty and the "
        f"time-to-go shaping ({task_reward}; "
        "--shaping-gamma must be the learner's discount), the one whose order is the task's "
        "(python -m eval.score.reward_check)."
    )
    specs: list[tuple[str, Any, dataclasses.Field]] = [
        ("preset", Annotated[Literal["paper", "full"], preset_help], dataclasses.field(default="paper")),
        ("reward", Annotated[Literal[tuple(REWARDS)], reward_help], dataclasses.field(default=reward)),
    ]
    for field in _fields():
        name, help_text = field.name, field.metadata.get("help", "")
        aliases = (f"--{ALIASES[name].replace('_', '-')}",) if name in ALIASES else None
        value = declared_default(name)
        depends = varying_defaults(name)
        hint = None
        if _is_static(field):
            kind: Any = Literal[CHOICES[name]] if name in CHOICES else type(value)
        elif isinstance(value, tuple):
            kind = tuple[float, float]
        else:
            kind = tuple[float, ...] if sweep else float
            value = (value,) if sweep else value
        if depends is not None:  # the preset's or the reward's: None until resolved by make_config
            kind = kind | None
            value = None
            hint = "(default: " + "; ".join(f"{k} {_flag_text(v)}" for k, v in depends.items()) + ")"
        if name in trainer_defaults:
            task = declared_default(name)
            help_text += (
                f" Training default {trainer_defaults[name]:g};"
                f" the task's (EnvConfig, the evaluations'): {task:g}."
            )
            value = (trainer_defaults[name],) if sweep else trainer_defaults[name]
        if sweep and not _is_static(field) and not isinstance(declared_default(name), tuple):
            help_text += " Several values: a sweep."
        metavar = None
        if depends is not None:
            metavar = (
                "LOW HIGH"
                if isinstance(declared_default(name), tuple)
                else ("FLOAT [FLOAT ...]" if sweep else "FLOAT")
            )
        arg = tyro.conf.arg(help=help_text, aliases=aliases, help_behavior_hint=hint, metavar=metavar)
        specs.append((name, Annotated[kind, arg], dataclasses.field(default=value)))

    cls = dataclasses.make_dataclass("EnvFlags" if sweep else "EnvFlag", specs)
    cls.__doc__ = "Environment and reward (defaults from blimpjax.envs.config.EnvConfig)."
    return cls


def flag_name(field: str) -> str:
    return f"--{field.replace('_', '-')}"


def scalar_fields() -> list[str]:
    """The fields a sweep can vary: every scalar pytree field of EnvConfig."""
    return [f.name for f in _fields() if not _is_static(f) and np.ndim(declared_default(f.name)) == 0]


def sweep_grid(flags: Any) -> list[dict[str, float]]:
    """Every combination of the swept values, in a fixed order (the first field varies slowest);
    only the fields given on the command line (or with a fixed default) appear in a point."""
    given = {}
    for name in scalar_fields():
        value = getattr(flags, name)
        if value is not None:
            given[name] = tuple(value) if isinstance(value, tuple | list) else (value,)
            if not given[name]:
                raise UsageError(f"{flag_name(name)} needs at least one value")
    return [dict(zip(given, values, strict=True)) for values in itertools.product(*given.values())]


def env_config(flags: Any, point: dict[str, float] | None = None, **fixed: Any) -> EnvConfig:
    """The EnvConfig of one grid point (`fixed`: fields the trainer sets, e.g. continuous=True);
    an out-of-range value is a UsageError naming the flag."""
    overrides: dict[str, Any] = {}
    for field in _fields():
        if field.name in scalar_fields():
            continue
        value = getattr(flags, field.name)
        if value is not None:
            overrides[field.name] = value
    if point is None:
        point = {}
        for name in scalar_fields():
            value = getattr(flags, name)
            if value is not None:
                point[name] = value[0] if isinstance(value, tuple | list) else value
    try:
        return make_config(flags.preset, reward=flags.reward, **overrides, **point, **fixed)
    except ValueError as error:
        message = str(error)
        for field in _fields():
            message = message.replace(f"EnvConfig.{field.name}", flag_name(field.name))
        raise UsageError(message) from error


def env_configs(flags: Any, **fixed: Any) -> list[EnvConfig]:
    """One EnvConfig per grid point."""
    return [env_config(flags, point, **fixed) for point in sweep_grid(flags)]


def point_values(config: EnvConfig) -> dict[str, float]:
    """Every sweepable field's value in a config, and its integrator: what results.json, the tables and a
    policy file's "reward_config" record."""
    return {name: _value(config, name) for name in scalar_fields()} | {"integrator": config.integrator}


def varying(points: list[dict[str, float]]) -> list[str]:
    """The fields whose value differs between the points of a grid."""
    return [name for name in scalar_fields() if len({p.get(name) for p in points}) > 1]


def labels(points: list[dict[str, float]]) -> list[str]:
    """Per grid point, the values of the fields that vary ("navigate_z 1, hover_z 3, ")."""
    names = varying(points)
    return ["".join(f"{n} {p[n]:g}, " for n in names) for p in points]


def from_saved(saved: dict[str, Any], cls: type) -> dict[str, Any]:
    """The env flags' values in a saved config.json (old spellings included), as `cls` takes them."""
    values: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in saved.items():
        name = next((new for new, old in ALIASES.items() if old == key), key)
        if name not in names:
            continue
        values[name] = tuple(value) if isinstance(value, list) else value
    return values


def check_shaping_gamma(configs: list[EnvConfig], gamma: float, flag: str) -> None:
    """The time-to-go shaping leaves the optimal policy unchanged only at the learner's own discount."""
    for config in configs:
        if float(config.w_time_to_go) > 0 and abs(float(config.shaping_gamma) - gamma) > 1e-6:
            raise UsageError(
                f"--shaping-gamma {float(config.shaping_gamma):g} must equal {flag} {gamma:g} where "
                f"--w-time-to-go > 0 (potential shaping is policy-invariant at the learner's discount)"
            )
