"""The platform's modes across the workspace: frequency, damping and shape of its small oscillations on the cables.

    platform_modes(robot, poses (N, 6), tensions_n (N, 8) = None) -> PlatformModes     exact, batched
        .freq_hz (N, 6) ascending, .damping_ratio (N, 6), .shapes (N, 6, 6) [pose, mode, axis],
        .participation (N, 6, 6) [pose, mode, axis]: effective modal mass of each mode for an acceleration
        along each platform axis x y z a b c (kg, kg·m²), .axis_mode (N, 6) the mode each axis excites most
    stiffness_matrix(robot, poses, tensions_n, free_length_m) -> (elastic (N, 6, 6), geometric (N, 6, 6))
    modal_analysis(platform, poses, stiffness (N, 6, 6)) -> (freq_hz, shapes, participation, phi)
    servo_stiffness(machine, omega_rad_s) -> the drive's dynamic stiffness at its shaft (N·m/rad, complex)
    ModeMap.build(machine, *, tensions="preload", grid=DEFAULT_GRID, preload_n=None) -> ModeMap
    ModeMap.cached(machine, *, …, cache_dir=None) -> ModeMap   the same map, read from the cache when it holds it
        .axis_modes(poses (N, 6)) -> (freq_hz (N, 6), damping_ratio (N, 6))   interpolated, per axis
        .axis_modes_reference(poses)   the same the plain way (all 48 values interpolated, then the argmax)
        .all_modes(poses (N, 6)) -> (freq_hz (N, 6), damping_ratio (N, 6), share (N, 6, 6))   interpolated
        .modes_at(pose (6,)) -> (freq_hz (6,), damping (6,), shapes (6, 6))     exact, all six modes

The model (docs/twin.md, "Modes across the workspace"). Coordinates q = [δc, δφ]: the centre of gravity's
displacement and a world rotation vector, in which the mass matrix is diag(m I, R I_b Rᵀ) and gravity (at the
CoG) adds no stiffness. The motors are locked: each cable is a spring k_i = ES / l_0,i over its free length
l_0 = cut − W(θ) (eq. 22; from the clamp on the disk to the anchor: the winch side, l_const and l_robot all
stretch), carrying the tension t_i of the distribution the host streams (`CableRobot.inverse` at rest).
The cables' wrench about the CoG is w = Σ t_i w_i, w_i = [u_i; r_i × u_i] (eq. 24, r_i = R (a_i − cog)), so

    K = −∂w/∂q = W diag(k) Wᵀ + Σ t_i [[H_i, −H_i [r_i]×], [[r_i]× H_i, −[r_i]× H_i [r_i]× − [u_i]× [r_i]×]]

with H_i = ∂²l_robot/∂B² = −∂u_i/∂B the Hessian of the cable length past the swivelling frame pulley (eqs.
1–11): in the pulley's plane the cable leaves a circle, (I − e eᵀ)/|AB| = f fᵀ / |AB|; across it the plane
swivels about the pulley axis, (∂l/∂ρ)/ρ · τ τᵀ, ρ the anchor's distance from that axis. The last term is
symmetrised: its antisymmetric part is the net cable torque about the CoG, zero at rest. Modes: K φ = ω² M φ.

Damping: the twin's ropes have a rate-independent loss factor η (machine.cfg `twin.cable_loss_factor`) on
their elastic stiffness only; the tension (geometric) part is lossless, so with the motors locked mode n has
ζ_n = η/2 · φ_nᵀ K_el φ_n / φ_nᵀ K φ_n (`locked_damping_ratio`). The drives are not locked, though: each
holds its angle through Figure 15's cascade, a dynamic stiffness Z(jω) (`servo_stiffness`) in series with its
rope, which lags below √(kp/tv) ≈ 29 Hz and takes ≈ 1 % of ζ from the low modes (and adds above). So
`damping_ratio` is ζ_n = ½ Im κ_n / Re κ_n with κ_n = φ_nᵀ (K_geo + W diag(k_s) Wᵀ) φ_n,
1/k_s = 1/(k (1 + iη)) + r_e² / Z(iω_n): within 0.15 % of ζ of the twin's linearised closed loop
(`twin.stability.closed_loop_modes`) below 35 Hz, 0.3 % above. The frequencies stay the locked ones: the
servo's softening and the rope's dynamic stiffening (Kramers–Kronig) cancel to 0.5 %.

The map is built in every shaped `check` and print (~50 ms over the 13³ grid); `ModeMap.cached` keeps it in
the user's cache (model/mode_cache.py), so a cached map is the one `build` would give, bit for bit.

Platform axes: the pose p = [x, y, z, a, b, c] of the platform origin; q = T p locally with
T = [[I, −[R cog]× E], [0, E]] (E the Euler-rate → angular-velocity map of `pose.angular_velocity`). Mode n's
participation in an acceleration along axis j is Γ_nj = φ_nᵀ M T e_j and its effective modal mass Γ_nj²
(Σ_n Γ_nj² = (Tᵀ M T)_jj); shapes are φ_n in pose coordinates, T⁻¹ φ_n, scaled to a largest entry of 1.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_printer.config.machine import Machine, Platform
from cdpr_printer.model.mode_cache import cache_key, default_cache_dir, read_cached, write_cached
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.pose import angular_velocity, as_poses, rotation_matrices

try:  # the compiled look-up, built at install where a C compiler is (setup.py); else axis_modes' numpy form runs
    from cdpr_printer.model import modes_kernel as _kernel
except ImportError:
    _kernel = None
_use_kernel = not os.environ.get("CDPR_PRINTER_NO_KERNEL")  # set: the numpy form, as without a compiler

AXES = ("x", "y", "z", "a", "b", "c")
TENSION_CHOICES = ("preload",)
# grid nodes along x, y, z of the platform's box at orientation 0: 25 mm steps over machine.cfg's 300 mm box
# (≤ 0.015 Hz interpolation error, ≈ 50 ms to build, a few ms from `ModeMap.cached`; 50 mm steps: 0.06 Hz)
DEFAULT_GRID = (13, 13, 13)
PICK_MARGIN = 1e-12  # a mode ahead of every other by more than this at a cell's corners is its axis's pick there


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors -> (..., 3, 3) cross-product matrices [v]×."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _cable_geometry(robot: CableRobot, poses: np.ndarray):
    """u (N, 8, 3), arms from the CoG r (N, 8, 3) and length Hessians H (N, 8, 3, 3), robot frame."""
    g, (rx, ry, rz) = robot.geometry(poses)
    u = np.stack([g.ux.T, g.uy.T, g.uz.T], axis=-1)  # (N, 8, 3)
    cog = rotation_matrices(poses) @ np.asarray(robot.machine.platform.cog_m, dtype=float)  # (N, 3)
    arm = np.stack([rx.T, ry.T, rz.T], axis=-1) - cog[:, None, :]
    rot = robot.rot  # (8, 3, 3): world -> pulley frame
    u_p = np.einsum("ckj,ncj->nck", rot, u)  # u in the pulley frame
    ca, sa = np.cos(g.alpha.T), np.sin(g.alpha.T)  # (N, 8)
    e_rho = -(ca * u_p[..., 0] + sa * u_p[..., 1])  # e = (B − A)/|AB|: its components along ρ and z
    e_z = -u_p[..., 2]
    span = g.span_m.T
    rho = span * e_rho + robot.r_p[:, 0] * (1.0 - np.cos(g.beta.T))
    zero = np.zeros_like(ca)
    f_p = np.stack([e_z * ca, e_z * sa, -e_rho], axis=-1)  # in the pulley's plane, ⊥ e
    tau_p = np.stack([-sa, ca, zero], axis=-1)  # across it: the swivel direction
    f = np.einsum("ckj,nck->ncj", rot, f_p)
    tau = np.einsum("ckj,nck->ncj", rot, tau_p)
    hess = (f[..., :, None] * f[..., None, :] / span[..., None, None]
            + (e_rho / rho)[..., None, None] * tau[..., :, None] * tau[..., None, :])
    return u, arm, hess


def stiffness_matrix(robot: CableRobot, poses, tensions_n, free_length_m):
    """(elastic (N, 6, 6), geometric (N, 6, 6)) stiffness −∂wrench/∂[δc, δφ] in N/m, N, N·m/rad with the
    motors locked: tensions_n (N, 8) N carried by cables of free length free_length_m (N, 8) m."""
    p = as_poses(poses)
    elastic, geometric, _w = _stiffness(robot, _cable_geometry(robot, p), tensions_n, free_length_m)
    return elastic, geometric


def _stiffness(robot: CableRobot, geometry, tensions_n, free_length_m):
    """`stiffness_matrix` from `_cable_geometry`'s (u, arm, hess), and the wrench rows w (N, 8, 6) of eq. 24."""
    u, arm, hess = geometry
    t = np.asarray(tensions_n, dtype=float)
    w = np.concatenate([u, np.cross(arm, u)], axis=-1)  # (N, 8, 6): eq. 24 about the CoG
    k = robot.es_n / np.asarray(free_length_m, dtype=float)
    elastic = np.einsum("nci,nc,ncj->nij", w, k, w)
    sr, su = _skew(arm), _skew(u)
    h_sr = hess @ sr
    geo = np.empty(u.shape[:2] + (6, 6))
    geo[..., :3, :3] = hess
    geo[..., :3, 3:] = -h_sr
    geo[..., 3:, :3] = sr @ hess
    geo[..., 3:, 3:] = -sr @ h_sr - su @ sr
    geometric = np.einsum("nc,ncij->nij", t, geo)
    return elastic, 0.5 * (geometric + np.transpose(geometric, (0, 2, 1))), w


