"""Physical parameters of the blimp and the per-episode conditions (the model spec: docs/physics.md).

One source of truth for every number of the physics: `BlimpParams()` is the nominal blimp of
the paper's reference simulator. It is a frozen dataclass and a jax pytree, so a batch of
blimps is the same dataclass with a leading axis on its leaves and domain randomisation is a
`vmap` over it.

Values a user gives are checked here, where the mistake is made: `BlimpParams(buoyancy=-1)` or
a NaN wind raises a `ValueError` naming the field and its allowed range, instead of producing
NaN deep inside a jitted rollout. Traced values (inside `jit`/`vmap`) are not checked, and
neither are the trees jax rebuilds from leaves (a jit's output, a batching rule's flags): those
skip `__init__`, so that returning params from a jit never waits on the device to check them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from blimpjax.physics.validation import check_range, coerce_sequences, is_concrete

# The fin command at which the flaps reach their stall (22 of their 45 deg): the strongest
# elevator or rudder; a larger command gives less lift and more drag (docs/physics.md).
FLAP_STALL_COMMAND = 22.0 / 45.0


def _vec(*values: float) -> jax.Array:
    return jnp.asarray(values, dtype=jnp.float32)


def _f(value: float) -> Any:
    return dataclasses.field(default_factory=lambda: jnp.float32(value))


def _v(*values: float) -> Any:
    return dataclasses.field(default_factory=lambda: _vec(*values))


@dataclasses.dataclass(frozen=True)
class BlimpParams:
    """Geometry, masses, coefficients and limits of one blimp, plus its flight conditions.

    Frames: body FRD with origin at the centre of volume (CV), world NED. SI units throughout;
    the per-episode condition fields keep the short names of the public interface
    (`buoyancy`, `trim_mass`, `temperature_offset`, `wind`, `turbulence`, `motor_constant`).
    """

    # --- per-episode conditions (domain randomisation samples these) ---
    buoyancy: jax.Array = _f(1.0)  # fraction of nominal gas lift (0.8 = 80 %)
    trim_mass: jax.Array = _f(0.0)  # kg at the front of the gondola, + = nose heavy
    temperature_offset: jax.Array = _f(0.0)  # K added to the ISA temperature
    wind: jax.Array = _v(0.0, 0.0, 0.0)  # mean wind, NED, m/s
    turbulence: jax.Array = _f(0.0)  # Dryden gust standard deviation per axis, m/s
    motor_constant: jax.Array = _f(1.0)  # scale on the motors' thrust constants

    # --- envelope (ref sim) ---
    hull_length_m: jax.Array = _f(5.0)
    hull_diameter_m: jax.Array = _f(2.0)
    hull_volume_m3: jax.Array = _f(10.47)

    # --- mass properties ---
    structure_mass_kg: jax.Array = _f(10.90)  # structure + ballast + payload (weighed)
    helium_mass_kg: jax.Array = _f(1.76)  # moves with the hull: inertia only, never weighed
    # CG of the structure mass, FRD from the CV. The ref sim has x = -0.01 m; that trims 1.7 deg
    # nose up and the barely damped swing after release peaks at 3.4 deg, against the spec's
    # "essentially on it" and target 1 (< 2 deg). 5 mm aft halves both.
    cg_body_m: jax.Array = _v(-0.005, 0.0, 0.33)
    inertia_xx: jax.Array = _f(10.7)  # rigid inertia about the CV, kg m^2
    inertia_yy: jax.Array = _f(29.0)
    inertia_zz: jax.Array = _f(25.0)
    inertia_xz: jax.Array = _f(0.0)  # product of inertia sum(m x z)
    trim_position_m: jax.Array = _v(1.21, 0.0, 1.05)  # front of the gondola

    # --- added mass: Lamb's coefficients for a prolate ellipsoid, L/D = 2.5 ---
    added_mass_axial_k1: jax.Array = _f(0.156)
    added_mass_lateral_k2: jax.Array = _f(0.762)
    added_inertia_kprime: jax.Array = _f(0.365)
    # Share of the Kirchhoff (potential-flow) Munk moment (k2 - k1) rho V u w that acts. The hull
    # lift segments below carry the reference simulator's whole hull moment (its forward segment
    # is how the reference models the Munk moment), so a Kirchhoff Munk moment on top would count
    # it twice: 0 here. 1.0 is inviscid theory (docs/physics.md has the derivatives of both).
    munk_moment_factor: jax.Array = _f(0.0)

    # --- hull aerodynamics ---
    # Zero-incidence axial drag: c_D on the frontal area pi D^2 / 4 (ref sim: cw0 = 0.04 on
    # area_body_front 3.14 m^2, i.e. 0.126 m^2); with the fins' fixed parts (4 x 0.075 x 0.16)
    # the whole blimp's drag area is 0.174 m^2.
    hull_axial_cd: jax.Array = _f(0.04)
    parasitic_area_m2: jax.Array = _f(0.0)  # gondola and lines: none in the reference
    # Hull lift (normal force), as the reference models it: radially symmetric lift segments at
    # these stations (ref sim: forward_lift / aft_lift joints at x = +2.0 and -0.3 m), each of
    # area 1.57 m^2 (area_body_lift / 2) with c = 1.2 at the 22 deg stall (3.125 /rad), falling
    # linearly to 0 at 90 deg. Viscous flow over the aft body gives real hulls such a linear
    # normal force (Jones & DeLaurier 1983). As in slender-body theory it acts normal to the hull
    # axis (the reference turns it perpendicular to the airflow and adds a drag that grows
    # linearly with incidence; docs/physics.md says why and what that changes).
    hull_lift_x_m: jax.Array = _v(2.0, -0.3)
    hull_lift_area_m2: jax.Array = _f(1.57)
    hull_lift_slope: jax.Array = _f(1.2 / math.radians(22.0))
    hull_lift_stall_rad: jax.Array = _f(math.radians(22.0))
    hull_crossflow_cd: jax.Array = _f(1.0)
    hull_crossflow_efficiency: jax.Array = _f(0.6)
    # Linear rotational damping (N m s/rad) for what the terms above leave out (skin friction,
    # the gondola, the envelope flexing). The reference has none, and neither do we by default:
    # with the lift segments the released blimp's swing settles without it (target 1 peaks at
    # 1.7 deg; docs/physics.md). Kept as fields for studies.
    roll_damping: jax.Array = _f(0.0)
    pitch_yaw_damping: jax.Array = _f(0.0)

    # --- fins: left, right (horizontal), top, bottom (vertical), each a fixed part and a flap ---
    # (ref sim: description_property.xacro, description_plugin.xacro). Both parts sit 0.83 m off
    # the hull axis; the fixed part's lift segment at x = -1.5 m, the flap's at its hinge, -1.78 m.
    fin_offset_m: jax.Array = _f(0.83)
    fin_fixed_x_m: jax.Array = _f(-1.5)
    fin_flap_x_m: jax.Array = _f(-1.78)
    fin_fixed_area_m2: jax.Array = _f(0.16)
    fin_flap_area_m2: jax.Array = _f(0.16)
    # c_L at the 22 deg stall: 0.6 for the fixed part, 2.0 for the flap (ref sim), per rad:
    fin_fixed_lift_slope: jax.Array = _f(0.6 / math.radians(22.0))
    fin_flap_lift_slope: jax.Array = _f(2.0 / math.radians(22.0))
    # Flap deflection adds to the flap's angle of attack 1:1 (it is the flap's own geometry).
    flap_effectiveness: jax.Array = _f(1.0)
    # (ref sim); c_L then falls linearly to 0 at 90 deg
    fin_stall_rad: jax.Array = _f(math.radians(22.0))
    # Drag coefficients at 0 deg, at the stall and at 90 deg, linear in between (ref sim cw0, cw1,
    # cw2): fixed part 1.2 x area_fin_front / area_fin = 0.075, (0.075 + 1.2) / 2, 1.2; flap 0, 0.6, 1.2.
    fin_fixed_cd0: jax.Array = _f(0.075)
    fin_fixed_cd_stall: jax.Array = _f(0.6375)
    fin_flap_cd0: jax.Array = _f(0.0)
    fin_flap_cd_stall: jax.Array = _f(0.6)
    fin_cd90: jax.Array = _f(1.2)
    fin_max_deflection_rad: jax.Array = _f(math.radians(45.0))  # (ref sim gcs_blimp.py FIN_LIMIT)
    fin_rate_rad_s: jax.Array = _f(2.0)  # (ref sim)

    # --- main motors on the thrust-vectoring stick ---
    motor_position_m: jax.Array = _v(0.92, 0.375, 1.10)  # right motor; the left mirrors y
    motor_max_speed_rad_s: jax.Array = _f(50.0)
    motor_thrust_coeff: jax.Array = _f(3.712e-3)  # N s^2 (ref sim): 9.28 N at full command
    motor_time_constant_s: jax.Array = _f(1.0)  # (ref sim)
    servo_max_rad: jax.Array = _f(math.pi / 2)
    servo_rate_rad_s: jax.Array = _f(2.0)

    # --- tail motor on the bottom fin, thrust along body y ---
    tail_motor_position_m: jax.Array = _v(-1.57, 0.0, 0.86)
    tail_motor_max_thrust_n: jax.Array = _f(1.0)

    # --- environment ---
    gravity_mps2: jax.Array = _f(9.81)

    def __post_init__(self) -> None:
        coerce_sequences(self)
        _validate(self)

    def replace(self, **updates: Any) -> BlimpParams:
        """A copy with `updates` (checked like a new BlimpParams)."""
        return dataclasses.replace(self, **updates)


_FIELDS = tuple(f.name for f in dataclasses.fields(BlimpParams))


def _rebuilt(_: None, leaves: Any) -> BlimpParams:
    """The unflatten of the pytree: fields set directly, without __init__'s checks."""
    params = object.__new__(BlimpParams)
    for name, leaf in zip(_FIELDS, leaves, strict=True):
        object.__setattr__(params, name, leaf)
    return params


