"""The preload at rest: cable tensions from motor torques and the static equilibrium of eq. 26 (§3.3.3).

`check_preload(robot, pose, torque_nm, angles_rad, force_tol_n=None, moment_tol_nm=None) -> PreloadEquilibrium`
  pose (6,) m, rad; torque_nm and angles_rad (≥ 8,): motor torques in N·m and winding angles in rad (the model's:
  encoder + home offset), the first 8 being the cables' (the bus feedback carries the extruder after them).
  Tensions t_i = τ_i / r_e(θ_i) (`CableRobot.tension_from_torque`); the cables' wrench W·t (6,) about the platform
  origin against what they must supply, −w_ext (the platform's weight). Problems: a tension outside
  [t_min, t_max], or a force or moment sum off by more than the tolerances (None: machine.cfg's
  tension.preload_force_tolerance / preload_moment_tolerance).
`format_preload(eq) -> str`: tensions (Table 5 form) and the force and moment sums (Table 6 form).
`preload_distribution(robot, pose (6,), reference_n (8,)) -> (8,) N`: the tensions that balance the platform's
  weight at pose nearest to reference_n (Table 5, say) within [PRELOAD_MIN_N, t_max]: how the twin is preloaded.

The host checks this at start-up and for the TENSION command; `calibrate preload` reports it from a CSV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_printer.model import tension as tension_mod
from cdpr_printer.model.robot import CableRobot


@dataclass(frozen=True)
class PreloadEquilibrium:
    """The preload at one pose. Per cable (8,): names, angle_rad, torque_nm, radius_m (r_e), tension_n.

    wrench_n (6,) [Fx Fy Fz Mx My Mz] in N and N·m: the cables' Σ t_i u_i, Σ r_i × t_i u_i (robot frame);
    theoretical_n (6,): what they must balance, −w_ext; force_tolerance_n, moment_tolerance_nm: the tolerances
    checked; problems: why the preload is not OK (empty when it is).
    """

    names: tuple[str, ...]
    pose: np.ndarray
    angle_rad: np.ndarray
    torque_nm: np.ndarray
    radius_m: np.ndarray
    tension_n: np.ndarray
    wrench_n: np.ndarray
    theoretical_n: np.ndarray
    force_tolerance_n: float
    moment_tolerance_nm: float
    problems: tuple[str, ...] = ()

    @property
    def discrepancy_n(self) -> np.ndarray:
        """(6,) wrench − theoretical: Table 6's difference row."""
        return self.wrench_n - self.theoretical_n

    @property
    def ok(self) -> bool:
        return not self.problems


def check_preload(robot: CableRobot, pose, torque_nm, angles_rad, force_tol_n: float | None = None,
                  moment_tol_nm: float | None = None) -> PreloadEquilibrium:
    """Tensions from torques at rest and the static equilibrium of eq. 26 (Table 6) at `pose`."""
    n = robot.n
    p = np.asarray(pose, dtype=float).reshape(6)
    q = np.asarray(torque_nm, dtype=float).ravel()
    a = np.asarray(angles_rad, dtype=float).ravel()
    if q.size < n or a.size < n:
        raise ValueError(f"check_preload: need a torque and an angle for each of the {n} cables, got "
                         f"{q.size} and {a.size}")
    q, a = q[:n], a[:n]
    radius = robot.winding_radius(a)
    t = robot.tension_from_torque(q, a)
    wrench = robot.wrench_matrix(p[None, :])[0] @ t
    theoretical = -robot.external_wrench(p[None, :])[0]
    lim = robot.machine.tension
    f_tol = lim.preload_force_tolerance_n if force_tol_n is None else force_tol_n
    m_tol = lim.preload_moment_tolerance_nm if moment_tol_nm is None else moment_tol_nm
    names = tuple(c.name for c in robot.machine.cables)
    problems = []
    lo, hi = robot.t_min_n, robot.t_max_n
    for name, ti in zip(names, t, strict=True):
        if not lo <= ti <= hi:
            problems.append(f"{name}: tension {ti:.2f} N outside [{lo:g}, {hi:g}] N")
    df = np.abs(wrench[:3] - theoretical[:3]).max()
    dm = np.abs(wrench[3:] - theoretical[3:]).max()
    if df > f_tol:
        problems.append(f"force sum differs from the platform's weight by {df:.2f} N (tolerance {f_tol:g} N)")
    if dm > m_tol:
        problems.append(f"moment sum differs by {dm:.3f} N·m (tolerance {m_tol:g} N·m)")
    return PreloadEquilibrium(names, p, a, q, radius, t, wrench, theoretical, f_tol, m_tol, tuple(problems))


def format_preload(eq: PreloadEquilibrium) -> str:
    """Tensions (Table 5 form) and the force and moment sums (Table 6 form), then OK or the problems."""
    lines = ["cable tensions from motor torque / winding radius (N):",
             "  " + "  ".join(f"{n}: {t:.2f}" for n, t in zip(eq.names, eq.tension_n, strict=True)),
             f"  mean {np.mean(eq.tension_n):.2f}",
             f"{'':14}{'F_x (N)':>9}{'F_y (N)':>9}{'F_z (N)':>9}{'M_x (N.m)':>11}{'M_y (N.m)':>11}{'M_z (N.m)':>11}"]
    for label, v in (("theoretical", eq.theoretical_n), ("measured", eq.wrench_n), ("difference", eq.discrepancy_n)):
        lines.append(f"  {label:12}{v[0]:9.2f}{v[1]:9.2f}{v[2]:9.2f}{v[3]:11.3f}{v[4]:11.3f}{v[5]:11.3f}")
    lines.append("preload OK" if eq.ok else "preload NOT OK: " + "; ".join(eq.problems))
    return "\n".join(lines)


PRELOAD_MIN_N = 1.0  # lower bound of the initial preload distribution (Table 5 goes down to 2.05 N)


def preload_distribution(robot: CableRobot, pose, reference_n) -> np.ndarray:
    """(8,) tensions balancing the platform's weight at `pose` nearest to `reference_n` (8,) (Table 5)."""
    p = np.asarray(pose, dtype=float)[None, :]
    res = tension_mod.exact(robot.wrench_matrix(p), robot.external_wrench(p), PRELOAD_MIN_N, robot.t_max_n,
                            np.asarray(reference_n, dtype=float))
    return res.tension_n[0]
