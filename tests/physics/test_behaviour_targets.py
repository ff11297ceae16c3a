"""The model's behaviour targets (`docs/physics.md`, "Behaviour targets"), one test each.

The flights are `eval.score.physics`'s: every scenario (and the elevator grid of the level-trim
search) runs in one vmapped, jitted 300 s rollout, compiled once for the module, and
`eval.score.physics.measure` turns them into the numbers that `docs/physics.md` reports. Target 10
(static derivatives) is in `test_forces.py`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import pytest

from blimpjax import BlimpParams, rest_state, step
from blimpjax.envs.config import full_config
from eval.score import physics

DT = physics.DT


@pytest.fixture(scope="module")
def measured() -> dict[str, float]:
    return physics.measure(physics.fly(physics.scenarios()))


def test_1_idle_nominal_blimp_stays_level_and_drifts_up_slowly(measured):
    assert measured["1_idle_max_pitch_deg"] < 2.0
    assert measured["1_idle_max_roll_deg"] < 2.0
    assert 0.0 < measured["1_idle_climb_at_60s_mps"] < 1.0  # 0.1 kg light: up, slowly


def test_2_idle_blimp_at_80_percent_buoyancy_loses_altitude_at_half_to_4_mps(measured):
    assert 0.5 <= measured["2_sink_b0.8_mps"] <= 4.0
    assert measured["2_sink_b0.7_mps"] > measured["2_sink_b0.8_mps"]  # lower beta sinks faster


def test_3_cruise_airspeed_at_the_paper_cap_and_at_full_throttle(measured):
    assert 5.0 <= measured["3_cruise_airspeed_mps"] <= 8.0
    assert 8.0 <= measured["3_full_throttle_airspeed_mps"] <= 14.0


def test_4_neutral_idle_blimp_drifts_with_the_wind_from_any_direction(measured):
    assert measured["4_wind_drift_worst_relative_error"] <= 0.2


def test_5_trim_mass_pitches_the_nose(measured):
    assert -10.0 <= measured["5_trim_+250g_pitch_deg"] <= -2.0
    assert 2.0 <= measured["5_trim_-250g_pitch_deg"] <= 10.0


def test_6_full_nose_left_at_level_trim_turns_left(measured):
    heading = measured["6_turn_heading_change_60s_deg"]
    # NED yaw decreasing = turning left
    assert heading <= -90.0, f"heading change in 60 s: {heading:+.1f} deg, wanted <= -90 deg (left)"


def test_6_full_nose_left_at_level_trim_holds_altitude_within_15_m(measured):
    # The rudders slow the blimp to ~2 m/s, where the cruise trim no longer holds it down.
    change = measured["6_turn_altitude_change_60s_m"]
    assert change < 15.0, f"altitude change over the 60 s turn: {change:.2f} m, wanted < 15 m"


def test_7_low_buoyancy_is_held_by_a_constant_full_preset_command(measured):
    # eval.score.physics.LOW_BUOYANCY_HOLD: 85 % thrust, servo 0.8 (72 deg up), elevator -0.5.
    assert measured["7_b0.9_hold_max_altitude_error_m"] <= 5.0
    assert measured["7_b0.9_hold_max_pitch_deg"] < 45.0


# The nose-down elevator settings flown at cruise from 100 m (f0 = f1), by their `measure` prefix.
NOSE_DOWN = {"9_dive": -1.0, "9_stall_dive": -physics.FLAP_STALL}


def test_9_the_strongest_nose_down_elevator_descends_at_0_9_mps(measured):
    sink = {f: measured[f"{prefix}_sink_20_80s_mps"] for prefix, f in NOSE_DOWN.items()}
    strongest = max(sink, key=sink.get)
    assert sink[strongest] >= 0.9, (
        f"strongest nose-down elevator (f = {strongest:+.2f}): mean sink 20-80 s {sink[strongest]:.3f} m/s, "
        f"wanted >= 0.9 m/s (all: {sink})"
    )


def test_9_the_dive_is_a_glide_not_a_porpoise(measured):
    for prefix, f in NOSE_DOWN.items():
        span = measured[f"{prefix}_pitch_span_30_80s_deg"]
        assert span < 20.0, f"nose-down f = {f:+.2f}: pitch span 30-80 s {span:.2f} deg, wanted < 20 deg"


def test_9_flap_at_its_stall_angle_descends_faster_than_full_deflection(measured):
    # Past its stall a flap loses lift and gains drag.
    stall, full = measured["9_stall_dive_sink_20_80s_mps"], measured["9_dive_sink_20_80s_mps"]
    assert stall > full > 0.0, (
        f"mean sink 20-80 s: {stall:.3f} m/s at the flap's stall, {full:.3f} m/s at f = -1"
    )


def test_9_full_nose_up_climbs_at_1_mps(measured):
    climb = measured["9_climb_20_80s_mps"]
    assert climb >= 1.0, f"full nose-up from 50 m: mean climb 20-80 s {climb:.3f} m/s, wanted >= 1 m/s"


def test_9_level_flight_can_be_trimmed(measured):
    trim = measured["9_level_trim_elevator"]
    excursion, drift = measured["9_level_max_excursion_m"], measured["9_level_drift_60_120s_m"]
    assert excursion <= 15.0, (
        f"level trim (f = {trim:+.3f}): excursion {excursion:.2f} m in 120 s, wanted <= 15 m"
    )
    assert drift < 3.0, f"level trim (f = {trim:+.3f}): altitude change 60-120 s {drift:.2f} m, wanted < 3 m"


@pytest.mark.parametrize(
    "n, ticks",
    # target 8 asks 4096 blimps for 10,000 ticks (4 min here): the slow set; the default run flies a
    # quarter of the blimps for 300 ticks
    [(1024, 300), pytest.param(4096, 10_000, marks=pytest.mark.slow)],
)
@pytest.mark.parametrize("integrator", ["rk4", "rk2"])
def test_8_random_commands_on_randomised_blimps_stay_finite(n, ticks, integrator):
    hold = 50
    cfg = full_config()
    key = jax.random.PRNGKey(0)
    k = jax.random.split(key, 8)

    def uniform(k_i, pair, shape=(n,)):
        return jax.random.uniform(k_i, shape, minval=pair[0], maxval=pair[1])

    direction = jax.random.uniform(k[0], (n,), minval=-jnp.pi, maxval=jnp.pi)
    speed = uniform(k[1], cfg.wind_speed_range_mps)
    params = jax.vmap(
        lambda b, t, dtemp, w, turb, kt: BlimpParams().replace(
            buoyancy=b, trim_mass=t, temperature_offset=dtemp, wind=w, turbulence=turb, motor_constant=kt
        )
    )(
        uniform(k[2], cfg.buoyancy_range),
        uniform(k[3], cfg.trim_mass_range_kg),
        uniform(k[4], cfg.temperature_offset_range_k),
        jnp.stack([speed * jnp.cos(direction), speed * jnp.sin(direction), jnp.zeros(n)], -1),
        uniform(k[5], cfg.turbulence_range_mps),
        uniform(k[6], cfg.motor_constant_range),
    )
    states = jax.vmap(lambda z: rest_state(jnp.stack([0.0, 0.0, z])))(-uniform(k[7], (20.0, 300.0)))
    vstep = jax.vmap(functools.partial(step, integrator=integrator), in_axes=(0, 0, 0, None, 0))

    @jax.jit
    def run(states, key):
        def hold_block(states, key):
            k_cmd, k_gust = jax.random.split(key)
            command = jax.random.uniform(k_cmd, (n, 8), minval=-1.0, maxval=1.0)
            gusts = jax.random.normal(k_gust, (hold, n, 3))
            states = jax.lax.scan(lambda s, g: (vstep(params, s, command, DT, g), None), states, gusts)[0]
            return states, None

        return jax.lax.scan(hold_block, states, jax.random.split(key, ticks // hold))[0]

    final = run(states, jax.random.PRNGKey(1))
    leaves = jax.tree.leaves(final)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    norms = jnp.linalg.norm(final.quaternion, axis=-1)
    assert float(jnp.max(jnp.abs(norms - 1.0))) < 1e-4
