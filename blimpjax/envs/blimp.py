"""The paper's RL environment as a brax `Env` (docs/environment.md).

One `BlimpEnv` is one blimp: `reset(key)` and `step(state, action)` are pure and unbatched,
so `jax.vmap` gives thousands. A policy step is `ticks_per_step` physics ticks (0.5 s). Episodes
end by truncation at `episode_steps` (bootstrap through it) or by termination on touching the
ground (no bootstrap). With `auto_reset` (default) a finished env starts a new episode in the
same step, with a freshly sampled target and freshly drawn conditions; the observation it
ended on is kept in `info["final_obs"]` for bootstrapping.

The next episode is drawn ahead (`BlimpEnv.step`, "Episodes drawn ahead"): the k-th episode of an
env comes from `fold_in(episode_key, k)` whenever it is drawn, so a step on which no env ended does
no fresh-episode work, and the numbers do not depend on when the draws happen.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.envs.actions import ACTION_NAMES as ACTION_NAMES
from blimpjax.envs.actions import action_table as action_table
from blimpjax.envs.actions import action_toward as action_toward
from blimpjax.envs.actions import command_delta, command_limits, idle_command
from blimpjax.envs.actions import continuous_basis as continuous_basis
from blimpjax.envs.base import Env, State
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.envs.lanes import where, where_computed
from blimpjax.envs.pid import TEACHER_GAINS, PIDController
from blimpjax.envs.reward import REWARD_TERMS as REWARD_TERMS
from blimpjax.envs.reward import reward_terms as reward_terms
from blimpjax.envs.time_to_go import time_to_go_s
from blimpjax.onboard.layout import OBS_SCALE, OBS_SIZE
from blimpjax.physics import dynamics
from blimpjax.physics.dynamics import F0, F2, M0, M2, SERVO, BlimpState
from blimpjax.physics.frames import euler_from_quat, rotation_matrix, wrap_angle
from blimpjax.physics.params import BlimpParams

# What `state.metrics` holds after every step, declared once: the gym wrapper's info, the trainers'
# statistics and the evaluations read these names.
# The flight: 3-D distance to the target, altitude error (+ = above the target), 1.0 on the step that touches
# the ground, and the time to go (`blimpjax.envs.time_to_go`; privileged: the reward's, no agent's).
FLIGHT_METRICS = ("distance_m", "altitude_error_m", "crashed", "time_to_go_s")
# Valid where `done`: the statistics of the episode that just ended (so far, elsewhere).
EPISODE_METRICS = ("episode_return", "episode_reached", "episode_held", "episode_steps")
METRICS = ("reward", *REWARD_TERMS, *FLIGHT_METRICS, *EPISODE_METRICS)


def held_window_steps(config: EnvConfig) -> int:
    """Policy steps of the final `held_window_s` of an episode (at least 1, at most the episode)."""
    step_s = config.ticks_per_step * config.dt
    return int(min(max(round(config.held_window_s / step_s), 1), config.episode_steps))


def observe(blimp: BlimpState, target_ned: jax.Array, correction: jax.Array | None = None) -> jax.Array:
    """The paper's 10-value observation, scaled to [-1, 1] and clipped (noise-free). With a residual
    agent's `correction` (8,) its first five values are that correction's instead of the actuators'
    positions: what the agent's own increments have moved (`EnvConfig.residual`)."""
    act = (blimp.actuators if correction is None else correction)[jnp.array([M0, M2, SERVO, F0, F2])]
    delta_ned = target_ned - blimp.position_ned
    _, _, yaw = euler_from_quat(blimp.quaternion)
    planar = jnp.sqrt(delta_ned[0] ** 2 + delta_ned[1] ** 2 + 1e-12)
    bearing = wrap_angle(jnp.arctan2(delta_ned[1], delta_ned[0]) - yaw)  # + = target to the right
    velocity_ned = rotation_matrix(blimp.quaternion) @ blimp.velocity_body
    speed = jnp.sqrt(jnp.sum(velocity_ned**2) + 1e-12)
    # NED throughout: altitude_difference > 0 means the target is below; vertical_speed > 0 is sinking.
    raw = jnp.concatenate([act, jnp.stack([planar, bearing, delta_ned[2], speed, velocity_ned[2]])])
    return jnp.clip(raw / jnp.asarray(OBS_SCALE, jnp.float32), -1.0, 1.0)


