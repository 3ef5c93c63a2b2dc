"""The platforms' principal inertias about their centre of gravity, from the parts machine.cfg states.

    python3 tools/platform_inertia.py        prints the `inertia:` lines for machine.cfg (docs/twin.md)

The parts (docs/config.md, machine.cfg comments): a 2.4 kg steel cylinder of Ø 90 mm (ρ = 7850 kg/m³, so
h = m / (ρ π r²) = 48 mm) and the plates, whose mass is the rest of Table 6's weight (init_x: two plates in
the anchor planes z = −25.8 and +25.9 mm, 110 × 110 mm; optim: one plate at z = 0, 210 × 115 mm, the
anchors' extent). The cylinder stands on the lower plate (init_x: between the plates; optim: on top).
Thin-plate and solid-cylinder formulas, the parallel-axis theorem about machine.cfg's stated CoG.
"""

from __future__ import annotations

import math

STEEL_KG_M3 = 7850.0
CYLINDER_KG, CYLINDER_RADIUS_M = 2.4, 0.045

# name: (total mass kg, stated cog z m, [(share of the plate mass, z m, size in x m, size in y m)])
PLATFORMS = {
    "init_x": (2.5984, 0.005, [(0.5, -0.0258, 0.110, 0.110), (0.5, 0.0259, 0.110, 0.110)]),
    "optim": (2.5647, 0.031, [(1.0, 0.0, 0.210, 0.115)]),
}


def cylinder_height_m() -> float:
    return CYLINDER_KG / (STEEL_KG_M3 * math.pi * CYLINDER_RADIUS_M**2)


def principal_inertia(name: str) -> tuple[float, float, float]:
    """(I_xx, I_yy, I_zz) kg·m² about the stated CoG, axes of the platform frame."""
    mass, cog_z, plates = PLATFORMS[name]
    h, r, m = cylinder_height_m(), CYLINDER_RADIUS_M, CYLINDER_KG
    bottom = plates[0][1]  # the cylinder stands on the (lower) plate
    zc = bottom + 0.5 * h
    ixx = m * (3 * r * r + h * h) / 12 + m * (zc - cog_z) ** 2
    izz = m * r * r / 2
    iyy = ixx
    plate_mass = mass - m
    for frac, z, a, b in plates:
        mp = plate_mass * frac
        d2 = (z - cog_z) ** 2
        ixx += mp * b * b / 12 + mp * d2
        iyy += mp * a * a / 12 + mp * d2
        izz += mp * (a * a + b * b) / 12
    return ixx, iyy, izz


def main() -> int:
    h_mm = cylinder_height_m() * 1e3
    print(f"steel cylinder Ø {2e3 * CYLINDER_RADIUS_M:.0f} mm, {CYLINDER_KG} kg: h = {h_mm:.1f} mm")
    for name in PLATFORMS:
        i = principal_inertia(name)
        print(f"{name}: inertia: [{i[0]:.4f}, {i[1]:.4f}, {i[2]:.4f}]   # kg·m²")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
