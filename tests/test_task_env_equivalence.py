"""The evaluation tasks fly a policy exactly as the training environment does.

`eval.tasks.rollout` with a `PolicyController` re-implements the env's mechanics at the tick
level (observe every 0.5 s, the action's increment on every 0.1 s tick). Noise off, the same
policy from the same start must give the same trajectory as stepping `BlimpEnv` itself.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax import dynamics
from blimpjax.env import BlimpEnv, observe
from eval.tasks import Condition, Task, fly_task, make_controllers

POLICY = Path(__file__).resolve().parents[1] / "checkpoints" / "main-qrdqn" / "policy.npz"


def test_policy_in_a_task_follows_the_env_step_for_step():
    controller = make_controllers((str(POLICY),), noise=False)[0]
    task = Task("probe", ((50.0, 50.0, 50.0),), spawn_enu=(0.0, 0.0, 50.0), duration_s=50.0)
    flown = fly_task(controller, task, [Condition()], seed=0)[0]

    env = BlimpEnv(controller.config.replace(auto_reset=False))
    target_ned = jnp.array([50.0, 50.0, -50.0])  # ENU (50, 50, 50)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0)
    state = env.reset(jax.random.PRNGKey(0))
    info = {**state.info, "target_ned": target_ned, "params": state.info["params"].replace(buoyancy=1.0)}
    state = state.replace(pipeline_state=blimp, obs=observe(blimp, target_ned), info=info)
    step = jax.jit(env.step)
    positions = []
    for _ in range(len(flown["time_s"])):
        state = step(state, controller.act(state.obs))
        positions.append(np.asarray(state.pipeline_state.position_ned))
    ned = np.array(positions)
    enu = np.stack([ned[:, 1], ned[:, 0], -ned[:, 2]], axis=1)

    assert np.abs(enu[-1] - enu[0]).max() > 5.0  # it really flew somewhere
    # Same operations in the same order; 1 mm allows for XLA fusing the scan differently.
    np.testing.assert_allclose(flown["position_enu"], enu, atol=1e-3)