jax.tree_util.register_pytree_with_keys(
    BlimpParams,
    lambda p: (tuple((jax.tree_util.GetAttrKey(name), getattr(p, name)) for name in _FIELDS), None),
    _rebuilt,
    lambda p: (tuple(getattr(p, name) for name in _FIELDS), None),
)


# Allowed range of each field a user may set: (low, high), inclusive. Chosen wide enough for
# any sensible study and narrow enough that the model stays physical (and finite).
FIELD_RANGES: dict[str, tuple[float, float]] = {
    "buoyancy": (0.0, 2.0),
    "trim_mass": (-3.0, 3.0),
    "temperature_offset": (-60.0, 60.0),
    "wind": (-30.0, 30.0),
    "turbulence": (0.0, 10.0),
    "motor_constant": (0.0, 5.0),
    "hull_length_m": (0.5, 100.0),
    "hull_diameter_m": (0.1, 30.0),
    "hull_volume_m3": (0.01, 1e5),
    "structure_mass_kg": (0.01, 1e5),
    "helium_mass_kg": (0.0, 1e5),
    "cg_body_m": (-50.0, 50.0),
    "inertia_xx": (1e-3, 1e7),
    "inertia_yy": (1e-3, 1e7),
    "inertia_zz": (1e-3, 1e7),
    "inertia_xz": (-1e6, 1e6),
    "trim_position_m": (-50.0, 50.0),
    "added_mass_axial_k1": (0.0, 1.0),
    "added_mass_lateral_k2": (0.0, 1.0),
    "added_inertia_kprime": (0.0, 1.0),
    "munk_moment_factor": (0.0, 1.0),
    "hull_axial_cd": (0.0, 2.0),
    "parasitic_area_m2": (0.0, 100.0),
    "hull_lift_x_m": (-50.0, 50.0),
    "hull_lift_area_m2": (0.0, 1e4),
    "hull_lift_slope": (0.0, 20.0),
    "hull_lift_stall_rad": (0.01, 1.5),
    "hull_crossflow_cd": (0.0, 5.0),
    "hull_crossflow_efficiency": (0.0, 1.0),
    "roll_damping": (0.0, 1e5),
    "pitch_yaw_damping": (0.0, 1e5),
    "fin_offset_m": (0.0, 50.0),
    "fin_fixed_x_m": (-50.0, 50.0),
    "fin_flap_x_m": (-50.0, 50.0),
    "fin_fixed_area_m2": (0.0, 100.0),
    "fin_flap_area_m2": (0.0, 100.0),
    "fin_fixed_lift_slope": (0.0, 20.0),
    "fin_flap_lift_slope": (0.0, 20.0),
    "flap_effectiveness": (0.0, 2.0),
    "fin_stall_rad": (0.01, 1.5),
    "fin_fixed_cd0": (0.0, 2.0),
    "fin_fixed_cd_stall": (0.0, 2.0),
    "fin_flap_cd0": (0.0, 2.0),
    "fin_flap_cd_stall": (0.0, 2.0),
    "fin_cd90": (0.0, 3.0),
    "fin_max_deflection_rad": (0.0, 1.5),
    "fin_rate_rad_s": (1e-3, 100.0),
    "motor_position_m": (-50.0, 50.0),
    "motor_max_speed_rad_s": (0.0, 1e4),
    "motor_thrust_coeff": (0.0, 10.0),
    "motor_time_constant_s": (1e-3, 100.0),
    "servo_max_rad": (0.0, math.pi),
    "servo_rate_rad_s": (1e-3, 100.0),
    "tail_motor_position_m": (-50.0, 50.0),
    "tail_motor_max_thrust_n": (0.0, 1e4),
    "gravity_mps2": (0.0, 100.0),
}

