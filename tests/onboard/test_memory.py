"""The policy's memory (`--obs-stack k`, `blimpjax.onboard.memory`): its layout, the numpy policy that keeps
it on the blimp, the JAX controller that keeps it in the eval tasks, and the trainer that keeps it per env.

The numpy policy fed one observation per step must choose exactly the action of the JAX
controller flying the same weights through the env, so that what flies onboard is what was trained and
evaluated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.control.controllers import PolicyController
from blimpjax.envs.blimp import OBS_SIZE, BlimpEnv
from blimpjax.envs.config import paper_config
from blimpjax.onboard import memory
from blimpjax.onboard.loop import OnboardController
from blimpjax.onboard.policy import NumpyPolicy
from train.common.launch import UsageError
from train.common.policy_file import export_policy
from train.qrdqn.networks import QuantileNetwork
from train.qrdqn.trainer import check_args, compile_train, make_args

K, ACTIONS = 3, 7  # three observations, the paper preset's 7 actions
SIZE = memory.input_size(K, ACTIONS)  # 3 x 10 + 2 x 7 = 44


def _obs(value: float) -> np.ndarray:
    return np.full(OBS_SIZE, value, np.float32)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_the_stack_holds_the_last_k_observations_and_the_actions_between_them(xp):
    one_hot = lambda a: np.eye(ACTIONS, dtype=np.float32)[a]  # noqa: E731
    stack = memory.start(xp.asarray(_obs(1.0)), K, ACTIONS, xp)
    np.testing.assert_array_equal(stack, np.concatenate([_obs(1.0)] * 3 + [np.zeros(14, np.float32)]))
    stack = memory.push(stack, xp.asarray(_obs(2.0)), 4, K, ACTIONS, xp)
    np.testing.assert_array_equal(
        stack, np.concatenate([_obs(2.0), _obs(1.0), _obs(1.0), one_hot(4), np.zeros(7)])
    )
    stack = memory.push(stack, xp.asarray(_obs(3.0)), 6, K, ACTIONS, xp)
    np.testing.assert_array_equal(
        stack, np.concatenate([_obs(3.0), _obs(2.0), _obs(1.0), one_hot(6), one_hot(4)])
    )
    assert stack.shape == (SIZE,)
    # k = 1 is the observation alone, whatever the action.
    assert memory.start(xp.asarray(_obs(5.0)), 1, ACTIONS, xp) is not None
    np.testing.assert_array_equal(memory.push(stack, xp.asarray(_obs(5.0)), 2, 1, ACTIONS, xp), _obs(5.0))
    assert memory.input_size(1, ACTIONS) == OBS_SIZE


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_a_recurrent_core_reads_the_stack_oldest_first_each_observation_with_the_action_that_led_to_it(xp):
    one_hot = lambda a: np.eye(ACTIONS, dtype=np.float32)[a]  # noqa: E731
    stack = memory.start(xp.asarray(_obs(1.0)), K, ACTIONS, xp)
    stack = memory.push(stack, xp.asarray(_obs(2.0)), 4, K, ACTIONS, xp)
    stack = memory.push(stack, xp.asarray(_obs(3.0)), 6, K, ACTIONS, xp)
    steps = memory.sequence(xp.stack([stack, stack]), K, ACTIONS, xp)
    assert steps.shape == (2, K, OBS_SIZE + ACTIONS)
    expected = [np.concatenate([_obs(1.0), np.zeros(ACTIONS)]), np.concatenate([_obs(2.0), one_hot(4)])]
    expected.append(np.concatenate([_obs(3.0), one_hot(6)]))
    np.testing.assert_array_equal(steps[1], np.stack(expected))


CORES = {"mlp": {}, "gru": {"core": "gru", "obs_stack": K, "gru_size": 8}}


def _network(core: str) -> QuantileNetwork:
    return QuantileNetwork(ACTIONS, 13, **CORES[core])


@pytest.fixture(scope="module", params=list(CORES))
def memory_policy(request, tmp_path_factory):
    """The same memory policy file with either core: every test below runs on both."""
    params = _network(request.param).init(jax.random.PRNGKey(7), jnp.zeros((1, SIZE)))
    path = tmp_path_factory.mktemp(f"memory-{request.param}") / "policy.npz"
    return export_policy(path, params, "paper", 13, obs_stack=K, core=request.param)


def test_export_records_the_stack_and_refuses_a_network_of_another_input(memory_policy, tmp_path):
    policy = NumpyPolicy.load(memory_policy)
    assert (policy.obs_stack, policy.input_size) == (K, SIZE)
    assert policy.metadata["obs_stack"] == K and policy.metadata["input_size"] == SIZE
    if policy.core == "mlp":
        flat = QuantileNetwork(ACTIONS, 13).init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_SIZE)))
        with pytest.raises(ValueError, match="44"):
            export_policy(tmp_path / "bad.npz", flat, "paper", 13, obs_stack=K)
    else:
        assert policy.metadata["gru_size"] == 8 and "dense_0/kernel" not in policy.weights
        gru = _network("gru").init(jax.random.PRNGKey(0), jnp.zeros((1, SIZE)))
        mlp = QuantileNetwork(ACTIONS, 13).init(jax.random.PRNGKey(0), jnp.zeros((1, SIZE)))
        # an MLP's weights said to be a GRU's, and the reverse
        with pytest.raises(ValueError, match="no GRU"):
            export_policy(tmp_path / "bad.npz", mlp, "paper", 13, obs_stack=K, core="gru")
        with pytest.raises(ValueError, match="no dense_0"):
            export_policy(tmp_path / "bad.npz", gru, "paper", 13, obs_stack=K)
        # the full preset's 9 actions
        nine = QuantileNetwork(9, 13, core="gru", obs_stack=K, gru_size=8)
        full = nine.init(jax.random.PRNGKey(0), jnp.zeros((1, memory.input_size(K, 9))))
        with pytest.raises(
            ValueError, match="reads 19 inputs per step; an observation and an action make 17"
        ):
            export_policy(tmp_path / "bad.npz", full, "paper", 13, obs_stack=K, core="gru")
    with pytest.raises(ValueError, match="10 values .or the 44"):
        policy.act(np.zeros(11, np.float32))


def test_the_trainers_network_and_the_numpy_policy_choose_the_same_actions(memory_policy):
    """The Flax network the trainer learns and evaluates, and the exported numpy one, on 500 random stacks."""
    policy = NumpyPolicy.load(memory_policy)
    core = policy.core
    params = _network(core).init(jax.random.PRNGKey(7), jnp.zeros((1, SIZE)))  # the fixture's weights
    stacks = np.random.default_rng(0).normal(size=(500, SIZE)).astype(np.float32)
    trained = np.asarray(jnp.argmax(_network(core).apply(params, jnp.asarray(stacks)).mean(-1), -1))
    assert len(set(trained.tolist())) > 1
    np.testing.assert_array_equal(policy.act(stacks), trained)
    np.testing.assert_allclose(
        policy.quantiles(stacks), np.asarray(_network(core).apply(params, jnp.asarray(stacks))), atol=1e-5
    )


@pytest.fixture(scope="module")
def flight(memory_policy):
    """40 steps of the JAX controller flying the memory policy through the env (noise on): each step's
    observation and the action it chose."""
    controller = PolicyController(memory_policy, backend="jax")
    env = BlimpEnv(paper_config(auto_reset=False))

    @jax.jit
    def step(state, carry):
        carry = controller.decide(carry, state.obs, state.pipeline_state, state.info["target_ned"])
        state, carry = env.step_with(state, controller, carry)
        return state, carry

    state = env.reset(jax.random.PRNGKey(11))
    carry = controller.init(state.pipeline_state)
    observations, actions, stacks = [], [], []
    for _ in range(40):
        observations.append(np.asarray(state.obs))
        state, carry = step(state, carry)
        actions.append(int(carry.decider.action))
        stacks.append(np.asarray(carry.decider.stack))
    return np.stack(observations), np.array(actions), np.stack(stacks)


def test_numpy_policy_fed_one_observation_per_step_chooses_the_jax_controllers_actions(memory_policy, flight):
    observations, actions, stacks = flight
    # a random network, but not a constant one: the comparison can fail
    assert len(set(actions.tolist())) > 1
    policy = NumpyPolicy.load(memory_policy)
    for _ in range(2):  # twice: reset() starts the second episode's memory afresh
        policy.reset()
        chosen = [policy.act(obs) for obs in observations]
        assert chosen == actions.tolist()
    # The stacked input, given whole, is stateless and gives the same actions.
    np.testing.assert_array_equal(policy.act(stacks), actions)
    # The memory matters: the same observations without it choose otherwise somewhere.
    alone = [policy.act(memory.start(obs, K, ACTIONS, np)) for obs in observations]
    assert alone != actions.tolist()


def test_numpy_policy_keeps_one_memory_per_row_of_a_batch(memory_policy, flight):
    observations, actions, _ = flight
    policy = NumpyPolicy.load(memory_policy)
    batch = [policy.act(np.stack([obs, obs])) for obs in observations]
    np.testing.assert_array_equal(np.stack(batch), np.stack([actions, actions], axis=1))


def test_onboard_controller_flies_the_memory_and_resets_it(memory_policy, flight):
    observations, actions, _ = flight
    onboard = OnboardController.from_npz(memory_policy)
    onboard.reset()
    assert [onboard.policy.act(obs) for obs in observations[:5]] == actions[:5].tolist()
    onboard.reset()
    assert onboard.policy.act(observations[0]) == actions[0]


def test_numpy_backend_flies_the_memory_policy_like_the_jax_one(memory_policy, flight):
    """The eval tasks' numpy backend calls NumpyPolicy.act on the stacked input the controller keeps."""
    _, actions, stacks = flight
    controller = PolicyController(memory_policy, backend="numpy")
    np.testing.assert_array_equal(np.asarray(jax.jit(controller.policy_action)(jnp.asarray(stacks))), actions)


