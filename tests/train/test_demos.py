"""The planner's demonstrations (train/qrdqn/demos.py): their n-step transitions against a sum written
out by hand, the cache, and a trainer whose batches hold them."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from blimpjax.control.planner import PlannerSettings
from blimpjax.envs.config import make_config
from train.common.launch import UsageError
from train.common.sharding import stack
from train.qrdqn import demos, explore
from train.qrdqn.config import check_args
from train.qrdqn.trainer import compile_train, make_args

SETTINGS = PlannerSettings(samples=2, horizon=4, every=2)
# the trainer's own training config (its observation noise 0.02), so that its run finds these flights cached
CONFIG = make_config(
    "paper", reward="task", episode_steps=12, target_xy_range_m=(-15.0, 15.0), obs_noise_std=0.02
)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    cache = tmp_path_factory.mktemp("runs") / "demos"
    flown = demos.load_or_fly(CONFIG, SETTINGS, 3, 0, cache)
    return flown, cache


def test_transitions_are_the_n_step_sums_of_the_flights(flights):
    flown, _ = flights
    gamma, n = 0.9, 3
    rows = demos.transitions(CONFIG, flown, gamma, n)
    rewards = np.asarray(demos.step_rewards(CONFIG, flown))
    alive, crashed = flown["alive"], flown["crashed"]
    episodes, steps = rewards.shape
    i = 0
    for e in range(episodes):
        for t in range(steps):
            if not alive[e, t]:
                continue
            total, discount, last = 0.0, 0.0, t
            for k in range(n):  # the sum stops at the episode's end: a crash or the time limit
                s = t + k
                total += gamma**k * rewards[e, s]
                last = s
                if crashed[e, s] or s == steps - 1:
                    discount = 0.0 if crashed[e, s] else gamma ** (k + 1)
                    break
            else:
                discount = gamma**n
            assert float(rows.reward[i]) == pytest.approx(total, rel=1e-5, abs=1e-5)
            assert float(rows.discount[i]) == pytest.approx(discount, rel=1e-6)
            np.testing.assert_allclose(rows.next_obs[i], flown["obs"][e, last], atol=1e-6)
            np.testing.assert_allclose(rows.obs[i], flown["obs_before"][e, t])
            assert int(rows.action[i]) == int(flown["action"][e, t])
            i += 1
    assert i == rows.reward.shape[0] == int(alive.sum())
    # --demo-radius-m: only the decisions taken within the radius, the same rows otherwise
    start = flown["start_distance_m"][:, None]
    distance_before = np.concatenate([start, flown["distance_m"][:, :-1]], axis=1)
    radius = float(np.median(distance_before[alive > 0]))
    near = demos.transitions(CONFIG, flown, gamma, n, radius)
    keep = (distance_before <= radius)[alive > 0]  # in the rows' order: episode, then step
    assert 0 < near.reward.shape[0] == int(keep.sum()) < i
    np.testing.assert_array_equal(near.obs, np.asarray(rows.obs)[keep])
    np.testing.assert_array_equal(near.reward, np.asarray(rows.reward)[keep])
    with pytest.raises(ValueError, match="no demonstrated decision within --demo-radius-m 1e-09"):
        demos.transitions(CONFIG, flown, gamma, n, 1e-9)


def test_a_memory_reads_the_demonstrations_as_the_trainer_builds_it(flights):
    """--obs-stack k: each row holds the last k observations (the first repeated before it) and the
    one-hot planner actions between them, newest first, the stack its step ended on as next_obs."""
    flown, _ = flights
    k, actions = 3, CONFIG.num_actions
    before, action, alive = flown["obs_before"], flown["action"], flown["alive"]
    read, ended = (np.asarray(x) for x in demos.stacks(flown, k, actions))
    episodes, steps = action.shape
    rows = demos.transitions(CONFIG, flown, 0.9, 1, obs_stack=k)
    i = 0
    for e in range(episodes):
        for t in range(steps):
            past = [before[e, max(t - j, 0)] for j in range(k)]
            one_hot = [
                np.eye(actions)[action[e, t - j]] if t >= j else np.zeros(actions) for j in range(1, k)
            ]
            np.testing.assert_allclose(read[e, t], np.concatenate(past + one_hot), atol=1e-7)
            if t + 1 < steps and alive[e, t + 1]:  # the stack a step ended on is the next one's
                np.testing.assert_allclose(ended[e, t], read[e, t + 1], atol=1e-7)
            if alive[e, t]:
                np.testing.assert_allclose(rows.obs[i], read[e, t], atol=1e-7)
                np.testing.assert_allclose(rows.next_obs[i], ended[e, t], atol=1e-7)  # n = 1
                i += 1
    assert i == rows.reward.shape[0]
    assert read.shape[-1] == k * before.shape[-1] + (k - 1) * actions
    one = demos.stacks(flown, 1, actions)  # k = 1: the observations themselves
    np.testing.assert_array_equal(one[0], before)
    np.testing.assert_array_equal(one[1], flown["obs"])


def test_the_flights_are_cached_and_keyed_by_what_changes_them(flights, capsys):
    flown, cache = flights
    again = demos.load_or_fly(CONFIG, SETTINGS, 3, 0, cache)
    assert "from" in capsys.readouterr().out
    for name in flown:
        np.testing.assert_array_equal(again[name], flown[name])
    key = demos.cache_key(CONFIG, SETTINGS, 3, 0)
    assert demos.cache_key(CONFIG.replace(w_success=2.0), SETTINGS, 3, 0) == key  # the reward: no
    assert demos.cache_key(CONFIG.replace(obs_noise_std=0.05), SETTINGS, 3, 0) != key
    assert demos.cache_key(CONFIG, PlannerSettings(samples=4, horizon=4, every=2), 3, 0) != key
    assert demos.cache_key(CONFIG, SETTINGS, 3, 1) != key


def test_the_planner_labels_are_actions_of_the_preset(flights):
    flown, _ = flights
    assert flown["action"].dtype == np.int32
    assert set(np.unique(flown["action"])) <= set(range(CONFIG.num_actions))


def test_a_trainer_draws_its_share_of_every_batch_from_the_demonstrations(flights, capsys, tiny_trainer):
    _, cache = flights
    # obs_stack 2: a memory, rebuilt from the flights
    args = make_args(**tiny_trainer | dict(runs_dir=str(cache.parent)), demo_episodes=3, obs_stack=2)
    check_args(args)
    assert explore.demo_rows(args.algo) == 2 and explore.margin_on(
        explore.with_teacher_share(args.algo, "paper")
    )
    start, chunk, _ = compile_train(args, jax.devices()[:1], donate=False)
    assert "from" in capsys.readouterr().out  # the flights the fixture flew, from the cache
    configs = stack([CONFIG])
    runner = start(configs, jax.random.PRNGKey(0)[None])
    flown, _ = flights
    assert runner.demos.reward.shape == (1, int(flown["alive"].sum()))
    np.testing.assert_allclose(  # this member's reward, as transitions() computes it
        runner.demos.reward[0],
        demos.transitions(CONFIG, flown, args.algo.gamma, args.algo.n_step).reward,
        rtol=1e-5,
    )
    assert runner.demos.obs.shape[-1] == runner.stack.shape[-1]  # the network's input, with memory
    runner, summary = chunk(configs, runner)
    assert bool(np.all(summary["finite"])) and np.isfinite(float(summary["loss"][0]))


def test_demonstrations_refuse_a_residual_action_space():
    with pytest.raises(UsageError, match="--demo-episodes needs --residual none"):
        check_args(make_args(demo_episodes=3, residual="pid", reward="altitude", teacher_decay=0.5))
    check_args(make_args(demo_episodes=3, obs_stack=4))  # memory: allowed


SHIPPED = "checkpoints/main-qrdqn/policy.npz"


@pytest.fixture(scope="module")
def dagger(flights):
    _, cache = flights
    return demos.load_or_fly(CONFIG, SETTINGS, 2, 0, cache, policy=SHIPPED)


def test_dagger_flies_the_policy_and_keeps_the_planners_labels(flights, dagger):
    """--dagger-policy: `action` is what the policy flew (its greedy action on the memory rebuilt from
    the flight), `label` the planner's decision on the same states; the cache tells the two apart."""
    from blimpjax.onboard.policy import NumpyPolicy

    policy = NumpyPolicy.load(SHIPPED)
    read, _ = demos.stacks(dagger, policy.obs_stack, policy.num_actions)
    greedy = policy.quantiles(np.asarray(read)).mean(-1).argmax(-1)
    alive = dagger["alive"] > 0
    np.testing.assert_array_equal(dagger["action"][alive], greedy[alive])
    assert dagger["label"].dtype == np.int32 and set(np.unique(dagger["label"])) <= set(range(7))
    assert not np.array_equal(dagger["label"][alive], dagger["action"][alive])  # a planner, not a copy
    key = demos.cache_key(CONFIG, SETTINGS, 2, 0)
    assert demos.cache_key(CONFIG, SETTINGS, 2, 0, SHIPPED) != key
    # the planner's own flights are labelled with their actions; DAgger's with the planner's
    flown, _ = flights
    both = demos.combine(flown, dagger)
    labels = demos.labels(both)
    rows = int(flown["alive"].sum())
    np.testing.assert_array_equal(labels[:rows], flown["action"][flown["alive"] > 0])
    np.testing.assert_array_equal(labels[rows:], dagger["label"][alive])
    assert labels.shape[0] == demos.transitions(CONFIG, both, 0.9, 2).reward.shape[0]