# Approach speed at which the progress term pays 1 per step: about the cruise speed at the paper's thrust cap.
def residual_pid(config: EnvConfig) -> Any:
    """The PID a residual env (`EnvConfig.residual` "pid") adds its agent's correction to: the trainer's
    teacher (`blimpjax.envs.pid.PIDController` with `blimpjax.envs.pid.TEACHER_GAINS`), at the env's
    tick, clipping to its preset's command ranges (`blimpjax.onboard.numpy_pid.NumpyPID` is the same in
    numpy)."""
    # a concrete config, also inside a trace: the PID reads its servo range
    with jax.ensure_compile_time_eval():
        return PIDController(make_config(config.preset, dt=config.dt), TEACHER_GAINS)


@struct.dataclass
class Increment:
    """The env's own action mechanics as a tick controller: the command moves by `delta` on every tick."""

    delta: jax.Array

    def tick(
        self, carry: Any, blimp: BlimpState, target_ned: jax.Array, command: jax.Array
    ) -> tuple[Any, jax.Array]:
        return carry, command + self.delta


@struct.dataclass
class Residual:
    """A residual env's tick controller (`EnvConfig.residual` "pid"): `inner` moves the correction, held
    within +-`limit`, and every tick's command is the PID's plus that correction. Its carry is
    (correction, the PID's state, the inner controller's carry)."""

    inner: Any = struct.field(pytree_node=False)
    pid: Any = struct.field(pytree_node=False)
    limit: jax.Array

    def tick(
        self, carry: Any, blimp: BlimpState, target_ned: jax.Array, command: jax.Array
    ) -> tuple[Any, jax.Array]:
        correction, pid_state, inner_carry = carry
        inner_carry, correction = self.inner.tick(inner_carry, blimp, target_ned, correction)
        correction = jnp.clip(correction, -self.limit, self.limit)
        pid_state, pid_command = self.pid.tick(pid_state, blimp, target_ned, correction)
        return (correction, pid_state, inner_carry), pid_command + correction