@pytest.mark.parametrize("value", [0, 33])
def test_obs_stack_out_of_range_is_a_usage_error(value):
    with pytest.raises(UsageError, match="obs-stack"):
        check_args(make_args(obs_stack=value))


def test_a_recurrent_core_without_a_stack_or_units_is_a_usage_error():
    with pytest.raises(UsageError, match=r"--obs-stack must be in \[2, 32\] with --core gru"):
        check_args(make_args(core="gru", obs_stack=1))
    with pytest.raises(UsageError, match="gru-size"):
        check_args(make_args(core="gru", obs_stack=4, gru_size=0))


@pytest.mark.exact_codegen  # two programs compared bit for bit (tests/conftest.py)
def test_trainer_keeps_each_envs_memory_across_steps_and_resets():
    args = make_args(
        num_envs=8,
        total_steps=8 * 6 * 2,
        log_every=6,
        batch_size=8,
        gradient_steps=1,
        hidden=8,
        buffer_size=512,
        learning_starts=0,
        obs_stack=K,
        teacher_share=0.5,
        episode_steps=4,
    )
    check_args(args)
    start, chunk, _ = compile_train(args, jax.devices()[:1], donate=False)
    configs = _stacked_config(args)
    runner = start(configs, jax.random.PRNGKey(0)[None])
    np.testing.assert_array_equal(runner.stack[0], memory.start(runner.env_state.obs[0], K, ACTIONS, jnp))
    runner, _ = chunk(configs, runner)
    stack, obs, steps = (
        np.asarray(runner.stack[0]),
        np.asarray(runner.env_state.obs[0]),
        np.asarray(runner.env_state.info["steps"][0]),
    )
    # the newest frame is the env's observation
    np.testing.assert_array_equal(stack[:, :OBS_SIZE], obs)
    actions = stack[:, K * OBS_SIZE :].reshape(8, K - 1, ACTIONS)
    filled = actions.sum(-1)  # 1 per action block since the memory (re)started, 0 before
    assert set(np.unique(filled).tolist()) <= {0.0, 1.0}
    # 4-step episodes over 6 iterations: every env has reset within the chunk, so its memory holds
    # min(steps, k - 1) actions, the rest still the episode's first observation.
    np.testing.assert_array_equal(filled.sum(-1), np.minimum(steps, K - 1))
    assert 0 in steps or 1 in steps or 2 in steps
    for e in np.flatnonzero(steps == 1):
        np.testing.assert_array_equal(
            stack[e, OBS_SIZE : 2 * OBS_SIZE], stack[e, 2 * OBS_SIZE : 3 * OBS_SIZE]
        )
    assert runner.buffer.data.obs.shape[-1] == SIZE


def _stacked_config(args):
    from train.common.sharding import stack
    from train.common.sweep import env_configs

    return stack(env_configs(args.env)[:1])
