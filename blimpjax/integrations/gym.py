"""Gymnasium interface to the blimp task: `BlimpGymEnv` (one blimp) and `BlimpVectorEnv` (many).

Both run the same physics and task as `blimpjax.envs.blimp.BlimpEnv`, through `jax.jit`ted functions
that are compiled once per configuration and shared by every instance with an equal
`EnvConfig` (`gymnasium.make` builds a fresh env for each call; it does not recompile). The brax
`State` stays on the device; each call copies one packed float32 array back to numpy.

    import gymnasium
    import blimpjax.integrations.gym  # registers the ids below

    env = gymnasium.make("blimpjax/Blimp-paper-v0")           # Discrete(7), the paper's task
    env = gymnasium.make("blimpjax/Blimp-full-v0", w_progress=0.5)  # Discrete(9); EnvConfig overrides
    envs = gymnasium.make_vec("blimpjax/Blimp-paper-v0", num_envs=1024)  # BlimpVectorEnv, one vmapped step

Registered ids: `blimpjax/Blimp-{paper,full}-v0` (discrete) and
`blimpjax/Blimp-{paper,full}-continuous-v0` (rates in [-1, 1]^k). Episodes end by the env
itself: `terminated` when the blimp touches the ground, `truncated` at `EnvConfig.episode_steps`
(400 policy steps, 200 s), so the ids carry no `max_episode_steps` (no `TimeLimit` wrapper).

`BlimpGymEnv` runs `BlimpEnv` with `auto_reset=False` (gymnasium's caller resets).
`BlimpVectorEnv` keeps the env's own auto-reset, which starts the next episode in the same step:
`metadata["autoreset_mode"]` is `AutoresetMode.SAME_STEP`, and the observation an episode ended
on is in `info["final_obs"]` (an object array, `None` where the env did not finish, with the
mask `info["_final_obs"]`), its info in `info["final_info"]` (mask `info["_final_info"]`), as
gymnasium's `SyncVectorEnv` gives them in that mode.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from blimpjax.envs.blimp import METRICS
from blimpjax.envs.config import PRESETS, EnvConfig, make_config
from blimpjax.integrations.packing import PackedLayout

# The scalars every step reports in `info`, in the order they are packed after the observation: every
# metric of `BlimpEnv.step` but the reward, which gymnasium returns on its own (blimpjax.envs.blimp.METRICS).
STEP_INFO = tuple(name for name in METRICS if name != "reward")
# Packed layout of one step: obs (10), reward, truncation, steps, STEP_INFO, position_ned (3), target_ned (3).
_OBS = slice(0, 10)
_REWARD, _TRUNCATION, _STEPS = 10, 11, 12
_INFO0 = 13
_POSITION = slice(_INFO0 + len(STEP_INFO), _INFO0 + len(STEP_INFO) + 3)
_TARGET = slice(_POSITION.stop, _POSITION.stop + 3)
_PACKED = _TARGET.stop
# After a reset, the episode's conditions follow (the full preset draws them afresh at every reset).
CONDITIONS = ("buoyancy", "trim_mass", "temperature_offset", "wind", "turbulence", "motor_constant")
_CONDITION_SIZES = (1, 1, 1, 3, 1, 1)


def _config_key(config: EnvConfig) -> Any:
    """A hashable key equal for equal configs: the tree structure (static fields) and the leaf values."""
    import jax

    leaves, treedef = jax.tree.flatten(config)
    values = []
    for leaf in leaves:
        a = np.asarray(leaf)
        values.append((a.dtype.str, a.shape, a.tobytes()))
    return treedef, tuple(values)


class _Compiled:
    """`BlimpEnv(config)` with jitted unbatched and vmapped reset/step on packed states, with packed host
    outputs."""

    def __init__(self, config: EnvConfig):
        import jax
        import jax.numpy as jnp

        from blimpjax.envs.blimp import BlimpEnv

        self.config = config
        self.env = BlimpEnv(config)
        env = self.env
        layout = self.layout = PackedLayout(jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32)))

        def host(state) -> jax.Array:
            scalars = [state.reward, state.info["truncation"], state.info["steps"].astype(jnp.float32)]
            scalars += [state.metrics[name] for name in STEP_INFO]
            return jnp.concatenate(
                [
                    state.obs,
                    jnp.stack(scalars).astype(jnp.float32),
                    state.pipeline_state.position_ned,
                    state.info["target_ned"],
                ]
            ).astype(jnp.float32)

        def host_reset(state) -> jax.Array:
            params = state.info["params"]
            conditions = [jnp.reshape(getattr(params, name), (-1,)) for name in CONDITIONS]
            return jnp.concatenate([host(state), *conditions]).astype(jnp.float32)

        def reset(key):
            state = env.reset(key)
            return layout.pack(state), host_reset(state)

        def step(packed, action):
            state = env.step(layout.unpack(packed), action)
            return layout.pack(state), host(state)

        def vreset(key, num_envs: int):
            state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
            return layout.pack(state, 1), jax.vmap(host_reset)(state)

        def vstep(packed, action):
            state = jax.vmap(env.step)(layout.unpack(packed), action)
            # The ending step's observation rides along, for the done envs' final_obs.
            out = jnp.concatenate(
                [jax.vmap(host)(state), state.info["final_obs"], state.done[:, None]], axis=1
            )
            return layout.pack(state, 1), out

        self.reset = jax.jit(reset)
        self.step = jax.jit(step, donate_argnums=0)
        self.vreset = jax.jit(vreset, static_argnums=1)
        self.vstep = jax.jit(vstep, donate_argnums=0)
        self.unpack = jax.jit(layout.unpack)


class _Keyed:
    """A config that hashes and compares by its values (`_config_key`), for the compile cache."""

    def __init__(self, config: EnvConfig):
        self.config, self.key = config, _config_key(config)

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Keyed) and self.key == other.key


@functools.lru_cache(maxsize=16)
def _compiled_for(keyed: _Keyed) -> _Compiled:
    return _Compiled(keyed.config)


def _compiled(config: EnvConfig) -> _Compiled:
    """The compiled functions of a config: built once for equal configs (the 16 most recent kept),
    so that a vector env and its sub-envs, or a re-made env, share one compilation."""
    return _compiled_for(_Keyed(config))


def resolve_config(
    preset: str | None = None,
    config: EnvConfig | None = None,
    continuous: bool = False,
    **config_overrides: Any,
) -> EnvConfig:
    """The `EnvConfig` a gym env runs: `config` (or the preset's, default "paper") with the overrides applied.

    A preset that is not one of `blimpjax.envs.config.PRESETS`, or one that contradicts `config.preset`,
    is a ValueError. `continuous=True` switches the config to continuous actions.
    """
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {PRESETS}")
    if config is None:
        cfg = make_config(preset or "paper", **config_overrides)
    else:
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be a blimpjax EnvConfig, got {type(config).__name__}")
        if preset is not None and preset != config.preset:
            raise ValueError(
                f"preset {preset!r} contradicts config.preset {config.preset!r}: give one of them"
            )
        cfg = config.replace(**config_overrides) if config_overrides else config
    if continuous and not cfg.continuous:
        cfg = cfg.replace(continuous=True)
    return cfg


def _single_action_space(config: EnvConfig) -> spaces.Space:
    if config.continuous:
        return spaces.Box(-1.0, 1.0, (config.num_actions,), np.float32)
    return spaces.Discrete(config.num_actions)


def _observation_space() -> spaces.Box:
    from blimpjax.envs.blimp import OBS_SIZE

    return spaces.Box(-1.0, 1.0, (OBS_SIZE,), np.float32)


def _jax_key(rng: np.random.Generator):
    import jax

    return jax.random.PRNGKey(int(rng.integers(0, 2**32, dtype=np.uint64)))


class BlimpGymEnv(gymnasium.Env):
    """One blimp flying the paper's navigation task, as a `gymnasium.Env`.

    Args:
        preset: "paper" (the default: 7 actions, thrust capped at 50 %, no randomisation) or "full"
            (9 actions, the robust randomisation ranges). Must agree with `config.preset` if both are given.
        config: an `EnvConfig` to run instead of the preset's (overrides still apply).
        continuous: rates in [-1, 1]^k (k = 3 paper, 4 full) instead of the discrete actions.
        render_mode: None, "ansi" (a one-line text summary of the step) or "rgb_array" (a 3-D view of
            the blimp, its trail, the target with its success sphere and the wind, drawn by
            `blimpjax.integrations.render.FlightView` with matplotlib's Agg backend: (360, 480, 3) uint8, no
            display needed, so gymnasium's `RecordVideo` records episodes). Drawing happens in `render()`
            only: the step costs the same in every mode. The trail is the positions at the renders so far.
        **config_overrides: `EnvConfig` fields, e.g. `w_progress=0.5, obs_noise_std=0.0`.

    Observation: the paper's 10 values in [-1, 1] (float32). Reward: paper eq. (5)-(9) (+ the
    optional progress term). `terminated`: the blimp touched the ground. `truncated`: the
    episode reached `episode_steps`. `info`: the scalars of `STEP_INFO`, `steps`, `is_success`
    (within the success radius at any step so far) and `target_ned` / `position_ned` (m); the
    reset's info has the distance, the altitude error, the target, and the episode's `conditions`
    (buoyancy, trim_mass kg, temperature_offset K, wind NED m/s, turbulence m/s, motor_constant).
    `self.state` is the brax `State` (on the device), `self.episode_key` the JAX key of the last reset.
    Stepping on after `terminated` or `truncated` continues the same flight (gymnasium leaves it
    undefined): call `reset`.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 2}

    def __init__(
        self,
        preset: str | None = None,
        config: EnvConfig | None = None,
        continuous: bool = False,
        render_mode: str | None = None,
        **config_overrides: Any,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        cfg = resolve_config(preset, config, continuous, **config_overrides)
        self.config: EnvConfig = cfg.replace(auto_reset=False) if cfg.auto_reset else cfg
        self.render_mode = render_mode
        self.observation_space = _observation_space()
        self.action_space = _single_action_space(self.config)
        self._fns = _compiled(self.config)
        self._packed = None
        self.episode_key = None
        self._last: np.ndarray | None = None
        self._view = None  # blimpjax.integrations.render.FlightView, made at the first rgb_array render
        self._trail: list[np.ndarray] = []  # ENU positions at this episode's renders
        self._rendered_step = -1

    @property
    def blimp_env(self):
        """The underlying `blimpjax.envs.blimp.BlimpEnv` (auto_reset off)."""
        return self._fns.env

    @property
    def state(self):
        """The brax `State` of the episode (on the device; None before the first reset). Built on each
        access."""
        return None if self._packed is None else self._fns.unpack(self._packed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode: a key drawn from `self.np_random` (seeded by `seed`) samples target and
        conditions.

        `options` may give `{"key": jax key}` to start from that key instead (the same episode as
        `BlimpEnv.reset(key)`).
        """
        super().reset(seed=seed)
        key = (options or {}).get("key")
        self.episode_key = key if key is not None else _jax_key(self.np_random)
        self._packed, packed = self._fns.reset(self.episode_key)
        out = np.array(packed)
        self._last = out
        self._trail, self._rendered_step = [], -1
        info = {
            "distance_m": _distance(out),
            # + = above the target (NED: the target below)
            "altitude_error_m": float(out[_TARGET][2] - out[_POSITION][2]),
            "target_ned": out[_TARGET].copy(),
            "position_ned": out[_POSITION].copy(),
            "conditions": _conditions(out[_PACKED:]),
        }
        return out[_OBS].copy(), info

    def step(self, action):
        if self._packed is None:
            raise RuntimeError("call reset() before step()")
        if self.config.continuous:
            a = np.asarray(action, np.float32).reshape(self.action_space.shape)
        else:
            a = np.asarray(action)
            if (
                a.shape != ()
                or not np.issubdtype(a.dtype, np.integer)
                or not 0 <= int(a) < self.action_space.n
            ):
                raise ValueError(f"action must be an integer in [0, {self.action_space.n}), got {action!r}")
            a = a.astype(np.int32)
        self._packed, packed = self._fns.step(self._packed, a)
        out = np.array(packed)
        self._last = out
        info = _step_info(out)
        terminated = bool(out[_INFO0 + STEP_INFO.index("crashed")] > 0.0)
        truncated = bool(out[_TRUNCATION] > 0.0)
        return out[_OBS].copy(), float(out[_REWARD]), terminated, truncated, info

    def render(self):
        if self._last is None or self.render_mode is None:
            return None
        if self.render_mode == "rgb_array":
            return self._render_rgb()
        out = self._last
        n, e, d = out[_POSITION]
        tn, te, td = out[_TARGET]
        return (
            f"step {int(out[_STEPS])}: position N {n:.1f} E {e:.1f} alt {-d:.1f} m, "
            f"target N {tn:.1f} E {te:.1f} alt {-td:.1f} m, distance {_distance(out):.1f} m, reward "
            f"{out[_REWARD]:+.3f}"
        )

    def _render_rgb(self) -> np.ndarray:
        from blimpjax.integrations.render import FlightView, body_to_enu, ned_to_enu

        if self._view is None:
            self._view = FlightView(success_radius_m=float(self.config.success_radius_m))
        out = self._last
        step = int(out[_STEPS])
        position = ned_to_enu(out[_POSITION])
        if step != self._rendered_step:
            self._trail.append(position)
            self._rendered_step = step
        state = self.state  # unpacked from the device here, never in step()
        blimp = state.pipeline_state
        wind_ned = np.asarray(state.info["params"].wind) + np.asarray(blimp.gust_ned)
        time_s = step * self.config.ticks_per_step * self.config.dt
        return self._view.draw(
            position,
            body_to_enu(np.asarray(blimp.quaternion)),
            np.asarray(self._trail),
            ned_to_enu(out[_TARGET]),
            ned_to_enu(wind_ned),
            title=f"t {time_s:.1f} s, {_distance(out):.0f} m to go",
        )

    def close(self):
        self._view = None
        super().close()


def _distance(out: np.ndarray) -> float:
    """The 3-D distance to the target of a packed step or reset output, m."""
    return float(np.linalg.norm(out[_TARGET] - out[_POSITION]))


def _conditions(values: np.ndarray) -> dict[str, Any]:
    """The episode's `BlimpParams` conditions from the packed reset output: floats, or arrays for a batch."""
    result: dict[str, Any] = {}
    offset = 0
    for name, size in zip(CONDITIONS, _CONDITION_SIZES, strict=True):
        value = values[..., offset : offset + size]
        if size == 1:
            value = value[..., 0]
            result[name] = float(value) if value.ndim == 0 else value.copy()
        else:
            result[name] = value.copy()
        offset += size
    return result


def _step_info(out: np.ndarray) -> dict[str, Any]:
    info: dict[str, Any] = {name: float(out[_INFO0 + i]) for i, name in enumerate(STEP_INFO)}
    info["steps"] = int(out[_STEPS])
    info["is_success"] = info["episode_reached"] > 0.0
    info["target_ned"] = out[_TARGET].copy()
    info["position_ned"] = out[_POSITION].copy()
    return info


class BlimpVectorEnv(gymnasium.vector.VectorEnv):
    """`num_envs` blimps stepped together by one jitted, vmapped `BlimpEnv.step` (same-step auto-reset).

    Takes the arguments of `BlimpGymEnv` (without render_mode) and `num_envs`. `step` returns
    obs (num_envs, 10) float32, rewards (num_envs,) float32, terminations and truncations
    (num_envs,) bool and an info dict of (num_envs,) arrays: the `STEP_INFO` scalars of the
    step (for an env that finished, those of its ending step), plus, where an env
    finished, `final_obs` / `_final_obs` and `final_info` / `_final_info` (gymnasium's
    SAME_STEP layout). The returned observation of a finished env is its new episode's first.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        preset: str | None = None,
        config: EnvConfig | None = None,
        continuous: bool = False,
        render_mode: str | None = None,
        **config_overrides: Any,
    ):
        if render_mode is not None:
            raise ValueError(f"BlimpVectorEnv does not render, got render_mode={render_mode!r}")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        cfg = resolve_config(preset, config, continuous, **config_overrides)
        self.config: EnvConfig = cfg if cfg.auto_reset else cfg.replace(auto_reset=True)
        self.num_envs = int(num_envs)
        self.single_observation_space = _observation_space()
        self.single_action_space = _single_action_space(self.config)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._fns = _compiled(self.config)
        self._packed = None
        self.reset_key = None

    @property
    def blimp_env(self):
        """The underlying `blimpjax.envs.blimp.BlimpEnv` (auto_reset on)."""
        return self._fns.env

    @property
    def state(self):
        """The batched brax `State` (on the device; None before the first reset). Built on each access."""
        return None if self._packed is None else self._fns.unpack(self._packed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every env; one key drawn from `self.np_random` (seeded by `seed`) is split num_envs ways."""
        super().reset(seed=seed)
        key = (options or {}).get("key")
        self.reset_key = key if key is not None else _jax_key(self.np_random)
        self._packed, packed = self._fns.vreset(self.reset_key, self.num_envs)
        out = np.array(packed)
        delta = out[:, _TARGET] - out[:, _POSITION]
        info = {
            "distance_m": np.sqrt(np.sum(delta**2, axis=1)),
            "altitude_error_m": delta[:, 2].copy(),  # + = above the target
            "target_ned": out[:, _TARGET].copy(),
            "conditions": _conditions(out[:, _PACKED:]),
        }
        return out[:, _OBS].copy(), info

    def step(self, actions):
        if self._packed is None:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        if self.config.continuous:
            a = np.asarray(actions, np.float32).reshape(self.action_space.shape)
        else:
            a = np.asarray(actions).reshape(n)
            k = self.single_action_space.n
            if not np.issubdtype(a.dtype, np.integer) or np.any((a < 0) | (a >= k)):
                raise ValueError(f"actions must be {n} integers in [0, {k}), got {actions!r}")
            a = a.astype(np.int32)
        self._packed, packed = self._fns.vstep(self._packed, a)
        out = np.array(packed)
        done = out[:, -1] > 0.0
        truncations = out[:, _TRUNCATION] > 0.0
        terminations = out[:, _INFO0 + STEP_INFO.index("crashed")] > 0.0
        info: dict[str, Any] = {name: out[:, _INFO0 + i].copy() for i, name in enumerate(STEP_INFO)}
        if done.any():
            final_obs = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = out[i, _PACKED : _PACKED + 10].copy()
            final_info: dict[str, Any] = {name: np.where(done, value, 0) for name, value in info.items()}
            final_info["is_success"] = done & (final_info["episode_reached"] > 0.0)
            final_info["_is_success"] = done.copy()
            for name in info:
                final_info["_" + name] = done.copy()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = final_info
            info["_final_info"] = done.copy()
        return out[:, _OBS].copy(), out[:, _REWARD].copy(), terminations, truncations, info


def _register() -> None:
    for preset in PRESETS:
        for continuous in (False, True):
            env_id = f"blimpjax/Blimp-{preset}{'-continuous' if continuous else ''}-v0"
            if env_id in gymnasium.registry:
                continue
            gymnasium.register(
                id=env_id,
                entry_point="blimpjax.integrations.gym:BlimpGymEnv",
                vector_entry_point="blimpjax.integrations.gym:BlimpVectorEnv",
                kwargs={"preset": preset, "continuous": continuous},
            )


ENV_IDS = tuple(f"blimpjax/Blimp-{p}{c}-v0" for p in PRESETS for c in ("", "-continuous"))
_register()
