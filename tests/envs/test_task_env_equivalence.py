"""One rollout: the trainer's evaluation, `eval.score.tasks` and the numpy policy fly the same trajectory.

All three go through `blimpjax.envs.rollout.rollout`, i.e. `BlimpEnv.step_with`: the same policy from
the same start and seed (noise on) must give the same positions and the same rewards, whether
the network runs as the trainer's Flax `QuantileNetwork`, as `PolicyController` in jax.numpy, or
as `NumpyPolicy` (the onboard code) through a host callback.
"""

from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.control.controllers import ActionController
from blimpjax.envs.blimp import BlimpEnv, idle_command
from blimpjax.envs.rollout import rollout
from blimpjax.onboard.policy import NumpyPolicy
from blimpjax.physics import dynamics
from eval.score.tasks import Condition, Task, fly_task, make_controllers, stack_params
from train.common.evaluate import evaluate_policy
from train.qrdqn.networks import QuantileNetwork, greedy_action

POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "main-qrdqn" / "policy.npz"
PROBE = Task("probe", ((50.0, 50.0, 50.0),), spawn_enu=(0.0, 0.0, 50.0), duration_s=60.0)
STEPS = 120  # 60 s of 0.5 s steps
SEED = 3


def _flax_params(policy: NumpyPolicy) -> dict:
    """The exported weights back in the trainer's Flax layout."""
    layers: dict = {}
    for name, value in policy.weights.items():
        layer, leaf = name.split("/")
        layers.setdefault(layer, {})[leaf] = jnp.asarray(value)
    return {"params": layers}


@pytest.fixture(scope="module")
def flights():
    jax_controller, numpy_controller = (
        make_controllers((str(POLICY),), noise=True, backend=b)[0] for b in ("jax", "numpy")
    )
    by_task = {
        b: fly_task(c, PROBE, [Condition()], seed=SEED)[0]
        for b, c in (("jax", jax_controller), ("numpy", numpy_controller))
    }

    # The trainer's path: its network and its greedy action, from the task's start state (on the stack of
    # its last observations and actions where the policy has memory).
    policy = NumpyPolicy.load(POLICY)
    network = QuantileNetwork(policy.num_actions, policy.num_quantiles, obs_stack=policy.obs_stack)
    stack = policy.obs_stack
    params = _flax_params(policy)
    act = lambda obs: greedy_action(network.apply(params, obs))  # noqa: E731
    cfg = jax_controller.config.replace(auto_reset=False, episode_steps=STEPS)
    env = BlimpEnv(cfg)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0).replace(actuators=idle_command(cfg))
    target_ned = jnp.array([50.0, 50.0, -50.0])  # ENU (50, 50, 50)
    params_row = jax.tree.map(lambda x: x[0], stack_params([Condition()]))
    start = env.start(jax.random.PRNGKey(SEED), blimp, params_row, target_ned)

    def position(state, extra, alive):
        return state.pipeline_state.position_ned

    controller = ActionController(act, cfg, obs_stack=stack)
    _, trainer_ned = jax.jit(lambda s: rollout(env, controller, s, STEPS, position))(start)
    evaluation = jax.jit(lambda s: evaluate_policy(act, cfg, None, 1, s, obs_stack=stack))(
        jax.tree.map(lambda x: x[None], start)
    )
    return by_task, np.asarray(trainer_ned), evaluation


def test_the_task_and_the_trainer_fly_the_same_trajectory(flights):
    by_task, trainer_ned, _ = flights
    task_enu = by_task["jax"]["position_enu"]
    trainer_enu = np.stack([trainer_ned[:, 1], trainer_ned[:, 0], -trainer_ned[:, 2]], axis=1)
    assert len(task_enu) == STEPS
    assert np.abs(task_enu[-1] - task_enu[0]).max() > 5.0  # it really flew somewhere
    # Same operations; 1 mm allows for XLA fusing the two programs differently (rtol: numpy's default).
    chex.assert_trees_all_close(task_enu, trainer_enu, atol=1e-3, rtol=1e-7)


def test_the_numpy_policy_flies_the_same_trajectory(flights):
    by_task, _, _ = flights
    chex.assert_trees_all_close(
        by_task["numpy"]["position_enu"], by_task["jax"]["position_enu"], atol=1e-3, rtol=1e-7
    )
    chex.assert_trees_all_equal(by_task["numpy"]["command"], by_task["jax"]["command"])


def test_the_trainer_evaluation_pays_the_tasks_rewards(flights):
    by_task, _, evaluation = flights
    assert float(evaluation["return_mean"]) == pytest.approx(
        float(np.sum(by_task["jax"]["reward"])), abs=1e-3
    )
    assert float(evaluation["success_rate"]) == float(np.max(by_task["jax"]["reward_success"]))
