"""The reward check (eval.score.reward_check) and the task reward's terms: the time to go and its
potential shaping, each against a value computed by hand; a check's returns equal the env's own; the
task reward ranks the teacher above the PID and the lazy PID where the main job's old reward ("ours")
does not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax.control.controllers import OwnAltitude, PIDController
from blimpjax.control.teacher import TeacherController
from blimpjax.envs.blimp import reward_terms
from blimpjax.envs.config import EnvConfig, make_config
from blimpjax.envs.time_to_go import Speeds, time_to_go_s
from blimpjax.physics.dynamics import rest_state
from blimpjax.physics.params import BlimpParams, neutral_structure_mass
from eval.score import reward_check

EPISODES = 8


def _blimp(altitude_m: float, forward_mps: float = 0.0):
    blimp = rest_state(jnp.array([0.0, 0.0, -altitude_m]), 0.0)
    return blimp.replace(velocity_body=jnp.array([forward_mps, 0.0, 0.0]))


def test_time_to_go_planar_is_distance_over_cruise_times_the_share_outside():
    # a target 40 m ahead at the blimp's altitude: 40 / 4 m/s = 10 s, of which (40 - 10) / 40 lies outside
    ttg, share = time_to_go_s(_blimp(100.0), BlimpParams(), jnp.array([40.0, 0.0, -100.0]), 10.0)
    assert float(ttg) == pytest.approx(7.5, rel=1e-5) and float(share) == 1.0
    inside, share = time_to_go_s(_blimp(100.0), BlimpParams(), jnp.array([6.0, 0.0, -100.0]), 10.0)
    assert float(inside) == 0.0 and float(share) == pytest.approx(0.6)


def test_time_to_go_against_the_drift_adds_the_spin_up():
    light = BlimpParams(buoyancy=1.05)
    assert float(neutral_structure_mass(light, 100.0)) > float(light.structure_mass_kg)
    below = jnp.array([0.0, 0.0, -50.0])  # 50 m straight down: against a light blimp's drift
    # at rest: 50 / 0.9 m/s + 60 s, times (50 - 10) / 50 outside
    ttg, _ = time_to_go_s(_blimp(100.0), light, below, 10.0)
    assert float(ttg) == pytest.approx((50.0 / 0.9 + 60.0) * 0.8, rel=1e-5)
    # at half the cruise speed, half the spin-up
    ttg, _ = time_to_go_s(_blimp(100.0, 2.0), light, below, 10.0)
    assert float(ttg) == pytest.approx((50.0 / 0.9 + 30.0) * 0.8, rel=1e-5)
    # climbing to a target above a light blimp goes with the drift: 50 / 1.5 m/s, no spin-up
    ttg, _ = time_to_go_s(_blimp(100.0), light, jnp.array([0.0, 0.0, -150.0]), 10.0, Speeds())
    assert float(ttg) == pytest.approx(50.0 / 1.5 * 0.8, rel=1e-5)


def test_the_shaping_term_is_gamma_phi_next_minus_phi():
    config = EnvConfig(w_time_to_go=0.1, shaping_gamma=0.99, w_success=0.0, w_track=0.0, w_act=0.0)
    config = config.replace(w_progress=0.0)
    terms = reward_terms(
        config, jnp.zeros(10), jnp.float32(50.0), jnp.zeros(8), 0.0, False, 0.0, 0.0, (20.0, 19.5)
    )
    # phi = -0.1 * time to go: 0.99 * (-1.95) - (-2.0) = 0.0695
    assert float(terms["reward_time_to_go"]) == pytest.approx(20.0 - 0.99 * 19.5)
    assert float(terms["reward"]) == pytest.approx(0.1 * (20.0 - 0.99 * 19.5), rel=1e-5)
    # outside the clip: a large potential step is paid whole
    big = reward_terms(
        config, jnp.zeros(10), jnp.float32(50.0), jnp.zeros(8), 0.0, False, 0.0, 0.0, (100.0, 0.0)
    )
    assert float(big["reward"]) == pytest.approx(10.0)


def test_the_task_reward_pays_time_inside_the_altitude_near_the_target_and_charges_a_crash():
    config = make_config("paper", reward="task")
    obs, command = jnp.full(10, 0.5), jnp.full(8, 0.3)
    # inside, 3 m above the target and 3 m from it: 1 + 0.5 exp(-(3 / 2)^2) exp(-(3 / 10)^2); no tracking,
    # action or progress
    inside = reward_terms(config, obs, jnp.float32(5.0), command, 2.0, False, 3.0, 3.0)
    assert float(inside["reward"]) == pytest.approx(1.0 + 0.5 * np.exp(-2.25) * np.exp(-0.09), rel=1e-5)
    at_target = reward_terms(config, obs, jnp.float32(0.0), command, 2.0, False, 0.0, 0.0)
    assert float(at_target["reward"]) == pytest.approx(1.5)
    # at the target's altitude 40 m from it: exp(-16), nothing; 8 m off the altitude inside: exp(-16) too
    far = reward_terms(config, obs, jnp.float32(40.0), command, 2.0, False, 0.0, 40.0)
    assert float(far["reward"]) == pytest.approx(0.0, abs=1e-6)
    rim = reward_terms(config, obs, jnp.float32(9.0), command, 2.0, False, 8.0, 4.0)
    assert float(rim["reward"]) == pytest.approx(1.0, abs=1e-6)
    crash = reward_terms(config, obs, jnp.float32(50.0), jnp.zeros(8), 0.0, True, 3.0, 50.0)
    assert float(crash["reward"]) == pytest.approx(-50.0)
    assert float(make_config("paper", reward="paper").w_time_to_go) == 0.0
    assert float(make_config("paper", reward="paper").w_altitude_hold) == 0.0


def _flight(enter: int, leave: int, altitude_error_m: float, steps: int = 400) -> dict[str, np.ndarray]:
    """One recorded episode (reward_replay's record) inside the sphere from step `enter` to `leave`, at
    `altitude_error_m` and 2 m from the target's point there, 30 m out before and after; no time to go."""
    inside = (np.arange(steps) >= enter) & (np.arange(steps) < leave)
    distance = np.where(inside, np.hypot(2.0, altitude_error_m), 30.0).astype(np.float32)
    zeros = np.zeros((1, steps), np.float32)
    return {
        "obs": np.zeros((1, steps, 10), np.float32),
        "command": np.zeros((1, steps, 8), np.float32),
        "distance_m": distance[None],
        "altitude_error_m": np.where(inside, altitude_error_m, 0.0).astype(np.float32)[None],
        "planar_m": np.where(inside, 2.0, 30.0).astype(np.float32)[None],
        "crashed": zeros,
        "time_to_go_s": zeros,
        "inside": inside.astype(np.float32)[None],
        "alive": zeros + 1.0,
        "start_distance_m": np.full(1, 30.0, np.float32),
        "start_time_to_go_s": np.zeros(1, np.float32),
    }


def test_the_task_reward_ranks_holding_the_target_above_entering_sooner_at_the_rim():
    """Inside from step 100 to 340, 8 m off the altitude (held 50 % of the last minute), against inside from
    step 130 to the end at the target's altitude (held 100 %). Time inside alone, discounted, ranks the
    early rim first (84.8 against 77.2 at 0.995); the altitude term pays the hold 0.5 exp(-(2 / 10)^2)
    x 77.2 more."""
    flown = {"rim": _flight(100, 340, 8.0), "hold": _flight(130, 400, 0.0)}
    config = make_config("paper", reward="task")
    rows = {r["controller"]: r for r in _rows(config, flown)}
    assert rows["hold"]["held_rate"] > rows["rim"]["held_rate"]
    task = {name: r["return_discounted"] for name, r in rows.items()}
    old = {r["controller"]: r["return_discounted"] for r in _rows(config.replace(w_altitude_hold=0.0), flown)}
    assert old["rim"] == pytest.approx((0.995**100 - 0.995**340) / 0.005, rel=1e-3)
    assert old["hold"] == pytest.approx((0.995**130 - 0.995**400) / 0.005, rel=1e-3)
    assert old["rim"] > old["hold"]
    assert task["hold"] == pytest.approx((1.0 + 0.5 * np.exp(-0.04)) * old["hold"], rel=1e-3)
    assert task["hold"] > task["rim"]


@pytest.fixture(scope="module")
def flights():
    """The teacher, the PID and the lazy PID on the same 8 episodes, flown under the task reward."""
    config = make_config("paper", reward="task")
    key = jax.random.PRNGKey(10_000)
    controllers = {
        "teacher": TeacherController(config),
        "pid": PIDController(config),
        "lazy-pid": OwnAltitude(PIDController(config), "lazy-pid"),
    }
    return config, {name: reward_check.fly(c, config, key, EPISODES) for name, c in controllers.items()}


def test_the_check_recomputes_the_envs_own_rewards(flights):
    config, flown = flights
    for flight in flown.values():
        np.testing.assert_allclose(
            reward_check.step_rewards(config, flight), flight["reward"] * flight["alive"], atol=2e-5
        )


def test_the_lazy_pid_flies_at_its_own_altitude(flights):
    _, flown = flights

    def altitude_change_m(flight):  # how far each episode's altitude moved from its start, at the end
        last = flight["alive"].sum(1).astype(int) - 1
        error = flight["altitude_error_m"]
        return np.abs(error[np.arange(len(error)), last] - error[:, 0])

    lazy, pid = altitude_change_m(flown["lazy-pid"]), altitude_change_m(flown["pid"])
    assert np.all(lazy < 15.0) and np.mean(pid) > 3 * np.mean(lazy)


def _rows(config, flown, gamma=0.995):
    return [
        {
            "controller": name,
            **reward_check.task_measures(config, f),
            **reward_check.returns(config, f, gamma),
        }
        for name, f in flown.items()
    ]


def test_the_task_reward_ranks_as_the_task_and_ours_does_not(flights):
    _, flown = flights
    task = _rows(make_config("paper", reward="task"), flown)
    ours = _rows(make_config("paper", reward="ours"), flown)
    by = {r["controller"]: r for r in task}
    assert by["teacher"]["success_rate"] > by["lazy-pid"]["success_rate"]
    assert reward_check.violations(task, "return_discounted") == []
    assert reward_check.violations(ours, "return_discounted") != []


def test_the_main_jobs_default_reward_passes_the_check(flights):
    """The reward `python -m train.qrdqn` trains with when no flag is given, at its own discount; and why
    train.ppo keeps `ours`: at its 0.97 the task reward ties the teacher and the PID."""
    from train.common import sweep
    from train.qrdqn.config import make_args

    _, flown = flights
    args = make_args()
    config = sweep.env_configs(args.env)[0]
    assert args.env.reward == "task" and float(config.shaping_gamma) == args.algo.gamma
    assert reward_check.violations(_rows(config, flown, args.algo.gamma), "return_discounted") == []

    def lead(gamma):  # the teacher's return over the PID's
        by = {
            r["controller"]: r["return_discounted"]
            for r in _rows(config.replace(shaping_gamma=gamma), flown, gamma)
        }
        return by["teacher"] - by["pid"]

    # measured: 4.2 at 0.995, 0.00 at 0.97 (a 33 s horizon: an arrival after 100 s weighs 0.2 %)
    assert lead(0.995) > 2.0 and abs(lead(0.97)) < 0.05 * lead(0.995)


def test_the_main_jobs_reward_ranks_the_agents_against_their_teacher_as_the_task():
    """The pair the altitude term settles, on the check's 200 episodes: the agent of `edf1e6a`
    (`docs/eval/main-qrdqn-edf1e6a.npz`) reaches and holds less than its teacher `teacher-sphere` (97.5 % and
    11.6 % against 98.5 % and 12.8 %) but, entering the sphere sooner, returned more under time inside alone
    (the term off); under the task reward it returns less. The shipped agent is held to the same rule."""
    from eval.score.tasks import make_controllers

    config = make_config("paper", reward="task")
    names = ("teacher-sphere", "docs/eval/main-qrdqn-edf1e6a.npz", "checkpoints/main-qrdqn/policy.npz")
    flights = {
        c.name: reward_check.fly(c, c.config, jax.random.PRNGKey(10_000), 200)
        for c in make_controllers(names, noise=True)
    }

    task = _rows(config, flights)
    by = {r["controller"]: r for r in task}
    teacher, old = by["teacher-sphere"], by["main-qrdqn-edf1e6a"]
    assert teacher["success_rate"] > old["success_rate"] and teacher["held_rate"] > old["held_rate"]
    assert reward_check.violations(task, "return_discounted") == []
    inside_only = {r["controller"]: r for r in _rows(config.replace(w_altitude_hold=0.0), flights)}
    assert (
        inside_only["main-qrdqn-edf1e6a"]["return_discounted"]
        > inside_only["teacher-sphere"]["return_discounted"]
    )
