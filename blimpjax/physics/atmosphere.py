"""ISA troposphere with a temperature offset (model spec, 'Atmosphere')."""

from __future__ import annotations

import jax
import jax.numpy as jnp

SEA_LEVEL_TEMPERATURE_K = 288.15
SEA_LEVEL_PRESSURE_PA = 101325.0
LAPSE_RATE_K_PER_M = 0.0065
PRESSURE_EXPONENT = 5.2559
GAS_CONSTANT_AIR = 287.05  # J / (kg K)
GAS_CONSTANT_HELIUM = 2077.1  # J / (kg K)


def isa(
    altitude_m: jax.Array | float, temperature_offset_k: jax.Array | float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Air and helium densities (kg/m^3) at `altitude_m` above sea level.

    Pressure follows the standard atmosphere; the offset warms or cools the air (and the gas,
    which is at ambient temperature), so warm air means less lift, as on a real envelope.
    """
    # Clip keeps the power's base positive for any state the integrator may visit.
    h = jnp.clip(altitude_m, -500.0, 11000.0)
    temperature_k = SEA_LEVEL_TEMPERATURE_K + temperature_offset_k - LAPSE_RATE_K_PER_M * h
    pressure_pa = (
        SEA_LEVEL_PRESSURE_PA * (1.0 - LAPSE_RATE_K_PER_M * h / SEA_LEVEL_TEMPERATURE_K) ** PRESSURE_EXPONENT
    )
    rho_air = pressure_pa / (GAS_CONSTANT_AIR * temperature_k)
    rho_helium = pressure_pa / (GAS_CONSTANT_HELIUM * temperature_k)
    return rho_air, rho_helium
