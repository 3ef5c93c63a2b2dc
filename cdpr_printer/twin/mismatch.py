"""Seeded calibration error of the twin against the controller's machine.cfg.

    Mismatch(seed, anchor_m=0, pulley_m=0, radius_m=0, youngs_rel=0, mass_rel=0, pulley_tilt_rad=0,
             layer_angle_rad=0); .describe() -> str
    perturb(machine, mismatch | None) -> Machine   the machine with that error applied (deterministic per seed)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cdpr_printer.config.machine import Machine


@dataclass(frozen=True)
class Mismatch:
    """Seeded calibration error of the twin relative to the controller's machine.cfg.

    anchor_m / pulley_m: every platform anchor / frame pulley point moves by this distance in a random
    direction. radius_m: every winch's disk radius changes by ± this (random sign). youngs_rel, mass_rel:
    E and the platform mass scale by (1 ± this) (random sign, one draw each). pulley_tilt_rad: every frame
    pulley's swivel axis tilts by this angle about a random direction across it. layer_angle_rad: every
    winch's layer transitions (θ_start, θ_end of Table 4) move by ± this (random sign). The last two are
    drawn after the others, so that a seed's other errors stay what they were before these existed.
    """

    seed: int
    anchor_m: float = 0.0
    pulley_m: float = 0.0
    radius_m: float = 0.0
    youngs_rel: float = 0.0
    mass_rel: float = 0.0
    pulley_tilt_rad: float = 0.0
    layer_angle_rad: float = 0.0

    def describe(self) -> str:
        parts = [f"seed {self.seed}"]
        for name, v, unit, k in (("anchors", self.anchor_m, "mm", 1e3), ("pulleys", self.pulley_m, "mm", 1e3),
                                 ("winding radii", self.radius_m, "mm", 1e3), ("E", self.youngs_rel, "%", 100),
                                 ("mass", self.mass_rel, "%", 100),
                                 ("pulley axes", self.pulley_tilt_rad, "mrad", 1e3),
                                 ("layer angles", self.layer_angle_rad, "°", 180 / np.pi)):
            if v:
                parts.append(f"{name} {v * k:g} {unit}")
        return ", ".join(parts)


def _random_directions(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix by angle_rad about the unit vector axis (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def perturb(machine: Machine, mismatch: Mismatch | None) -> Machine:
    """The machine with the calibration error of `mismatch` applied (deterministic for its seed)."""
    if mismatch is None:
        return machine
    rng = np.random.default_rng(mismatch.seed)
    # always draw every variate, in a fixed order, so that one magnitude does not reshuffle the others
    d_anchor = _random_directions(rng, len(machine.platform.anchors_m))
    d_pulley = _random_directions(rng, machine.n_cables)
    s_radius = rng.choice([-1.0, 1.0], size=machine.n_cables)
    s_e, s_m = rng.choice([-1.0, 1.0], size=2)
    tilt_phase = rng.uniform(0.0, 2 * np.pi, size=machine.n_cables)
    s_layer = rng.choice([-1.0, 1.0], size=machine.n_cables)

    def frozen(a):
        a = np.array(a, dtype=float)
        a.setflags(write=False)
        return a

    plat = machine.platform
    plat = replace(plat, anchors_m=frozen(plat.anchors_m + mismatch.anchor_m * d_anchor),
                   mass_kg=plat.mass_kg * (1.0 + s_m * mismatch.mass_rel))
    cables = []
    for i, c in enumerate(machine.cables):
        rot = c.pulley.rotation
        if mismatch.pulley_tilt_rad:
            across = np.cos(tilt_phase[i]) * rot[0] + np.sin(tilt_phase[i]) * rot[1]  # a unit vector ⟂ e_z
            rot = rot @ _rotation(across, mismatch.pulley_tilt_rad).T  # rows: the pulley axes, tilted
        pulley = replace(c.pulley, position_m=frozen(c.pulley.position_m + mismatch.pulley_m * d_pulley[i]),
                         rotation=frozen(rot))
        d_layer = s_layer[i] * mismatch.layer_angle_rad
        winch = replace(c.winch, disk_radius_m=c.winch.disk_radius_m + s_radius[i] * mismatch.radius_m,
                        theta_start_rad=c.winch.theta_start_rad + d_layer,
                        theta_end_rad=c.winch.theta_end_rad + d_layer)
        cables.append(replace(c, pulley=pulley, winch=winch))
    material = replace(machine.material,
                       youngs_modulus_pa=machine.material.youngs_modulus_pa * (1.0 + s_e * mismatch.youngs_rel))
    platforms = dict(machine.platforms)
    platforms[plat.name] = plat
    return replace(machine, platform=plat, platforms=platforms, cables=tuple(cables), material=material)
