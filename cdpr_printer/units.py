"""Unit factors: multiply a value in the named unit to get SI, divide an SI value to show it.

`12 * MM` is 0.012 m; `angle_rad / DEG` is degrees. The package computes in SI (m, rad, s, N, kg);
these factors are used only where a person's units come in (machine.cfg, G-code, CSV files, the command
line) or go out (messages, reports, JSON in mm and degrees).
"""

from __future__ import annotations

import math

MM = 1e-3  # m per mm
UM = 1e-6  # m per µm
DEG = math.pi / 180.0  # rad per degree
MS = 1e-3  # s per ms
TWO_PI = 2.0 * math.pi  # rad per turn
RPM = TWO_PI / 60.0  # rad/s per rpm
GPA = 1e9  # Pa per GPa
G_PER_M = 1e-3  # kg/m per g/m
MM3 = 1e-9  # m³ per mm³
KG_MM2 = 1e-6  # kg·m² per kg·mm²
