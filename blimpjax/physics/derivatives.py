"""Static aerodynamic derivatives of the model, for comparison with the reference simulator.

`static_derivatives(params, airspeed_mps)` flies the blimp's force functions at a small angle
of attack (no rotation) and returns, per unit dynamic pressure q = 1/2 rho V^2:

- `normal_force_slope_m2`: d(normal force)/d(alpha) of the hull (lift segments + cross-flow),
  in q N/rad; the reference's two lift segments give 2 x 1.57 x 3.125 = 9.8.
- `pitch_moment_slope_m3`: d(pitch moment about the CV)/d(alpha) of the hull, Kirchhoff Munk
  moment included (+ = destabilising, nose up for nose up); the reference gives
  1.57 x 3.125 x (2.0 - 0.3) = 8.34.
- `fin_pitch_moment_slope_m3`: the same for the four fins at zero deflection (stabilising < 0).
- `drag_area_m2`: zero-incidence drag area of the whole blimp (hull + fins), D / q.
- `pendulum_stiffness_nm_per_rad`: m g z_G of the weighed mass, the restoring moment per rad.

Slopes are central differences at +-`alpha_rad` (default 1 deg): the quadratic cross-flow term
adds almost nothing there, as it should for a derivative.
"""

from __future__ import annotations

import jax.numpy as jnp

from blimpjax.physics.atmosphere import isa
from blimpjax.physics.dynamics import coriolis, mass_properties
from blimpjax.physics.forces import actuator_forces, hull_forces
from blimpjax.physics.params import BlimpParams


def _hull_and_fins(params: BlimpParams, rho_air, airspeed_mps: float, alpha_rad: float):
    """Body force and moment of the hull (with the Munk moment) and of the fins, at incidence alpha."""
    v_r = jnp.array([airspeed_mps * jnp.cos(alpha_rad), 0.0, airspeed_mps * jnp.sin(alpha_rad)], jnp.float32)
    w = jnp.zeros(3, jnp.float32)
    mp = mass_properties(params, rho_air)
    hull_f, hull_m = hull_forces(params, rho_air, v_r, w)
    _, munk_m = coriolis(mp, v_r, w, v_r, params.munk_moment_factor)
    fins_f, fins_m = actuator_forces(params, rho_air, jnp.zeros(8, jnp.float32), v_r, w)
    return hull_f, hull_m - munk_m, fins_f, fins_m


def static_derivatives(
    params: BlimpParams | None = None,
    airspeed_mps: float = 6.0,
    altitude_m: float = 50.0,
    alpha_rad: float = 0.0174533,
) -> dict[str, float]:
    """Hull and fin slopes per unit dynamic pressure, drag area and pendulum stiffness (see module doc)."""
    params = BlimpParams() if params is None else params
    rho_air, _ = isa(jnp.float32(altitude_m), params.temperature_offset)
    q = 0.5 * rho_air * airspeed_mps**2
    hull_up, hull_m_up, _, fins_m_up = _hull_and_fins(params, rho_air, airspeed_mps, alpha_rad)
    hull_dn, hull_m_dn, _, fins_m_dn = _hull_and_fins(params, rho_air, airspeed_mps, -alpha_rad)
    hull_0, _, fins_0, _ = _hull_and_fins(params, rho_air, airspeed_mps, 0.0)
    # Normal force along body -z for positive alpha (the air comes from below): - dZ/dalpha.
    normal_slope = -(hull_up[2] - hull_dn[2]) / (2.0 * alpha_rad) / q
    moment_slope = (hull_m_up[1] - hull_m_dn[1]) / (2.0 * alpha_rad) / q
    fin_moment_slope = (fins_m_up[1] - fins_m_dn[1]) / (2.0 * alpha_rad) / q
    drag_area = -(hull_0[0] + fins_0[0]) / q
    weighed_kg = params.structure_mass_kg + params.trim_mass
    z_g = (
        params.structure_mass_kg * params.cg_body_m[2] + params.trim_mass * params.trim_position_m[2]
    ) / weighed_kg
    return {
        "normal_force_slope_m2": float(normal_slope),
        "pitch_moment_slope_m3": float(moment_slope),
        "fin_pitch_moment_slope_m3": float(fin_moment_slope),
        "drag_area_m2": float(drag_area),
        "pendulum_stiffness_nm_per_rad": float(weighed_kg * params.gravity_mps2 * z_g),
    }
