"""The observation's layout, paper eq. (4), in numpy-free Python: `BlimpEnv`, the numpy-only onboard
loop and the policy files read it from here (one source, importable without JAX).

s_act' = (m0, m2, s, f0, f2), s_blimp = (l_r, psi_r, z_r, |V|, w), each divided by the reference
code's scale: distances / 100 m (planar also / sqrt 2), the angle / pi, speeds / 8 and / 2 m/s.
"""

import math

OBS_NAMES = (
    "m0",
    "m2",
    "servo",
    "f0",
    "f2",
    "planar_distance",
    "bearing",
    "altitude_difference",
    "speed",
    "vertical_speed",
)
OBS_SCALE = (1.0, 1.0, 1.0, 1.0, 1.0, 100.0 * math.sqrt(2.0), math.pi, 100.0, 8.0, 2.0)
OBS_SIZE = len(OBS_NAMES)
