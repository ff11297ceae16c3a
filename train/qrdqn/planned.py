"""The planner in the training loop, `--planner-envs P`: the privileged planner
(`blimpjax.control.planner`) flies the first P of the teacher's envs, the PID teacher the rest.

Its actions enter the replay like the PID's and are taught by the same margin loss (the rows of the
teacher's envs), so the planner's flights are fresh demonstrations under the episodes' own domain
randomisation all through training, where `--demo-episodes` flies a fixed set once before it. The
planner searches with the `--demo-planner-*` budget: every `every` iterations for all its envs at once
(one search of P x samples rollouts), and at once for an env whose episode has just started, so that
no env flies the last episode's plan. Between searches each env flies its plan.

The cost: each search steps P x (samples + 1) planning envs (the samples and the teacher's own plan) for
horizon steps in sequence, beside the iteration's one step of the num_envs.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from blimpjax.control.planner import Planner
from blimpjax.control.teacher import teacher_action
from blimpjax.envs.config import EnvConfig
from blimpjax.envs.lanes import where_computed
from blimpjax.envs.pid import PIDState
from train.common.launch import UsageError
from train.qrdqn import explore

# what an auto-reset env's info carries for its next episodes, which a planned rollout does not need
_RESET_INFO = ("episode_key", "episode_index", "clock", "next_episode", "next_ready")


@struct.dataclass
class PlannedEnvs:
    """Per planner-flown env: the plan from the next decision on, the planner's teacher's integrators
    (kept on the true flight), and whether its episode started since the last decision."""

    plan: jax.Array  # (P, horizon) int32
    teacher: PIDState  # of (P,) leaves
    fresh: jax.Array  # (P,) bool


def for_training(config: EnvConfig, algo: Any, devices: int) -> Planner:
    """The planner of --planner-envs (`algo`: the QRDQNConfig), at the --demo-planner-* budget; `config` a
    concrete env config (a sweep's first member's: the planner's cost does not read the reward). Every device
    plans for its own first envs, so they are the global first ones only if they fit device 0: a UsageError
    otherwise."""
    local = algo.num_envs // devices
    if algo.planner_envs > local:
        raise UsageError(
            f"--planner-envs {algo.planner_envs} must fit one device's envs "
            f"({local} of --num-envs {algo.num_envs} on {devices} devices)"
        )
    return Planner(config, explore.demo_planner(algo), name="planner-teacher")


def init(envs: int, horizon: int) -> PlannedEnvs:
    zeros = jnp.zeros((envs,), jnp.float32)
    return PlannedEnvs(
        plan=jnp.zeros((envs, horizon), jnp.int32),
        teacher=PIDState(*[zeros] * 4),
        fresh=jnp.ones((envs,), jnp.bool_),
    )


def planning_view(state: Any, envs: int) -> Any:
    """The first `envs` envs of a batch of (auto-reset) env states, without the next episodes' draws."""
    first = jax.tree.map(lambda x: x[:envs], state)
    info = {k: v for k, v in first.info.items() if k not in _RESET_INFO}
    return first.replace(info=info)


def act(
    planner: Planner, planned: PlannedEnvs, state: Any, iteration: jax.Array
) -> tuple[jax.Array, PlannedEnvs]:
    """(the planner's actions for the first P envs of the batch `state`, the planned envs' new carry).

    Every env searches where `iteration` is a multiple of the planner's `every` or its episode is fresh;
    the search runs only on iterations where some env needs it (`where_computed`)."""
    envs = planned.plan.shape[0]
    view = planning_view(state, envs)
    due = (iteration % planner.settings.every == 0) | planned.fresh

    def one(s, plan, teacher, due):
        plan = where_computed(due, lambda: planner.search(s, plan, teacher)[0], plan)
        # the teacher's integrators follow the true flight, as if it flew (the planner's own rule)
        _, teacher = teacher_action(planner.teacher, teacher, s.pipeline_state, s.info["target_ned"])
        return plan, teacher

    plans, teachers = jax.vmap(one)(view, planned.plan, planned.teacher, due)
    shifted = jnp.concatenate([plans[:, 1:], plans[:, -1:]], axis=1)
    return plans[:, 0], planned.replace(plan=shifted, teacher=teachers, fresh=jnp.zeros_like(planned.fresh))


def after_step(planned: PlannedEnvs, done: jax.Array) -> PlannedEnvs:
    """An env whose episode ended (`done` (P,)) starts the next one fresh: its teacher's integrators
    zeroed, a search at its first decision."""
    ended = done > 0
    teacher = jax.tree.map(lambda x: jnp.where(ended, jnp.zeros_like(x), x), planned.teacher)
    return planned.replace(teacher=teacher, fresh=planned.fresh | ended)