def pose_jacobian(platform: Platform, poses) -> np.ndarray:
    """(N, 6, 6) T = ∂[c, φ]/∂[x, y, z, a, b, c]: pose increments → CoG displacement and rotation vector."""
    p = as_poses(poses)
    # ω = E [ȧ, ḃ, ċ]: E's columns are pose.angular_velocity of a unit rate of each angle
    unit = np.zeros((len(p), 6))
    columns = []
    for j in range(3):
        unit[:, 3:] = 0.0
        unit[:, 3 + j] = 1.0
        columns.append(angular_velocity(p, unit))
    e = np.stack(columns, axis=-1)
    cog = rotation_matrices(p) @ np.asarray(platform.cog_m, dtype=float)
    t = np.zeros((len(p), 6, 6))
    t[:, :3, :3] = np.eye(3)
    t[:, :3, 3:] = -_skew(cog) @ e
    t[:, 3:, 3:] = e
    return t


def servo_stiffness(machine: Machine, omega_rad_s) -> np.ndarray:
    """The drive's dynamic stiffness at its shaft, holding a constant target (N·m/rad, complex, shape of
    omega_rad_s): Figure 15's position P and velocity PI with an ideal current loop, the rotor inertia and
    the twin's velocity-loop dead time τ as a phase lag,
        Z(jω) = kv kt (1 + 1/(jω tv)) (jω + kp) e^{−jωτ} − J ω².
    Im Z < 0 below √(kp/tv): a lagging spring that feeds negative damping into the platform's modes."""
    w = np.asarray(omega_rad_s, dtype=float)
    sv, mot = machine.servo, machine.motor
    jw = 1j * np.maximum(w, 1e-9)
    loop = sv.kv_a_per_rad_s * mot.torque_constant_nm_per_a * (1.0 + 1.0 / (jw * sv.tv_s)) * (jw + sv.kp_per_s)
    return loop * np.exp(-jw * machine.twin.drive_dead_time_s) - mot.rotor_inertia_kg_m2 * w**2


