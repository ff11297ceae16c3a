"""A fast learning test: a small QR-DQN budget on an easy navigation task must beat doing nothing.

It trains ~160 k env steps (about a minute on the 2-core machine).

The easy task: targets up to 60 m away in x and y at the spawn altitude, 60 s episodes, the
paper's actions, the tracking and success reward with a strong progress term and no action
penalty, noise off. Doing nothing (always IDLE) almost never reaches them; a policy that has
learned to point the nose at the target and open the throttle does. The return is the robust signal at this
budget (measured: IDLE -38, the untrained network -44, the trained policy -16 to -22 in two settings); the
success rate rises more slowly (IDLE 3 %, trained 10-13 %). If learning breaks anywhere (loss, targets,
replay, n-step returns, exploration, the env's reward), the return stays near the baselines.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from blimpjax.envs.config import make_config
from train.common.evaluate import evaluate_policy
from train.qrdqn.networks import greedy_action
from train.qrdqn.trainer import compile_train, make_args

EASY = dict(
    target_xy_range_m=jnp.array([-60.0, 60.0]),
    target_altitude_range_m=jnp.array([100.0, 100.0]),
    w_progress=jnp.float32(1.0),
    w_act=jnp.float32(0.0),
    obs_noise_std=jnp.float32(0.0),
    action_noise_std=jnp.float32(0.0),
)
ARGS = make_args(
    num_envs=256,
    total_steps=256 * 40 * 16,
    log_every=40,
    batch_size=256,
    gradient_steps=4,
    n_step=10,
    gamma=0.95,
    learning_rate=1e-3,
    buffer_size=100_000,
    learning_starts=5_000,
    target_update_interval=256,
    target_tau=0.05,
    epsilon_fraction=0.3,
    eval_episodes=0,
)


def easy_config(**overrides):
    config = make_config("paper", **EASY, **overrides)
    return config.replace(episode_steps=120)


def make_greedy_eval(network, config, episodes=500):
    """`greedy_eval(params, key) -> (success, return)`, compiled once for any parameters."""
    act = lambda p: lambda obs: greedy_action(network.apply(p, obs))  # noqa: E731
    stack = ARGS.algo.obs_stack  # the default memory: the policy reads the stack of its last observations
    evaluate = jax.jit(lambda p, k: evaluate_policy(act(p), config, k, episodes, obs_stack=stack))

    def greedy_eval(params, key) -> tuple[float, float]:
        out = evaluate(params, key)
        return float(out["success_rate"]), float(out["return_mean"])

    return greedy_eval


@pytest.fixture(scope="module")
def trained():
    config = easy_config()
    init, update, network = compile_train(ARGS, jax.devices()[:1])
    stacked = jax.tree.map(lambda x: x[None], config)  # one agent
    runner = init(stacked, jax.random.PRNGKey(0)[None])
    untrained = jax.tree.map(lambda x: jnp.copy(x[0]), runner.params)
    for _ in range(ARGS.total_steps // (ARGS.num_envs * ARGS.log_every)):
        runner, _ = update(stacked, runner)
    return jax.tree.map(lambda x: x[0], runner.params), untrained, network, config


def test_learned_policy_beats_idle_and_the_untrained_network(trained):
    params, untrained, network, config = trained
    key = jax.random.PRNGKey(123)
    greedy_eval = make_greedy_eval(network, config)
    success, ret = greedy_eval(params, key)
    # IDLE everywhere: a network whose last layer favours action 0 for every input.
    idle = jax.tree.map(jnp.zeros_like, params)
    bias = idle["params"]["dense_2"]["bias"].reshape(-1, ARGS.num_quantiles)
    idle["params"]["dense_2"]["bias"] = bias.at[0].set(1.0).reshape(-1)
    idle_success, idle_ret = greedy_eval(idle, key)
    init_success, init_ret = greedy_eval(untrained, key)
    print(
        f"easy task (success / return): trained {success:.3f} / {ret:.1f}, idle {idle_success:.3f} "
        f"/ {idle_ret:.1f}"
    )
    print(f"  untrained {init_success:.3f} / {init_ret:.1f}")
    assert ret >= max(idle_ret, init_ret) + 10.0
    assert success > idle_success
