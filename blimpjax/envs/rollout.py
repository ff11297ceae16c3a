"""The one rollout: a blimp flown by any controller through `BlimpEnv`'s own step, for any number of steps.

    states = jax.vmap(env.reset)(keys)
    final, samples = jax.vmap(lambda s: rollout(env, controller, s, steps, record))(states)

A controller has three pure functions (`blimpjax.control.controllers`: the PID, a policy file, any
`act(obs) -> action` such as a Q-network or a brax policy):

    carry = controller.init(blimp)
    carry = controller.decide(carry, obs, blimp, target_ned)             # once per policy step, on the env's
    noisy obs
    carry, command = controller.tick(carry, blimp, target_ned, command)  # every physics tick

A privileged controller (`privileged = True`: the planner, `blimpjax.control.planner`) reads the env's
whole state instead, episode parameters included: `carry = controller.decide_state(carry, state)`.

The env adds the actuator noise, steps the physics, observes, pays the reward and ends episodes,
exactly as in training (`BlimpEnv.step_with`). An episode's state is frozen from the step it
ends on (a crash, or the time limit without auto-reset). A `hook(state, extra) -> (state, extra)`
runs after every step: the evaluation tasks' waypoints are such a layer, not a copy of the step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from blimpjax.envs.blimp import BlimpEnv, State  # brax's State, imported without its start-up noise

Record = Callable[[State, Any, jax.Array], Any]
Hook = Callable[[State, Any], tuple[State, Any]]


def rollout(
    env: BlimpEnv,
    controller: Any,
    state: State,
    steps: int,
    record: Record | None = None,
    hook: Hook | None = None,
    extra: Any = (),
) -> tuple[State, Any]:
    """Fly one env (`vmap` for a batch) for `steps` policy steps from `state`.

    Returns the last state and, stacked over the steps, `record(state, extra, alive)` of every
    step's new state, where `alive` says whether the episode was still running when the step
    began (default: the state's `metrics`).
    """
    record = record if record is not None else (lambda s, e, alive: s.metrics)
    privileged = getattr(controller, "privileged", False)

    def body(carry, _):
        state, ctrl, extra, alive = carry
        blimp, target_ned = state.pipeline_state, state.info["target_ned"]
        if privileged:
            ctrl = controller.decide_state(ctrl, state)
        else:
            ctrl = controller.decide(ctrl, state.obs, blimp, target_ned)
        new, ctrl = env.step_with(state, controller, ctrl)
        if hook is not None:
            new, extra = hook(new, extra)
        # an ended episode stays as it ended
        new = jax.tree.map(lambda a, b: jnp.where(alive, a, b), new, state)
        sample = record(new, extra, alive.astype(jnp.float32))
        return (new, ctrl, extra, alive & (new.done == 0.0)), sample

    start = (state, controller.init(state.pipeline_state), extra, jnp.bool_(True))
    (state, _, _, _), samples = jax.lax.scan(body, start, None, length=steps)
    return state, samples