@dataclass(frozen=True)
class PlatformModes:
    """The six modes at N poses, ascending in frequency; see the module docstring.

    freq_hz, damping_ratio (N, 6); shapes (N, 6, 6) [pose, mode, axis] in pose coordinates, largest |entry| 1;
    participation (N, 6, 6) [pose, mode, axis] effective modal mass Γ² (kg for x y z, kg·m² for a b c);
    axis_mode (N, 6) int: for each axis the mode of largest effective mass."""

    freq_hz: np.ndarray
    damping_ratio: np.ndarray
    shapes: np.ndarray
    participation: np.ndarray
    locked_damping_ratio: np.ndarray

    @property
    def axis_mode(self) -> np.ndarray:
        return np.argmax(self.participation, axis=1)

    def per_axis(self) -> tuple[np.ndarray, np.ndarray]:
        """(freq_hz (N, 6), damping_ratio (N, 6)) of the mode each axis excites most."""
        pick = self.axis_mode
        return (np.take_along_axis(self.freq_hz, pick, axis=1),
                np.take_along_axis(self.damping_ratio, pick, axis=1))


def modal_analysis(platform: Platform, poses, stiffness) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """K φ = ω² M φ at N poses for stiffness (N, 6, 6) in [δc, δφ] -> (freq_hz (N, 6) ascending, shapes (N, 6, 6)
    [pose, mode, axis] in pose coordinates with largest |entry| 1, participation (N, 6, 6) [pose, mode, axis]
    effective modal mass Γ², phi (N, 6, 6) columns: the mass-normalised modes in [δc, δφ])."""
    p = as_poses(poses)
    rot = rotation_matrices(p)
    # M^{-1/2} and M^{1/2}: block-diagonal, the rotational block R I_b^{∓1/2} Rᵀ
    j, v = np.linalg.eigh(np.asarray(platform.inertia_kg_m2, dtype=float))
    n = len(p)
    s_inv = np.zeros((n, 6, 6))
    s_half = np.zeros((n, 6, 6))
    s_inv[:, :3, :3] = np.eye(3) / math.sqrt(platform.mass_kg)
    s_half[:, :3, :3] = np.eye(3) * math.sqrt(platform.mass_kg)
    rv = rot @ v
    s_inv[:, 3:, 3:] = (rv / np.sqrt(j)) @ np.transpose(rv, (0, 2, 1))
    s_half[:, 3:, 3:] = (rv * np.sqrt(j)) @ np.transpose(rv, (0, 2, 1))
    lam, vec = np.linalg.eigh(s_inv @ np.asarray(stiffness, dtype=float) @ s_inv)  # modes in M^{1/2} q
    phi = s_inv @ vec  # φᵀ M φ = I
    freq = np.sqrt(np.maximum(lam, 0.0)) / (2.0 * math.pi)
    tj = pose_jacobian(platform, p)
    gamma = np.transpose(vec, (0, 2, 1)) @ s_half @ tj  # (N, mode, axis): φᵀ M T = vᵀ M^{1/2} T
    shapes = np.transpose(np.linalg.solve(tj, phi), (0, 2, 1))  # rows: T⁻¹ φ_n
    big = np.take_along_axis(shapes, np.argmax(np.abs(shapes), axis=2)[..., None], axis=2)
    return freq, shapes / big, gamma**2, phi