_VECTOR_FIELDS = ("wind", "cg_body_m", "trim_position_m", "motor_position_m", "tail_motor_position_m")


def _validate(params: BlimpParams) -> None:
    """Raise ValueError for a concrete field outside its range; traced values are skipped."""
    for name, (low, high) in FIELD_RANGES.items():
        value = getattr(params, name)
        if name in _VECTOR_FIELDS and is_concrete(value) and np.shape(value)[-1:] != (3,):
            raise ValueError(
                f"BlimpParams.{name} must have 3 components (x, y, z), got shape {np.shape(value)}"
            )
        check_range("BlimpParams", name, value, low, high)
    for name in ("cg_body_m", "trim_position_m"):
        value = getattr(params, name)
        if is_concrete(value) and np.any(np.asarray(value)[..., 1] != 0.0):
            raise ValueError(
                f"BlimpParams.{name}[1] (y) must be 0: the model assumes a blimp symmetric about "
                f"its x-z plane"
            )


def neutral_structure_mass(params: BlimpParams, altitude_m: float | jax.Array) -> jax.Array:
    """Structure mass (kg) that exactly balances the gas lift at `altitude_m` (with the trim mass)."""
    from blimpjax.physics.atmosphere import isa

    rho_air, rho_he = isa(altitude_m, params.temperature_offset)
    return params.buoyancy * (rho_air - rho_he) * params.hull_volume_m3 - params.trim_mass
