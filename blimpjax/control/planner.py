"""A privileged sampling planner on the batched simulator: what the blimp can reach at all.

    planner = Planner(make_config("paper"), samples=128, horizon=40, every=2)
    final, samples = jax.vmap(lambda s: rollout(env, planner, s, steps))(states)

`Planner` is a controller of the rollout's protocol (`blimpjax.envs.rollout`), so every evaluation
flies it like the PID or a policy file. Every `every` policy steps it searches `samples`
sequences of `horizon` of the preset's discrete actions (the agent's own 7, or 9 on the full
preset) through `BlimpEnv`'s own step, and flies the first action of the cheapest one:

- **Privileged.** It plans from the true state, the actuators' lagged positions, the command and
  the episode's `BlimpParams` (buoyancy, trim mass, wind, motor constant, temperature), which no
  agent sees. It plans **without noise** (no observation, actuator or gust noise: the plan's
  config has zero noise, its params zero turbulence) and flies under the task's noise, like every
  other controller. Its numbers are a ceiling for controllers that fly the same actions, not a
  controller one could put on the blimp.
- **The samples.** Sample 0 is the previous plan shifted by the steps flown since (the warm start),
  sample 1 the teacher's own next `horizon` actions (`blimpjax.control.teacher`: the PID with the trainer's
  teacher gains, simulated closed loop through the same noise-free step from its own integrator
  state, which the planner keeps up to date on the true state every step). The others copy one of
  the two (half each) and replace blocks of `block_steps` steps by a random action held over the
  block, each block with a probability spread evenly over the samples from 1/blocks to 1/2, so
  some samples are near the two and some far. The cheapest sample wins (random shooting: CEM with
  one elite and one iteration, not MPPI's weighted mean, which has no meaning for discrete
  actions). Since the teacher's plan is always a sample, the chosen plan never costs more than the
  teacher's in the planner's own model.
- **The cost** is in seconds: the integral over the horizon of a time to go, plus the same
  integral past the horizon if the time to go then fell at 1 s per second (`ttg^2 / 2`). The time
  to go is the slower of the planar distance at `cruise_mps` and the altitude error at
  `descent_mps` (above the target) or `climb_mps` (below), scaled by the share of the 3-D
  distance that lies outside the success radius: 0 inside the sphere. Where the altitude must
  change against the blimp's own drift (a light blimp above the target, a heavy one below it:
  privileged, from the episode's buoyancy and trim mass) it adds `spin_up_s` times the share of
  cruise speed the blimp has yet to gain, since the paper preset climbs or descends against its
  drift only at speed (without it the planner hangs slow above targets near its own altitude).
  Inside the sphere a term up to `centre_s` pulls toward its centre (it is `centre_s` outside).
  A step on the ground costs `crash_cost_s`, and so does every step after it. With `tail_steps`
  > 0 the teacher flies that many steps after each sequence before the tail is taken (a rollout
  of the base policy as the cost to go).

A batch of planners gives each blimp what it would get alone: its samples are drawn from its own
episode's key, and the search runs on steps counted from its episode's start.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.control.controllers import IncrementController, IncrementState, PIDController, PIDState
from blimpjax.control.teacher import TEACHER_GAINS, teacher_action
from blimpjax.envs.blimp import BlimpEnv, State
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.lanes import where_computed
from blimpjax.envs.time_to_go import Speeds, time_to_go_s
from blimpjax.physics.dynamics import BlimpState

# The key stream of the planner's samples, folded into the env's per-step key (whose own splits the
# env uses for its noise).
_SAMPLE_STREAM = 0x504C414E


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """The planner's budget and cost (validated by `check`; the CLIs' --planner-* flags)."""

    samples: int = 64  # K sequences per search (at least 2: the warm start and the teacher)
    horizon: int = 40  # H policy steps (0.5 s each) per sequence
    every: int = 2  # search every this many policy steps; in between, fly the plan
    tail_steps: int = 0  # after each sequence the teacher flies this many steps before the tail
    block_steps: int = 5  # a random change holds one action for this many steps
    cruise_mps: float = Speeds.cruise_mps  # the time to go's rates (blimpjax.envs.time_to_go.Speeds)
    descent_mps: float = Speeds.descent_mps
    climb_mps: float = Speeds.climb_mps
    spin_up_s: float = Speeds.spin_up_s
    centre_s: float = 1.0  # the pull toward the centre of the success sphere, s per s
    crash_cost_s: float = 1000.0  # per step on or after touching the ground

    def check(self) -> None:
        """A ValueError naming the first bad value."""
        limits = {
            "samples": (2, 65536),
            "horizon": (1, 2000),
            "every": (1, 2000),
            "tail_steps": (0, 2000),
            "block_steps": (1, 2000),
        }
        for name, (low, high) in limits.items():
            value = getattr(self, name)
            if not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"planner {name} must be an integer in [{low}, {high}], got {value!r}")
        if self.every > self.horizon:
            raise ValueError(f"planner every ({self.every}) must not exceed planner horizon ({self.horizon})")
        for name in ("cruise_mps", "descent_mps", "climb_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"planner {name} must be > 0, got {getattr(self, name)}")
        for name in ("spin_up_s", "centre_s", "crash_cost_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"planner {name} must be >= 0, got {getattr(self, name)}")


@struct.dataclass
class PlanState:
    """The planner's carry between decisions (inside `IncrementState.decider`)."""

    plan: jax.Array  # (H,) int32: the actions from the next decision on
    teacher: PIDState  # the teacher's integrators, kept on the true state
    steps: jax.Array  # int32: decisions made this episode
    cost_s: jax.Array  # the cost of the plan in force when it was chosen
    teacher_cost_s: jax.Array  # the teacher's plan's cost at that search
    action: jax.Array  # int32: the action of the last decision (a demonstration's label)