def platform_modes(robot: CableRobot, poses, tensions_n=None, loss_factor: float | None = None) -> PlatformModes:
    """The exact modes at N poses (N, 6) with tensions_n (N, 8) (None: the distribution `robot.inverse` streams
    at rest there); loss_factor η of the ropes (None: machine.cfg's `twin.cable_loss_factor`)."""
    p = as_poses(poses)
    inv = robot.inverse(p, tensions_n=None if tensions_n is None else np.asarray(tensions_n, dtype=float))
    elastic, geometric, w = _stiffness(robot, _cable_geometry(robot, p), inv.tension_n, inv.free_length_m)
    stiffness = elastic + geometric
    freq, shapes, participation, phi = modal_analysis(robot.machine.platform, p, stiffness)
    lam = np.einsum("nim,nij,njm->nm", phi, stiffness, phi)  # ω² of each mode (< 0: statically unstable)
    eta = robot.machine.twin.cable_loss_factor if loss_factor is None else loss_factor
    # each mode's cable stiffness φᵀ W diag(k_c) Wᵀ φ for per-cable complex stiffnesses k_c (N, 6 modes, 8)
    wphi = np.einsum("nci,nim->nmc", w, phi) ** 2
    k = robot.es_n / inv.free_length_m  # (N, 8)
    lam_geo = lam - np.einsum("nmc,nc->nm", wphi, k)  # the tensions' (lossless) share of ω²
    locked = 0.5 * eta * (lam - lam_geo) / np.maximum(lam, 1e-300)
    k_c = k[:, None, :] * (1.0 + 1j * eta)
    z_cable = servo_stiffness(robot.machine, 2.0 * math.pi * freq)[..., None] / inv.radius_m[:, None, :] ** 2
    k_series = 1.0 / (1.0 / k_c + 1.0 / z_cable)  # rope and servo in series, seen along the cable
    k_mode = lam_geo + np.einsum("nmc,nmc->nm", wphi, k_series)
    zeta = 0.5 * k_mode.imag / np.maximum(k_mode.real, 1e-300)
    return PlatformModes(freq_hz=freq, damping_ratio=zeta, shapes=shapes, participation=participation,
                         locked_damping_ratio=locked)


