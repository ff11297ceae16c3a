"""The aerodynamic force terms against hand-computed cases (docs/physics.md, "Forces").

Each case switches off every other term, so the numbers follow from the formulas alone:
q = 1/2 rho V^2, a lift segment's force c(alpha) q S with c = slope * alpha up to the 22 deg
stall and falling linearly to 0 at 90 deg, drag c_D q S with c_D linear in |alpha|.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from blimpjax import BlimpParams
from blimpjax.envs.config import PAPER_SERVO, paper_config
from blimpjax.physics.derivatives import static_derivatives
from blimpjax.physics.forces import (
    actuator_forces,
    atan2,
    drag_coefficient,
    hull_forces,
    lift_coefficient,
    surface_force,
)

RHO = 1.2
STALL = math.radians(22.0)
HULL_ONLY_LIFT = dict(hull_axial_cd=0.0, hull_crossflow_cd=0.0, roll_damping=0.0, pitch_yaw_damping=0.0)


def test_atan2_is_as_accurate_as_jnp_in_every_quadrant():
    """The vectorisable atan2 of the lift segments against float64 numpy: every quadrant, the
    axes, magnitudes 1e-6 to 1e3, and (0, 0)."""
    rng = np.random.default_rng(0)
    y, x = (rng.normal(size=200_000) * 10.0 ** rng.uniform(-6, 3, 200_000) for _ in range(2))
    y, x = np.concatenate([y, [0.0, 0.0, 1.0, -1.0, 0.0]]), np.concatenate([x, [0.0, -1.0, 0.0, 0.0, 2.0]])
    y, x = y.astype(np.float32), x.astype(np.float32)
    reference = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    ours = np.asarray(atan2(jnp.asarray(y), jnp.asarray(x)), np.float64)
    assert np.abs(ours - reference).max() < 4e-7  # jnp.arctan2's own error here is 2.4e-7
    assert np.abs(ours - np.asarray(jnp.arctan2(y, x), np.float64)).max() < 5e-7


def test_lift_curve_is_linear_to_the_stall_then_falls_to_zero_at_90_deg():
    slope = 3.125
    alphas = np.radians([-90.0, -56.0, -22.0, -10.0, 0.0, 10.0, 22.0, 56.0, 90.0, 120.0])
    c = np.asarray(lift_coefficient(jnp.asarray(alphas, jnp.float32), slope, STALL))
    peak = slope * STALL  # 1.2, the reference's cl1
    expected = [
        0.0,
        -peak * 34 / 68,
        -peak,
        -slope * math.radians(10),
        0.0,
        slope * math.radians(10),
        peak,
        peak * 34 / 68,
        0.0,
        0.0,
    ]
    np.testing.assert_allclose(c, expected, atol=1e-5)


def test_drag_curve_is_linear_in_the_angle_between_its_three_points():
    alphas = np.radians([0.0, -11.0, 22.0, 56.0, -90.0, 100.0])
    cd = np.asarray(drag_coefficient(jnp.asarray(alphas, jnp.float32), 0.075, 0.6375, 1.2, STALL))
    mid = 0.075 + (0.6375 - 0.075) * 0.5
    np.testing.assert_allclose(cd, [0.075, mid, 0.6375, (0.6375 + 1.2) / 2, 1.2, 1.2], atol=1e-5)


@pytest.mark.parametrize("alpha_deg, c_n", [(10.0, 3.125 * math.radians(10.0)), (56.0, 1.2 * 0.5)])
def test_hull_lift_segments_at_a_known_incidence(alpha_deg, c_n):
    """6 m/s at alpha (air from below): each 1.57 m^2 segment pushes c_n q S up; the moment is
    (2.0 - 0.3) m times that, nose up (destabilising)."""
    params = BlimpParams(**HULL_ONLY_LIFT)
    speed, alpha = 6.0, math.radians(alpha_deg)
    v_r = jnp.array([speed * math.cos(alpha), 0.0, speed * math.sin(alpha)], jnp.float32)
    force, moment = hull_forces(params, RHO, v_r, jnp.zeros(3))
    per_segment = c_n * 0.5 * RHO * speed**2 * 1.57
    np.testing.assert_allclose(np.asarray(force), [0.0, 0.0, -2 * per_segment], rtol=2e-4, atol=1e-4)
    np.testing.assert_allclose(
        np.asarray(moment), [0.0, (2.0 - 0.3) * per_segment, 0.0], rtol=2e-4, atol=1e-4
    )


def test_hull_lift_is_radially_symmetric():
    """The same incidence in sideslip gives the same force sideways and the yaw moment of the pitch one."""
    params = BlimpParams(**HULL_ONLY_LIFT)
    pitch_f, pitch_m = hull_forces(params, RHO, jnp.array([5.0, 0.0, 1.0]), jnp.zeros(3))
    yaw_f, yaw_m = hull_forces(params, RHO, jnp.array([5.0, 1.0, 0.0]), jnp.zeros(3))
    np.testing.assert_allclose(float(yaw_f[1]), float(pitch_f[2]), rtol=1e-5)
    # FRD: nose right for air from the right
    np.testing.assert_allclose(float(yaw_m[2]), -float(pitch_m[1]), rtol=1e-5)


def test_a_flap_past_stall_keeps_part_of_its_lift():
    """A flap at 45 deg in axial flow: alpha_eff = -45 deg, 23 deg past the stall, so
    c_L = 2.0 * (90 - 45) / (90 - 22) (not the stall's 2.0, not clipped) and c_D at 45 deg."""
    speed, delta = 6.0, math.radians(45.0)
    slope = 2.0 / STALL
    axial, normal = surface_force(
        RHO, jnp.float32(speed), jnp.float32(0.0), jnp.float32(delta), 0.16, slope, STALL, 0.0, 0.6, 1.2
    )
    q_s = 0.5 * RHO * speed**2 * 0.16
    c_l = 2.0 * 45.0 / 68.0
    c_d = 0.6 + 0.6 * 23.0 / 68.0
    # a positive deflection pushes along +normal
    np.testing.assert_allclose(float(normal), c_l * q_s, rtol=1e-4)
    np.testing.assert_allclose(float(axial), -c_d * q_s, rtol=1e-4)


def test_full_elevator_moment_from_the_flaps_at_their_hinge():
    """f0 = f1 = +1 in axial flow: two flaps past stall at the hinge x = -1.78 m push the tail down
    (nose up); the fixed parts see no incidence and add only their zero-lift drag."""
    params = BlimpParams()
    speed = 6.0
    command = jnp.zeros(8).at[4].set(1.0).at[5].set(1.0)
    force, moment = actuator_forces(params, RHO, command, jnp.array([speed, 0.0, 0.0]), jnp.zeros(3))
    q_s = 0.5 * RHO * speed**2 * 0.16
    flap_normal = 2.0 * 45.0 / 68.0 * q_s
    # two deflected flaps, four fixed parts
    drag = 2 * (0.6 + 0.6 * 23.0 / 68.0) * q_s + 4 * 0.075 * q_s
    np.testing.assert_allclose(float(force[2]), 2 * flap_normal, rtol=1e-4)
    np.testing.assert_allclose(float(force[0]), -drag, rtol=1e-4)
    np.testing.assert_allclose(float(moment[1]), 2 * 1.78 * flap_normal, rtol=1e-4)


def test_static_derivatives_match_the_reference_simulator():
    """Target 10: normal-force and pitch-moment slopes within 20 % of 9.8 q and 8.34 q (Munk
    moment included), drag area 0.15-0.20 m^2, pendulum stiffness 33-38 N m/rad, at 4-8 m/s."""
    for speed in (4.0, 6.0, 8.0):
        d = static_derivatives(airspeed_mps=speed)
        assert abs(d["normal_force_slope_m2"] / 9.8 - 1.0) <= 0.2
        assert abs(d["pitch_moment_slope_m3"] / 8.34 - 1.0) <= 0.2
        assert 0.15 <= d["drag_area_m2"] <= 0.20
        assert 33.0 <= d["pendulum_stiffness_nm_per_rad"] <= 38.0


def test_the_full_kirchhoff_munk_moment_would_count_the_hull_moment_twice():
    d = static_derivatives(BlimpParams(munk_moment_factor=1.0), airspeed_mps=6.0)
    assert d["pitch_moment_slope_m3"] > 1.2 * 8.34


def test_paper_preset_points_the_thrust_10_deg_below_the_x_axis():
    config = paper_config()
    np.testing.assert_allclose(np.asarray(config.servo_range), [PAPER_SERVO, PAPER_SERVO])
    command = jnp.zeros(8).at[0].set(1.0).at[3].set(PAPER_SERVO)
    force, _ = actuator_forces(BlimpParams(), RHO, command, jnp.zeros(3), jnp.zeros(3))
    tilt_deg = math.degrees(math.atan2(float(force[2]), float(force[0])))  # FRD: + z is down
    assert tilt_deg == pytest.approx(10.0, abs=1e-3)