def _planning_config(config: EnvConfig) -> EnvConfig:
    return config.replace(auto_reset=False, obs_noise_std=0.0, action_noise_std=0.0)


class Planner(IncrementController):
    """A privileged, noise-free sampling planner flying the preset's discrete actions (module docstring)."""

    privileged = True

    def __init__(self, config: EnvConfig, settings: PlannerSettings | None = None, name: str | None = None):
        settings = settings if settings is not None else PlannerSettings()
        settings.check()
        if config.continuous:
            raise ValueError(
                "the planner flies the preset's discrete actions: give a config with continuous=False"
            )
        self.config = config
        self.settings = settings
        self.name = name or ("planner" if config.preset == "paper" else f"planner-{config.preset}")
        self.env = BlimpEnv(_planning_config(config))
        # the teacher flies the preset's own actuators: the servo vectors where the preset moves it
        self.teacher = PIDController(config, TEACHER_GAINS)

    # ----- the controller protocol -----
    def init_decider(self, blimp: BlimpState) -> PlanState:
        zero = jnp.float32(0.0)
        return PlanState(
            plan=jnp.zeros(self.settings.horizon, jnp.int32),
            teacher=self.teacher.init(blimp),
            steps=jnp.int32(0),
            cost_s=zero,
            teacher_cost_s=zero,
            action=jnp.int32(0),
        )

    def choose(self, decider: Any, obs: jax.Array, blimp: BlimpState, target_ned: jax.Array):
        raise TypeError("the planner reads the env's whole state: fly it with blimpjax.envs.rollout.rollout")

    def decide_state(self, carry: IncrementState, state: State) -> IncrementState:
        """The next action from the env's whole state (the rollout calls this in place of `decide`)."""
        ps: PlanState = carry.decider
        searched = where_computed(
            ps.steps % self.settings.every == 0,
            lambda: self.search(state, ps.plan, ps.teacher),
            (ps.plan, ps.cost_s, ps.teacher_cost_s),
        )
        plan, cost_s, teacher_cost_s = searched
        # the teacher's integrators follow the true flight, as if it flew
        _, teacher = teacher_action(self.teacher, ps.teacher, state.pipeline_state, state.info["target_ned"])
        action = plan[0]
        decider = PlanState(
            plan=jnp.concatenate([plan[1:], plan[-1:]]),
            teacher=teacher,
            steps=ps.steps + 1,
            cost_s=cost_s,
            teacher_cost_s=teacher_cost_s,
            action=action.astype(jnp.int32),
        )
        return self.start_action(action, decider)

    # ----- the search -----
    def planning_state(self, state: State) -> State:
        """The state the planner searches from: the flight's, with no turbulence (its config has no noise)."""
        params = state.info["params"]
        return state.replace(
            info={**state.info, "params": params.replace(turbulence=jnp.zeros_like(params.turbulence))}
        )

    def predict(self, state: State, actions: jax.Array) -> State:
        """The planning env's states after each of `actions` (H,) from `state` (stacked over H)."""

        def body(s, a):
            s = self.env.step(s, a)
            return s, s

        return jax.lax.scan(body, self.planning_state(state), actions)[1]

    def teacher_plan(self, state: State, teacher: PIDState) -> jax.Array:
        """The teacher's next `horizon` actions, flown closed loop through the noise-free step."""

        def body(carry, _):
            s, pid = carry
            action, pid = teacher_action(self.teacher, pid, s.pipeline_state, s.info["target_ned"])
            return (self.env.step(s, action), pid), action

        _, actions = jax.lax.scan(
            body, (self.planning_state(state), teacher), None, length=self.settings.horizon
        )
        return actions

    def time_to_go_s(self, state: State) -> tuple[jax.Array, jax.Array]:
        """(the time to go in s, the share of the success radius from the centre) of a planned state
        (`blimpjax.envs.time_to_go`, at the settings' speeds)."""
        st = self.settings
        speeds = Speeds(st.cruise_mps, st.descent_mps, st.climb_mps, st.spin_up_s)
        return time_to_go_s(
            state.pipeline_state,
            state.info["params"],
            state.info["target_ned"],
            self.config.success_radius_m,
            speeds,
        )

    def cost_s(self, state: State, actions: jax.Array, teacher: PIDState) -> jax.Array:
        """The cost in seconds of flying `actions` (H,) from `state` in the planning model, then the teacher
        for `tail_steps` from where they end (its integrators `teacher`), then the time to go's tail."""
        st = self.settings
        step_s = self.config.ticks_per_step * self.config.dt

        def paid(s, crashed, total):
            crashed = crashed | (s.metrics["crashed"] > 0)
            ttg, centre = self.time_to_go_s(s)
            cost = ttg + st.centre_s * centre
            return crashed, total + step_s * jnp.where(crashed, st.crash_cost_s, cost)

        def planned(carry, a):
            s, crashed, total = carry
            s = self.env.step(s, a)
            return (s, *paid(s, crashed, total)), None

        def taught(carry, _):
            s, crashed, total, pid = carry
            a, pid = teacher_action(self.teacher, pid, s.pipeline_state, s.info["target_ned"])
            s = self.env.step(s, a)
            return (s, *paid(s, crashed, total), pid), None

        start = (self.planning_state(state), jnp.bool_(False), jnp.float32(0.0))
        end, _ = jax.lax.scan(planned, start, actions)
        (last, crashed, total, _), _ = jax.lax.scan(taught, (*end, teacher), None, length=st.tail_steps)
        ttg, _ = self.time_to_go_s(last)
        # past the end: the time to go falling at 1 s per s, the centre term at its most meanwhile
        tail = 0.5 * ttg**2 + st.centre_s * ttg
        return total + jnp.where(crashed, st.crash_cost_s * (st.horizon + st.tail_steps) * step_s, tail)

    def sample_plans(self, key: jax.Array, warm: jax.Array, teacher: jax.Array) -> jax.Array:
        """(K, H) int32 sequences: the warm start, the teacher's, then blocks of either changed at random."""
        st = self.settings
        k, h, b = st.samples, st.horizon, st.block_steps
        blocks = -(-h // b)
        k_change, k_action = jax.random.split(key)
        # each sample's chance of changing a block: evenly from 1/blocks to 1/2
        rate = jnp.linspace(min(1.0 / blocks, 0.5), 0.5, k)[:, None]
        change = jax.random.uniform(k_change, (k, blocks)) < rate
        random = jax.random.randint(k_action, (k, blocks), 0, self.config.num_actions, jnp.int32)
        change = jnp.repeat(change, b, axis=1)[:, :h]
        random = jnp.repeat(random, b, axis=1)[:, :h]
        base = jnp.where((jnp.arange(k) % 2 == 0)[:, None], warm[None], teacher[None])
        plans = jnp.where(change, random, base)
        return plans.at[0].set(warm).at[1].set(teacher)

    def search(
        self, state: State, warm: jax.Array, teacher: PIDState
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(the cheapest of the samples, its cost, the teacher's plan's cost) from the flight's `state`."""
        taught = self.teacher_plan(state, teacher)
        key = jax.random.fold_in(state.info["key"], _SAMPLE_STREAM)
        plans = self.sample_plans(key, warm, taught)
        costs = jax.vmap(lambda a: self.cost_s(state, a, teacher))(plans)
        best = jnp.argmin(costs)
        return plans[best], costs[best], costs[1]