class BlimpEnv(Env):
    """The blimp navigation/hover task of the paper, for one blimp (vmap for many).

    `state.pipeline_state` is the `BlimpState`; `state.info` holds the episode's `params`,
    `target_ned`, actuator `command`, `steps`, `truncation`, `final_obs`, episode statistics
    and the `key`; `state.metrics` holds every reward term and a few flight numbers.
    """

    def __init__(
        self,
        config: EnvConfig | None = None,
        base_params: BlimpParams | None = None,
        refill_every_steps: int = 10,
    ):
        """`refill_every_steps`: how often (policy steps since reset) the envs that started their drawn-ahead
        episode draw the one after it, all in one batch; only the speed depends on it, not the numbers."""
        if int(refill_every_steps) < 1:
            raise ValueError(f"refill_every_steps must be at least 1, got {refill_every_steps}")
        self.config = config if config is not None else EnvConfig()
        self.base_params = base_params if base_params is not None else BlimpParams()
        self.refill_every_steps = int(refill_every_steps)
        self.pid = residual_pid(self.config) if self.config.residual == "pid" else None

    # ----- brax Env interface -----
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return self.config.num_actions

    @property
    def backend(self) -> str:
        return "blimpjax"

    def reset(self, rng: jax.Array) -> State:
        key, episode_key = jax.random.split(rng)
        blimp, params, target_ned = self.sample_episode(episode_key)
        return self.start(key, blimp, params, target_ned, episode_key=episode_key)

    def start(
        self,
        key: jax.Array,
        blimp: BlimpState,
        params: BlimpParams,
        target_ned: jax.Array,
        episode_key: jax.Array | None = None,
    ) -> State:
        """The first state of a given episode (a task's spawn, target and conditions); `key` drives its
        noise. With `auto_reset`, the episodes after it come from `episode_key` (default: from `key`)."""
        obs = self.observe(blimp, target_ned)
        zero = jnp.float32(0.0)
        info: dict[str, Any] = {
            **self._episode_info(params, target_ned),
            "truncation": zero,
            "final_obs": obs,
            "key": key,
        }
        if self.config.auto_reset:
            episode_key = jax.random.fold_in(key, 2) if episode_key is None else episode_key
            info |= {
                "episode_key": episode_key,
                "episode_index": jnp.int32(0),
                "clock": jnp.int32(0),
                "next_episode": self._draw(episode_key, jnp.int32(1)),
                "next_ready": jnp.bool_(True),
            }
        metrics = {name: zero for name in METRICS}
        return State(pipeline_state=blimp, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def _episode_info(self, params: BlimpParams, target_ned: jax.Array) -> dict[str, Any]:
        """What an episode's info starts from."""
        zero = jnp.float32(0.0)
        info = {
            "params": params,
            "target_ned": target_ned,
            "command": idle_command(self.config),
            "steps": jnp.int32(0),
            "episode_return": zero,
            "episode_reached": zero,
            "episode_held": zero,
        }
        if self.pid is not None:  # the residual agent's correction and the PID's integrators
            info |= {"correction": jnp.zeros(dynamics.NUM_ACTUATORS, jnp.float32), "pid": self.pid.init(None)}
        return info

    def observe(
        self, blimp: BlimpState, target_ned: jax.Array, correction: jax.Array | None = None
    ) -> jax.Array:
        """`observe` for this env: a residual env observes its correction (zero where none is given: an
        episode's start)."""
        if self.pid is None:
            return observe(blimp, target_ned)
        zero = jnp.zeros(dynamics.NUM_ACTUATORS, jnp.float32)
        return observe(blimp, target_ned, zero if correction is None else correction)

    def step(self, state: State, action: jax.Array) -> State:
        """One policy step of a discrete (or continuous) action: its command change on every tick."""
        cfg = self.config
        delta = command_delta(cfg, action)
        if cfg.increment_per_tick:
            state, _ = self.step_with(state, Increment(delta), ())
            return state
        low, high = command_limits(cfg)  # the paper's text: one increment per policy step
        if self.pid is not None:  # ... on the correction
            low, high, name = -cfg.correction_limit, cfg.correction_limit, "correction"
        else:
            name = "command"
        state = state.replace(info={**state.info, name: jnp.clip(state.info[name] + delta, low, high)})
        state, _ = self.step_with(state, Increment(jnp.zeros_like(delta)), ())
        return state

    def step_with(self, state: State, controller: Any, carry: Any) -> tuple[State, Any]:
        """One policy step whose command comes from `controller.tick(carry, blimp, target_ned, command)
        -> (carry, command)` on every tick (a PID, or an action's increment): the env's own noise,
        physics, observation, reward and episode ends. Returns the new state and the controller's carry."""
        cfg = self.config
        info = state.info
        # (the third key once drew the fresh episodes; split in three, the noise stays as it was)
        key, k_noise, _ = jax.random.split(info["key"], 3)
        params: BlimpParams = info["params"]
        target_ned = info["target_ned"]
        low, high = command_limits(cfg)
        n = cfg.ticks_per_step
        # Every standard-normal draw of the step in one call: 3.5x cheaper than one call per use.
        a, g = n * dynamics.NUM_ACTUATORS, n * 3
        noise = jax.random.normal(k_noise, (a + g + OBS_SIZE,))
        act_noise = cfg.action_noise_std * noise[:a].reshape(n, dynamics.NUM_ACTUATORS)
        gust_noise = noise[a : a + g].reshape(n, 3)

        # Any tick on the ground is a crash, even if lift raises the blimp again by the last.
        residual = self.pid is not None
        if residual:  # the controller moves the correction; `Residual` adds the PID's command on each tick
            controller = Residual(controller, self.pid, cfg.correction_limit)
            carry = (info["correction"], info["pid"], carry)
        if isinstance(controller, Increment):
            # Open loop: every tick's command is known before the first, so the ticks run in one
            # `dynamics.advance` (the batch laid out components first once per step, not per tick).
            def command_tick(command, noise):
                command = jnp.clip(command + controller.delta, low, high)
                return command, jnp.clip(command + noise, low, high)

            command, sent = jax.lax.scan(command_tick, info["command"], act_noise)
            blimp, crashed = dynamics.advance(
                params, state.pipeline_state, sent, cfg.dt, gust_noise=gust_noise, integrator=cfg.integrator
            )
        else:

            def tick(tick_carry, noise):
                blimp, command, touched, carry = tick_carry
                carry, command = controller.tick(carry, blimp, target_ned, command)
                command = jnp.clip(command, low, high)
                sent = jnp.clip(command + noise[0], low, high)
                blimp = dynamics.step(
                    params, blimp, sent, cfg.dt, gust_noise=noise[1], integrator=cfg.integrator
                )
                return (blimp, command, touched | (blimp.position_ned[2] >= 0.0), carry), None

            start = (state.pipeline_state, info["command"], jnp.bool_(False), carry)
            (blimp, command, crashed, carry), _ = jax.lax.scan(tick, start, (act_noise, gust_noise))
        if residual:
            correction, pid_state, carry = carry
            info = {**info, "correction": correction, "pid": pid_state}

        true_obs = self.observe(blimp, target_ned, info.get("correction"))
        noisy_obs = jnp.clip(true_obs + cfg.obs_noise_std * noise[a + g :], -1.0, 1.0)
        distance_m = jnp.sqrt(jnp.sum((target_ned - blimp.position_ned) ** 2))
        previous_m = jnp.sqrt(jnp.sum((target_ned - state.pipeline_state.position_ned) ** 2))
        approach_mps = (previous_m - distance_m) / (n * cfg.dt)
        obs_for_reward = noisy_obs if cfg.reward_from_noisy_obs else true_obs
        altitude_error_m = target_ned[2] - blimp.position_ned[2]  # + = above the target
        planar_m = jnp.sqrt(jnp.sum((target_ned[:2] - blimp.position_ned[:2]) ** 2))
        radius = cfg.success_radius_m
        before_s, _ = time_to_go_s(state.pipeline_state, params, target_ned, radius)
        after_s, _ = time_to_go_s(blimp, params, target_ned, radius)
        terms = reward_terms(
            cfg,
            obs_for_reward,
            distance_m,
            command,
            approach_mps,
            crashed,
            altitude_error_m,
            planar_m,
            (before_s, after_s),
        )
        reward = terms["reward"]

        steps = info["steps"] + 1
        truncated = (steps >= cfg.episode_steps) & ~crashed
        done = crashed | truncated
        episode_return = info["episode_return"] + reward
        reached = jnp.maximum(info["episode_reached"], terms["reward_success"])
        # the episode's last steps, counted even if a crash ends it before
        hold_steps = held_window_steps(cfg)
        # touching the ground inside the radius is not holding
        inside = terms["reward_success"] * (1.0 - crashed)
        held = info["episode_held"] + (steps > cfg.episode_steps - hold_steps) * inside / hold_steps
        flight = (distance_m, altitude_error_m, crashed.astype(jnp.float32), after_s)
        episode = (episode_return, reached, held, steps.astype(jnp.float32))
        metrics = terms | dict(zip(FLIGHT_METRICS + EPISODE_METRICS, flight + episode, strict=True))
        new_info = {
            **info,
            "command": command,
            "steps": steps,
            "truncation": truncated.astype(jnp.float32),
            "final_obs": noisy_obs,
            "episode_return": episode_return,
            "episode_reached": reached,
            "episode_held": held,
            "key": key,
        }
        state = state.replace(
            pipeline_state=blimp,
            obs=noisy_obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=new_info,
        )
        if cfg.auto_reset:
            state = self._reset_where_done(state, done)
        return state, carry

    def retarget(self, state: State, target_ned: jax.Array) -> State:
        """The same state with another target (a task's next waypoint): a fresh noisy observation of it
        where the target changed, drawn from a key of its own so that the step's draws stay as they are."""
        cfg = self.config
        noise = cfg.obs_noise_std * jax.random.normal(jax.random.fold_in(state.info["key"], 1), (OBS_SIZE,))
        obs = jnp.clip(
            self.observe(state.pipeline_state, target_ned, state.info.get("correction")) + noise, -1.0, 1.0
        )
        moved = jnp.any(target_ned != state.info["target_ned"])
        return state.replace(
            obs=jnp.where(moved, obs, state.obs), info={**state.info, "target_ned": target_ned}
        )

    # ----- pieces -----
    def sample_episode(self, key: jax.Array) -> tuple[BlimpState, BlimpParams, jax.Array]:
        """A fresh episode: spawn at rest with random heading, random target (on the spawn for a share
        `on_target_share` of the episodes), random conditions."""
        cfg = self.config
        # Every draw of the episode in one call (one uniform in [0, 1) each, scaled to its range):
        # a fixed range (a zero-width one) leaves every other draw as it was.
        u = iter(jax.random.uniform(key, (12,)))

        def uniform(pair):
            return pair[0] + (pair[1] - pair[0]) * next(u)

        wind_speed = uniform(cfg.wind_speed_range_mps)
        wind_dir = uniform((-jnp.pi, jnp.pi))
        params = self.base_params.replace(
            buoyancy=uniform(cfg.buoyancy_range),
            trim_mass=uniform(cfg.trim_mass_range_kg),
            temperature_offset=uniform(cfg.temperature_offset_range_k),
            wind=jnp.stack(
                [wind_speed * jnp.cos(wind_dir), wind_speed * jnp.sin(wind_dir), jnp.float32(0.0)]
            ),
            turbulence=uniform(cfg.turbulence_range_mps),
            motor_constant=uniform(cfg.motor_constant_range),
        )
        target_xy = jnp.stack([uniform(cfg.target_xy_range_m), uniform(cfg.target_xy_range_m)])
        target_alt = uniform(cfg.target_altitude_range_m)
        target_ned = jnp.concatenate([target_xy, -target_alt[None]])
        yaw = uniform((-jnp.pi, jnp.pi))
        spawn_alt = uniform(cfg.spawn_altitude_range_m)
        spawn_ned = jnp.stack([0.0, 0.0, -spawn_alt])
        # A share of the episodes start on their target, from a draw of their own (the 12 above stay
        # as they were, and at share 0 every episode is the same).
        on_target = jax.random.uniform(jax.random.fold_in(key, 1)) < cfg.on_target_share
        target_ned = jnp.where(on_target, spawn_ned, target_ned)
        blimp = dynamics.rest_state(spawn_ned, yaw).replace(actuators=idle_command(cfg))
        return blimp, params, target_ned

    def _draw(self, episode_key: jax.Array, index: jax.Array) -> dict[str, Any]:
        """Episode `index` (1, 2, ...) of the env whose episodes come from `episode_key`, ready to start."""
        blimp, params, target_ned = self.sample_episode(jax.random.fold_in(episode_key, index))
        return {
            "blimp": blimp,
            "params": params,
            "target_ned": target_ned,
            "obs": self.observe(blimp, target_ned),
        }

    def _reset_where_done(self, state: State, done: jax.Array) -> State:
        """Episodes drawn ahead: where `done`, the env starts the episode waiting in `next_episode`; every
        `refill_every_steps` steps the envs that used theirs draw the next one, in one batch. An env that
        ends twice in between draws its episode in the step (skipped on steps where none does)."""
        info = state.info
        ready = info["next_ready"]
        fresh = where_computed(
            done & ~ready,
            lambda: self._draw(info["episode_key"], info["episode_index"] + 1),
            info["next_episode"],
        )
        started = self._episode_info(fresh["params"], fresh["target_ned"])
        index = info["episode_index"] + done.astype(jnp.int32)
        ready = ready & ~done
        clock = info["clock"] + 1
        due = (clock % self.refill_every_steps == 0) & ~ready
        next_episode = where_computed(
            due, lambda: self._draw(info["episode_key"], index + 1), info["next_episode"]
        )
        info = {
            **info,
            **where(done, started, {name: info[name] for name in started}),
            "episode_index": index,
            "clock": clock,
            "next_episode": next_episode,
            "next_ready": ready | due,
        }
        return state.replace(
            pipeline_state=where(done, fresh["blimp"], state.pipeline_state),
            obs=jnp.where(done, fresh["obs"], state.obs),
            info=info,
        )
