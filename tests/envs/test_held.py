"""The "held" metric: the share of an episode's last `held_window_s` inside the success radius,
the same in the env's metrics, the trainers' evaluation and metrics.csv."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams, EnvConfig
from blimpjax.envs.blimp import BlimpEnv, held_window_steps, idle_command
from blimpjax.physics import dynamics
from train.common.evaluate import evaluate_policy

# 8 steps of 0.5 s, the last 2 s (4 steps) counted; no noise, so the blimp at rest stays put.
CONFIG = EnvConfig(
    episode_steps=8, held_window_s=2.0, obs_noise_std=0.0, action_noise_std=0.0, auto_reset=False
)
# Targets: at the blimp (held all along), 50 m away (never), 10.5 m above a blimp that climbs
# into the 10 m radius during the episode (held for part of the window).
TARGETS = jnp.array([[0.0, 0.0, -50.0], [50.0, 0.0, -50.0], [0.0, 0.0, -60.5]])


def test_the_window_in_steps():
    assert held_window_steps(EnvConfig()) == 120  # 60 s of 0.5 s steps
    assert held_window_steps(CONFIG) == 4
    # never longer than the episode
    assert held_window_steps(CONFIG.replace(held_window_s=1000.0)) == 8


@pytest.fixture(scope="module")
def episodes():
    env = BlimpEnv(CONFIG)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0).replace(actuators=idle_command(CONFIG))
    params = BlimpParams().replace(buoyancy=jnp.float32(1.02))  # a slow climb
    start = jax.vmap(lambda t: env.start(jax.random.PRNGKey(0), blimp, params, t))(TARGETS)
    step = jax.jit(jax.vmap(env.step))
    state, inside = start, []
    for _ in range(CONFIG.episode_steps):
        state = step(state, jnp.zeros(len(TARGETS), jnp.int32))
        inside.append(np.asarray(state.metrics["reward_success"]))
    act = lambda obs: jnp.int32(0)  # noqa: E731  (IDLE, as above)
    evaluation = jax.jit(lambda s: evaluate_policy(act, CONFIG, None, len(TARGETS), s))(start)
    return state, np.stack(inside, axis=1), evaluation


def test_held_counts_the_last_window_of_the_episode(episodes):
    state, inside, _ = episodes
    assert np.all(np.asarray(state.done) == 1.0)
    expected = inside[:, -4:].mean(axis=1)
    np.testing.assert_allclose(np.asarray(state.metrics["episode_held"]), expected, atol=1e-6)
    assert expected[0] == 1.0 and expected[1] == 0.0
    assert 0.0 < expected[2] < 1.0, inside[2]  # entered the radius inside the window: held part of it
    assert inside[2, :4].sum() < inside[2, 4:].sum()


def test_the_trainers_evaluation_reports_the_same_held_rate(episodes):
    state, _, evaluation = episodes
    assert float(evaluation["held_rate"]) == pytest.approx(
        float(np.mean(state.metrics["episode_held"])), abs=1e-6
    )
    assert float(evaluation["success_rate"]) == pytest.approx(
        np.mean(np.asarray(state.metrics["episode_reached"]))
    )


def test_the_time_to_reach_is_the_end_of_the_first_step_inside(episodes):
    """`reach_time_s`: the target at the blimp at the first step's end (0.5 s), the one 50 m away never
    (inf), the climbing blimp's at the end of its first step inside the radius, as the env's own flags say."""
    _, inside, evaluation = episodes
    reach_s = np.asarray(evaluation["reach_time_s"])
    first = int(np.argmax(inside[2] > 0))
    assert reach_s[0] == 0.5 and np.isinf(reach_s[1])
    assert first > 0 and reach_s[2] == pytest.approx((first + 1) * 0.5)


def test_result_row_gives_the_median_time_to_reach_per_band():
    from train.common.evaluate import result_row

    inf = np.inf
    metrics = {
        "success_rate": 0.6,
        "reached": np.array([1.0, 1.0, 0.0, 1.0, 0.0]),
        "held": np.zeros(5),
        "target_altitude_m": np.array([10.0, 20.0, 15.0, 60.0, 70.0]),
        "reach_time_s": np.array([100.0, 150.0, inf, 40.0, inf]),
    }
    row = result_row(metrics)
    assert row["median_reach_time_s"] == 100.0  # of 40, 100 and 150: the episodes that reached theirs
    assert row["median_reach_time_by_target_altitude_s"] == {"0-25": 125.0, "50-75": 40.0}
    never = result_row(metrics | {"reached": np.zeros(5), "reach_time_s": np.full(5, inf)})
    assert never["median_reach_time_s"] is None
    assert never["median_reach_time_by_target_altitude_s"] == {"0-25": None, "50-75": None}


def test_the_pid_is_evaluated_like_a_policy_and_eval_success_reports_it(tmp_path, capsys):
    """`evaluate_policy` takes a tick controller (the PID) as it is: its success and held rate are
    those of the same episodes flown with `rollout`; `python -m eval.score.success pid teacher` prints and
    writes them (teacher: the PID in the agent's actions)."""
    import json

    from blimpjax.control.controllers import PIDController
    from blimpjax.envs.rollout import rollout
    from eval.score import success

    env = BlimpEnv(CONFIG)
    blimp = dynamics.rest_state(jnp.array([0.0, 0.0, -50.0]), 0.0).replace(actuators=idle_command(CONFIG))
    start = jax.vmap(lambda t: env.start(jax.random.PRNGKey(0), blimp, BlimpParams(), t))(TARGETS)
    pid = PIDController(CONFIG)
    evaluation = jax.jit(lambda s: evaluate_policy(pid, CONFIG, None, len(TARGETS), s))(start)
    flown = jax.jit(jax.vmap(lambda s: rollout(env, pid, s, CONFIG.episode_steps)[1]["reward_success"]))(
        start
    )
    assert float(evaluation["success_rate"]) == pytest.approx(
        float(np.mean(np.max(np.asarray(flown), axis=1)))
    )
    assert float(evaluation["held_rate"]) == pytest.approx(float(np.mean(np.asarray(flown)[:, -4:])))
    assert float(evaluation["success_rate"]) >= 1 / 3  # the target at the blimp is reached at once

    out = tmp_path / "pid.json"
    assert success.main(["pid", "teacher", "--episodes", "3", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["policy"] for r in rows] == ["pid", "teacher"] and {r["preset"] for r in rows} == {"paper"}
    assert all(0.0 <= r["held_rate"] <= r["success_rate"] <= 1.0 for r in rows)
    printed = capsys.readouterr().out
    assert "pid: success" in printed and "teacher: success" in printed
    assert "median time to reach, by target altitude:" in printed
    assert all("median_reach_time_by_target_altitude_s" in r for r in rows)


def test_eval_success_flies_the_episodes_its_flags_ask_for(tmp_path):
    """--target-altitude-range-m, --target-xy-range-m and --episode-steps replace each preset's
    episodes: targets at the 100 m spawn point are reached at once, and the row records the flags."""
    import json

    from eval.score import success

    out = tmp_path / "here.json"
    flags = "--target-altitude-range-m 100 100 --target-xy-range-m 0 0 --episode-steps 4".split()
    assert success.main(["pid", "--episodes", "3", *flags, "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["success_rate"] == 1.0 and row["episode_steps"] == 4 and row["target_xy_range_m"] == [0.0, 0.0]