def printing_box(machine: Machine) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) m: where the platform origin is while the nozzle is in the printing box at
    orientation 0 (machine.cfg's `print_volume` box minus the tool offset)."""
    off = np.asarray(machine.platform.tool_offset_m, dtype=float)
    lo = np.asarray(machine.volume.box_min_m, dtype=float)
    return lo - off, np.asarray(machine.volume.box_max_m, dtype=float) - off


class ModeMap:
    """The modes on a grid over the printing box at orientation 0, trilinearly interpolated.

    Each grid node holds the six modes in ascending order: frequency, damping ratio and, per platform axis,
    the mode's share of the axis's effective mass (Γ²_nj / Σ_n Γ²_nj). A query interpolates all of them and
    picks per axis the mode with the largest interpolated share, so where two modes trade places the
    switch falls between nodes as it does in the exact model, not smeared into a frequency neither has.
    Positions outside the box are clamped to it; the orientation is not a grid axis: a tilted pose gets
    the modes at orientation 0 at its position (docs/twin.md, "Modes across the workspace": the error
    at a few degrees). `modes_at` is the exact model at any pose."""

    def __init__(self, robot: CableRobot, axes_m: tuple[np.ndarray, np.ndarray, np.ndarray], table: np.ndarray,
                 picks: tuple[np.ndarray, np.ndarray] | None = None):
        """table (nx, ny, nz, 48) the nodes' values; picks `_cell_picks` of it where already known (the cache)."""
        self.robot = robot
        self.axes_m = tuple(np.asarray(a, dtype=float) for a in axes_m)
        self.shape = tuple(len(a) for a in self.axes_m)
        self._table = table.reshape(-1, table.shape[-1])  # (nodes, 6 + 6 + 36), C order over (x, y, z)
        self._lo = np.array([a[0] for a in self.axes_m])
        self._step = np.array([(a[-1] - a[0]) / max(len(a) - 1, 1) for a in self.axes_m])
        self._hi_cell = np.array(self.shape, dtype=np.intp) - 2
        self._top = np.array(self.shape, dtype=float) - 1.0  # the last node's index: positions clamp to [0, top]
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        self._corners = corners  # (8, 3)
        self._corner_offsets = corners @ self._strides
        self._cell_strides = np.array([(self.shape[1] - 1) * (self.shape[2] - 1), self.shape[2] - 1, 1],
                                      dtype=np.intp)
        self._cell_modes, self._cell_decided = self._cell_picks() if picks is None else picks
        self._cell_decided_u8 = self._cell_decided.astype(np.uint8)  # as the kernel takes it

    def _cell_picks(self) -> tuple[np.ndarray, np.ndarray]:
        """Per grid cell, the mode each axis picks wherever a query falls in it, where that is known in advance:
        (cells, 8, 12) its corners' frequencies (6 axes) and damping ratios (6 axes) of those modes, and
        (cells,) bool, True where every axis's pick is known.

        A mode m whose share of an axis exceeds every other mode's by more than PICK_MARGIN at all eight
        corners of a cell has the largest interpolated share anywhere in it: the interpolation is a convex
        combination of the corners (weights ≥ 0 summing to 1), so the margin carries over, and the rounding of
        the computed sums (each within ~1e-15 of exact: eight products of values ≤ 1) cannot undo it. There
        `axis_modes` interpolates only the 12 values it returns instead of 48 and skips the argmax; the same
        sums over the same corners in the same order give the same floats bit for bit. Elsewhere (an axis
        whose strongest mode changes inside the cell, or two shares within the margin) it interpolates all
        48 and picks as before."""
        nx, ny, nz = self.shape
        cells = np.stack(np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij"),
                         axis=-1).reshape(-1, 3)
        rows = self._table[(cells @ self._strides)[:, None] + self._corner_offsets[None, :]]  # (cells, 8, 48)
        share = rows[:, :, 12:].reshape(len(cells), 8, 6, 6)  # [cell, corner, mode, axis]
        pick = np.argmax(share[:, 0], axis=1)  # (cells, 6): the strongest mode of each axis at corner 0
        best = np.take_along_axis(share, pick[:, None, None, :], axis=2)  # (cells, 8, 1, 6)
        ahead = best - share  # > margin for every other mode at every corner: decided
        ahead[np.broadcast_to(np.arange(6)[None, None, :, None] == pick[:, None, None, :], ahead.shape)] = np.inf
        decided = (ahead > PICK_MARGIN).all(axis=(1, 2)).all(axis=1)  # (cells,)
        f = np.take_along_axis(rows[:, :, :6], np.broadcast_to(pick[:, None, :], (len(cells), 8, 6)), axis=2)
        z = np.take_along_axis(rows[:, :, 6:12], np.broadcast_to(pick[:, None, :], (len(cells), 8, 6)), axis=2)
        return np.ascontiguousarray(np.concatenate([f, z], axis=2)), decided

    @classmethod
    def build(cls, machine: Machine, *, tensions: str = "preload", grid: int | tuple = DEFAULT_GRID,
              preload_n: float | np.ndarray | None = None) -> ModeMap:
        """The map over machine.cfg's printing box. tensions: "preload", the distribution the host streams at
        rest (`CableRobot.inverse`, about machine.cfg's `tension.reference` or preload_n, SET_PRELOAD's
        level, N or (8,) N). grid: nodes per axis (int) or (nx, ny, nz), each ≥ 2."""
        counts = _grid_counts(tensions, grid)
        robot, axes = cls._robot_and_axes(machine, counts, preload_n)
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        poses = np.zeros((len(nodes), 6))
        poses[:, :3] = nodes
        pm = platform_modes(robot, poses)
        share = pm.participation / np.maximum(pm.participation.sum(axis=1, keepdims=True), 1e-300)
        table = np.concatenate([pm.freq_hz, pm.damping_ratio, share.reshape(len(poses), 36)], axis=1)
        return cls(robot, axes, table.reshape(counts + (table.shape[1],)))

    @staticmethod
    def _robot_and_axes(machine: Machine, counts: tuple, preload_n) -> tuple[CableRobot, tuple]:
        robot = CableRobot(machine)
        if preload_n is not None:
            robot.t_ref_n = preload_n
        lo, hi = printing_box(machine)
        return robot, tuple(np.linspace(lo[i], hi[i], counts[i]) for i in range(3))

    @classmethod
    def cached(cls, machine: Machine, *, tensions: str = "preload", grid: int | tuple = DEFAULT_GRID,
               preload_n: float | np.ndarray | None = None, cache_dir: str | os.PathLike | None = None) -> ModeMap:
        """`build`'s map, read from the cache if it holds it, else built and written to it (a few ms against ~50).

        The cache is cache_dir, by default `default_cache_dir()` ($XDG_CACHE_HOME or ~/.cache, then
        cdpr-printer/mode-maps; CDPR_PRINTER_NO_CACHE=1: none). A file is named by the SHA-256 of everything
        the map is computed from (`cache_key`: the machine's values, the arguments, the model's source text,
        numpy's version, whether the compiled inverse is loaded), so a changed machine.cfg or program never reads
        another's map. A file that does not load, fails its zip checksums, holds another key or arrays of
        another shape is built anew and replaced; one that cannot be written is only not cached. Files are
        written whole under a temporary name and renamed into place, so a reader never sees half of one."""
        counts = _grid_counts(tensions, grid)
        folder = default_cache_dir() if cache_dir is None else Path(cache_dir)
        try:
            key = cache_key(machine, tensions, counts, preload_n)
        except TypeError:  # a value the key cannot spell (not one machine.cfg gives): not cached
            folder = None
        if folder is None:
            return cls.build(machine, tensions=tensions, grid=grid, preload_n=preload_n)
        path = folder / f"{key}.npz"
        arrays = read_cached(path, key, counts)
        if arrays is not None:
            robot, axes = cls._robot_and_axes(machine, counts, preload_n)
            return cls(robot, axes, arrays[0], picks=arrays[1:])
        mm = cls.build(machine, tensions=tensions, grid=grid, preload_n=preload_n)
        write_cached(path, key, mm.shape, mm._table, mm._cell_modes, mm._cell_decided)
        return mm

    @property
    def lowest_freq_hz(self) -> float:
        """The least frequency on the grid: a lower bound of every interpolated one (each is a convex combination
        of node values, all at or above their node's lowest mode). The input shaper sizes its common delay by it."""
        return float(self._table[:, 0].min())

    def _cells(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """(cell (N, 3) the grid cell of each pose, clamped to the box; w (N, 8) its trilinear weights, corner order
        `_corners`: per corner, frac on the axes where it is the upper node, 1 − frac elsewhere)."""
        p = as_poses(poses)
        x = np.clip((p[:, :3] - self._lo) / self._step, 0.0, self._top)
        cell = np.minimum(x.astype(np.intp), self._hi_cell)
        hi = x - cell
        lo = 1.0 - hi
        # the product over the three axes in x, y, z order, as a product over a (N, 8, 3) stack would take it
        wxy = np.empty((len(p), 2, 2))
        wxy[:, 0, 0] = lo[:, 0] * lo[:, 1]
        wxy[:, 0, 1] = lo[:, 0] * hi[:, 1]
        wxy[:, 1, 0] = hi[:, 0] * lo[:, 1]
        wxy[:, 1, 1] = hi[:, 0] * hi[:, 1]
        w = np.empty((len(p), 4, 2))
        w[:, :, 0] = wxy.reshape(-1, 4) * lo[:, 2:3]
        w[:, :, 1] = wxy.reshape(-1, 4) * hi[:, 2:3]
        return cell, w.reshape(-1, 8)

    def interpolate(self, poses) -> np.ndarray:
        """(N, 48) the grid's values (6 frequencies, 6 damping ratios, 36 shares [mode, axis]) at N poses."""
        cell, w = self._cells(poses)
        # one gather of the 8 corners' rows and one contraction (the per-corner loop cost twice as much)
        rows = self._table[(cell @ self._strides)[:, None] + self._corner_offsets[None, :]]  # (N, 8, 48)
        return np.einsum("nc,ncv->nv", w, rows)

    def axis_modes(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """poses (N, 6) platform poses m/rad -> (freq_hz (N, 6), damping_ratio (N, 6)): for each platform axis
        x y z a b c the mode an acceleration along it excites most, its frequency and damping there. Where a
        pose's cell decides every pick (`_cell_picks`) only the picked modes' values are interpolated, by the
        compiled loop (model/modes_kernel.pyx) where it was built, else by `_axis_modes_numpy`; elsewhere the
        plain way (`axis_modes_reference`), whose values both give to rounding."""
        if _kernel is None or not _use_kernel:
            return self._axis_modes_numpy(poses)
        p = np.ascontiguousarray(as_poses(poses), dtype=float)
        v = np.empty((len(p), 12))
        undecided = np.zeros(len(p), dtype=np.uint8)
        if _kernel.axis_modes(p, self._lo, self._step, self._top, self._hi_cell, self._cell_strides,
                              self._cell_modes, self._cell_decided_u8, v, undecided):
            open_ = undecided.view(bool)
            f, z = self.axis_modes_reference(p[open_])
            v[open_, :6], v[open_, 6:] = f, z
        return v[:, :6], v[:, 6:]

    def _axis_modes_numpy(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """`axis_modes` in numpy (where the kernel was not built): the decided cells' 12 values by one gather and
        one contraction; the same floats as `axis_modes_reference` gives there."""
        cell, w = self._cells(poses)
        index = cell @ self._cell_strides
        v = np.einsum("nc,ncv->nv", w, self._cell_modes[index])  # (N, 12)
        undecided = ~self._cell_decided[index]
        if undecided.any():
            f, z = self.axis_modes_reference(as_poses(poses)[undecided])
            v[undecided, :6], v[undecided, 6:] = f, z
        return v[:, :6], v[:, 6:]

    def axis_modes_reference(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """`axis_modes` the plain way: all 48 values interpolated, then per axis the mode of largest share."""
        v = self.interpolate(poses)
        share = v[:, 12:].reshape(-1, 6, 6)  # [pose, mode, axis]
        pick = np.argmax(share, axis=1)  # (N, 6 axes)
        return np.take_along_axis(v[:, :6], pick, axis=1), np.take_along_axis(v[:, 6:12], pick, axis=1)

    def all_modes(self, poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated, all six: (freq_hz (N, 6) ascending, damping_ratio (N, 6), share (N, 6, 6) [pose, mode,
        axis]: each mode's fraction of the axis's effective mass). For a shaper that follows more than the
        strongest mode of an axis (optim's x and y each split between its 12 and 15 Hz modes)."""
        v = self.interpolate(poses)
        return v[:, :6], v[:, 6:12], v[:, 12:].reshape(-1, 6, 6)

    def modes_at(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact (not interpolated) at one pose (6,): (freq_hz (6,) ascending, damping_ratio (6,),
        shapes (6, 6): row n is mode n in pose coordinates x y z a b c, largest |entry| 1)."""
        pm = platform_modes(self.robot, np.asarray(pose, dtype=float)[None, :])
        return pm.freq_hz[0], pm.damping_ratio[0], pm.shapes[0]


def _grid_counts(tensions: str, grid) -> tuple[int, int, int]:
    """`ModeMap.build`'s arguments checked: the nodes per axis (nx, ny, nz)."""
    if tensions not in TENSION_CHOICES:
        raise ValueError(f"ModeMap tensions must be one of {', '.join(TENSION_CHOICES)}, got {tensions!r}")
    counts = (grid,) * 3 if isinstance(grid, int) else tuple(int(g) for g in grid)
    if len(counts) != 3 or min(counts) < 2:
        raise ValueError(f"ModeMap grid must be an int or 3 ints, each at least 2, got {grid!r}")
    return counts
