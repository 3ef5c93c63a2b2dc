"""Kinematic calibration beyond §3.3: anchors, pulley points, cable length offsets, winding radii and E·S
identified together by least squares from measured platform poses, encoder angles and motor torques.

    KinematicData(poses (K, 6), theta_rad (K, 8), torque_nm (K, 8))   what a machine gives at K static poses
    fit_kinematics(machine, data) -> KinematicFit                     the calibrated machine and the residuals
    apply_parameters(machine, x (65,)) -> Machine                     machine.cfg's values moved by x
    KinematicFit.config_updates() -> {key path: value}                for config.writer (mm, GPa, kg)
    PULLEY_PLAUSIBLE_M                                                a pulley moved further needs --force

The model is the controller's own (`CableRobot.inverse`, eqs. 1–22) with its parameters moved: for pose k
and cable i, the motor angle that holds the platform there with the measured tension t_ki = τ_ki / r_e
(§3.3.3) must be the encoder's θ_ki. Residual (m of cable): (θ_model − θ_measured) · r_e. Unknowns x:
anchor offsets (8 × 3, mm, platform frame), pulley offsets (8 × 3, mm, robot frame), cut-length offsets
(8, mm: the encoder's zero against the winding), disk radius offsets (8, mm) and E·S (1, %). Each residual
of cable i depends only on cable i's 7 + 1 numbers and on E·S, so the Jacobian's sparsity is given to
scipy's `least_squares` (finite differences in 9 groups instead of 65 columns). A weak prior (σ: anchors
1 mm, pulleys 3 mm, lengths 10 mm, radii 0.5 mm, E 20 %) keeps the directions the pose set cannot see near
machine.cfg's values; it weighs ≈ 10⁻³ of the data. The platform mass follows from the torques with the
fitted geometry: the cable forces' vertical sum is the weight at every pose (Table 6). A reading whose
cable holds less than TAUT_MIN_N (3 N) is left out: a slack cable's angle says nothing of the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from cdpr_printer.config.machine import GRAVITY_M_S2, Machine
from cdpr_printer.errors import CalibrationError
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.units import MM

N_CABLE_PARAMS = 8  # anchor (3), pulley (3), cut length (1), disk radius (1)
PRIOR_SIGMA = {"anchor": 1.0, "pulley": 3.0, "length": 10.0, "radius": 0.5, "es": 20.0}  # mm, mm, mm, mm, %
PULLEY_PLAUSIBLE_M = 0.02  # a calibration that moves a pulley point further than this asks for --force
TAUT_MIN_N = 3.0  # a cable holding less than this at a pose says nothing about its geometry there (slack)


@dataclass(frozen=True)
class KinematicData:
    """Static measurements at K poses: the platform pose from the tracker (robot frame, m, rad), the encoder
    angles (rad: the model's motor angles, as the home calibration relates them) and the motor torques
    (N·m, 0x6077: t · r_e, unwinding positive) that hold it there."""

    poses: np.ndarray
    theta_rad: np.ndarray
    torque_nm: np.ndarray

    def __post_init__(self):
        k = len(self.poses)
        if np.shape(self.poses) != (k, 6) or np.shape(self.theta_rad)[0] != k or np.shape(self.torque_nm)[0] != k:
            raise CalibrationError("kinematic calibration: poses (K, 6), angles (K, 8) and torques (K, 8) differ")


def _split(x: np.ndarray, n: int):
    """x (8 n + 1,) → anchors (n, 3) m, pulleys (n, 3) m, cut-length (n,) m, radius (n,) m, E scale."""
    a = x[: 3 * n].reshape(n, 3) * MM
    p = x[3 * n: 6 * n].reshape(n, 3) * MM
    dl = x[6 * n: 7 * n] * MM
    dr = x[7 * n: 8 * n] * MM
    return a, p, dl, dr, 1.0 + x[8 * n] / 100.0


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def apply_parameters(machine: Machine, x: np.ndarray, mass_kg: float | None = None) -> Machine:
    """The machine with the offsets x (see the module docstring) added to its anchors, pulley points, cut
    lengths, disk radii and Young's modulus (and the platform mass set, if given)."""
    n = machine.n_cables
    da, dp, dl, dr, es = _split(np.asarray(x, dtype=float), n)
    plat = machine.platform
    plat = replace(plat, anchors_m=_frozen(plat.anchors_m + da), mass_kg=plat.mass_kg if mass_kg is None else mass_kg)
    cables = []
    for i, c in enumerate(machine.cables):
        cables.append(replace(c, pulley=replace(c.pulley, position_m=_frozen(c.pulley.position_m + dp[i])),
                              cut_length_m=c.cut_length_m + dl[i],
                              winch=replace(c.winch, disk_radius_m=c.winch.disk_radius_m + dr[i])))
    material = replace(machine.material, youngs_modulus_pa=machine.material.youngs_modulus_pa * es)
    platforms = dict(machine.platforms)
    platforms[plat.name] = plat
    return replace(machine, platform=plat, platforms=platforms, cables=tuple(cables), material=material)


def model_angles(machine: Machine, poses, torque_nm, theta_rad) -> tuple[np.ndarray, np.ndarray]:
    """(motor angles (K, 8), winding radii (K, 8)) of `machine`'s model at the poses with the tensions the
    torques give at the measured angles (t = τ / r_e(θ), §3.3.3)."""
    robot = CableRobot(machine)
    radius = robot.inverse(poses, elastic=False).radius_m
    for _ in range(2):  # r_e at the model's own angle, which is the measured one within µm
        t = np.maximum(torque_nm / radius, 0.0)
        inv = robot.inverse(poses, elastic=True, tensions_n=t)
        radius = inv.radius_m
    return inv.motor_angle_rad, inv.radius_m


@dataclass(frozen=True)
class KinematicFit:
    """The result: `machine` (calibrated), x (65,) the fitted offsets, the residuals (m of cable) before and
    after, the mass from the torques, the number of poses."""

    nominal: Machine
    machine: Machine
    x: np.ndarray
    residual_before_m: np.ndarray  # (K, 8)
    residual_m: np.ndarray  # (K, 8)
    mass_kg: float
    n_poses: int
    n_slack: int = 0  # (pose, cable) readings left out: the cable held less than TAUT_MIN_N

    @property
    def rms_m(self) -> float:
        """RMS of the residuals of the taut readings."""
        used = self.residual_m.size - self.n_slack
        return float(np.sqrt(np.sum(self.residual_m**2) / max(used, 1)))

    @property
    def rms_before_m(self) -> float:
        used = self.residual_before_m.size - self.n_slack
        return float(np.sqrt(np.sum(self.residual_before_m**2) / max(used, 1)))

    def pulley_moves_m(self) -> np.ndarray:
        """(8,) how far each pulley point moved against machine.cfg."""
        return np.linalg.norm([c.pulley.position_m - c0.pulley.position_m
                               for c, c0 in zip(self.machine.cables, self.nominal.cables, strict=True)], axis=1)

    def config_updates(self) -> dict:
        """machine.cfg key paths → values in its units (mm, GPa, kg) for `config.writer`."""
        m, name = self.machine, self.machine.platform.name
        up = {f"platforms.{name}.anchors": [[round(v / MM, 4) for v in a] for a in m.platform.anchors_m],
              f"platforms.{name}.mass": round(m.platform.mass_kg, 5),
              "cable.youngs_modulus": round(m.material.youngs_modulus_pa / 1e9, 4)}
        for i, c in enumerate(m.cables):
            up[f"cables[{i}].pulley.position"] = [round(v / MM, 4) for v in c.pulley.position_m]
            up[f"cables[{i}].length"] = round(c.cut_length_m / MM, 4)
            up[f"cables[{i}].winch.disk_radius"] = round(c.winch.disk_radius_m / MM, 5)
        return up


def _sparsity(k: int, n: int):
    """Which unknowns each residual reads: cable i's eight and E·S; then the prior, one unknown each."""
    n_x = N_CABLE_PARAMS * n + 1
    s = lil_matrix((k * n + n_x, n_x), dtype=int)
    for kk in range(k):
        for i in range(n):
            row = kk * n + i
            for col in (*range(3 * i, 3 * i + 3), *range(3 * n + 3 * i, 3 * n + 3 * i + 3), 6 * n + i, 7 * n + i,
                        8 * n):
                s[row, col] = 1
    for j in range(n_x):
        s[k * n + j, j] = 1
    return s


def _prior_sigma(n: int, prior: dict | None = None) -> np.ndarray:
    ps = {**PRIOR_SIGMA, **(prior or {})}
    return np.concatenate([np.full(3 * n, ps["anchor"]), np.full(3 * n, ps["pulley"]), np.full(n, ps["length"]),
                           np.full(n, ps["radius"]), [ps["es"]]])


def fit_kinematics(machine: Machine, data: KinematicData, prior_sigma: dict | None = None) -> KinematicFit:
    """Least-squares kinematic calibration of `machine` (machine.cfg's values: the start and the prior)
    from `data`; see the module docstring. Needs at least 12 poses. prior_sigma: PRIOR_SIGMA's entries to
    replace, for a start measured better than machine.cfg (twin/procedure.py: the §3.3 steps')."""
    n = machine.n_cables
    k = len(data.poses)
    if k < 12:
        raise CalibrationError(f"kinematic calibration: {k} poses, need at least 12 (65 unknowns, 8 per pose)")
    poses = np.asarray(data.poses, dtype=float)
    theta = np.asarray(data.theta_rad, dtype=float)[:, :n]
    torque = np.asarray(data.torque_nm, dtype=float)[:, :n]
    sigma = _prior_sigma(n, prior_sigma)
    prior_weight = 1e-3 * MM  # residual of a prior: (x / σ) · 1 µm
    r_nominal = CableRobot(machine).inverse(poses, elastic=False).radius_m
    taut = torque / r_nominal >= TAUT_MIN_N  # a slack or nearly slack cable's angle is no measurement

    def data_residual(x):
        th, r = model_angles(apply_parameters(machine, x), poses, torque, theta)
        return np.where(taut, (th - theta) * r, 0.0)

    def residual(x):
        return np.concatenate([data_residual(x).ravel(), prior_weight * x / sigma])

    x0 = np.zeros(N_CABLE_PARAMS * n + 1)
    before = data_residual(x0)
    sol = least_squares(residual, x0, jac_sparsity=_sparsity(k, n), method="trf", x_scale=sigma,
                        diff_step=1e-6, xtol=1e-10, ftol=1e-12, max_nfev=200)
    fitted = apply_parameters(machine, sol.x)
    # the mass: cable forces balance the weight, Σ t_i u_i,z = m g at every pose (with the fitted geometry)
    robot = CableRobot(fitted)
    r_e = robot.inverse(poses, elastic=False).radius_m
    w = robot.wrench_matrix(poses)  # (K, 6, 8)
    fz = np.einsum("kj,kj->k", w[:, 2, :], np.maximum(torque / r_e, 0.0))
    mass = float(np.mean(fz) / GRAVITY_M_S2)
    fitted = apply_parameters(machine, sol.x, mass_kg=mass)
    return KinematicFit(nominal=machine, machine=fitted, x=sol.x, residual_before_m=before,
                        residual_m=data_residual(sol.x), mass_kg=mass, n_poses=k, n_slack=int((~taut).sum()))