def test_a_dagger_trainer_with_advisor_teaches_the_labels_and_checks_its_flags(flights, dagger, tiny_trainer):
    """DAgger's rows alone as the demonstrations, their margin on the planner's labels; with
    --demo-advisor-alpha an imitation network learns those labels beside the agent, and each row's margin
    is scaled by exp(-alpha * its cross-entropy), a weight in (0, 1)."""
    _, cache = flights
    flags = tiny_trainer | dict(runs_dir=str(cache.parent), dagger_policy=(SHIPPED,), dagger_episodes=2)
    flags |= dict(demo_advisor_alpha=1.0)
    args = make_args(**flags)
    check_args(args)
    assert explore.demo_rows(args.algo) == 2  # DAgger's rows alone, without --demo-episodes
    start, chunk, _ = compile_train(args, jax.devices()[:1], donate=False)
    configs = stack([CONFIG])
    runner = start(configs, jax.random.PRNGKey(0)[None])
    np.testing.assert_array_equal(runner.demo_labels[0], demos.labels(dagger))
    np.testing.assert_array_equal(runner.demos.action[0], dagger["action"][dagger["alive"] > 0])
    before = jax.tree.leaves(runner.imitator)
    runner, summary = chunk(configs, runner)
    assert bool(np.all(summary["finite"]))
    # 7 actions: an untrained imitator's cross-entropy is near log 7, its weight near 1/7
    assert 0.05 < float(summary["demo_weight"][0]) < 1.0
    after = jax.tree.leaves(runner.imitator)
    assert any(not np.allclose(a, b) for a, b in zip(after, before, strict=True))  # it learns
    for bad, message in [
        ({"dagger_episodes": 0}, "needs both --dagger-policy"),
        ({"dagger_policy": ()}, "needs both --dagger-policy"),
        ({"dagger_policy": (SHIPPED, "nope.npz")}, "--dagger-policy: "),
        ({"dagger_policy": ("checkpoints/ppo-main/policy.npz",)}, "not a QR-DQN policy"),
        ({"demo_margin": 0.0}, "--demo-advisor-alpha .* needs --demo-margin > 0"),
    ]:
        with pytest.raises(UsageError, match=message):
            check_args(make_args(**(flags | bad)))


def test_the_margin_teaches_dagger_labels_not_the_actions_flown(dagger, tmp_path, tiny_trainer):
    """DAgger's rows train the returns on the action flown and the margin on the planner's label: with every
    label replaced by the action the flier flew least, a trainer whose batches are half DAgger's rows
    learns to prefer that action on their states (with the flown action in the margin it never does)."""
    cache = tmp_path / "runs" / "demos"
    cache.mkdir(parents=True)
    alive = dagger["alive"] > 0
    label = int(np.argmin(np.bincount(dagger["action"][alive], minlength=7)))  # the one flown least
    relabelled = dagger | {"label": np.full_like(dagger["label"], label)}
    np.savez(cache / f"{demos.cache_key(CONFIG, SETTINGS, 2, 0, SHIPPED)}.npz", **relabelled)
    flags = tiny_trainer | dict(
        runs_dir=str(cache.parent),
        dagger_policy=(SHIPPED,),
        dagger_episodes=2,
        demo_share=0.5,
        teacher_share=0.0,
        learning_rate=3e-3,
    )
    flags |= dict(total_steps=16 * 200, log_every=50, epsilon_start=0.0, epsilon_end=0.0)
    args = make_args(**flags)
    check_args(args)
    start, chunk, network = compile_train(args, jax.devices()[:1], donate=False)
    configs = stack([CONFIG])
    runner = start(configs, jax.random.PRNGKey(0)[None])
    for _ in range(4):
        runner, _ = chunk(configs, runner)
    params = jax.tree.map(lambda x: x[0], runner.params)
    greedy = np.asarray(network.apply(params, runner.demos.obs[0]).mean(-1).argmax(-1))
    flown = np.asarray(runner.demos.action[0])
    assert np.mean(greedy == label) > 0.9 > np.mean(flown == label)
