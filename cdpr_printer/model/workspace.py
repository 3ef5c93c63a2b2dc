"""Workspace analysis: which nozzle positions are feasible, and the largest feasible printing box.

A position is feasible when the platform pose there (nozzle tip minus R·tool_offset) has tensions within
[t_min + margin, t_max − margin], its cables within their winches' capacity and its motors within their
torque (`CableRobot.check_poses`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from cdpr_printer.model.robot import CableRobot
from cdpr_printer.pose import rotation_matrices


@dataclass
class WorkspaceReport:
    step_m: float
    orientation_rad: np.ndarray
    axes_m: tuple  # grid coordinates along x, y, z (nozzle tip, robot frame)
    feasible: np.ndarray  # (nx, ny, nz) bool
    margin_n: np.ndarray  # (nx, ny, nz)
    reasons: Counter
    box_min_m: np.ndarray
    box_max_m: np.ndarray
    box_feasible: bool
    box_min_margin_n: float
    largest_box_m: tuple | None  # (min (3,), max (3,)) centred in x and y


def tip_to_platform(robot: CableRobot, tips_m: np.ndarray, orientation_rad) -> np.ndarray:
    """(N, 3) nozzle tip positions → (N, 6) platform poses with the given orientation [a, b, c]."""
    n = len(tips_m)
    poses = np.zeros((n, 6))
    poses[:, 3:] = orientation_rad
    rot = rotation_matrices(poses)
    poses[:, :3] = tips_m - rot @ robot.machine.platform.tool_offset_m
    return poses


def analyse(robot: CableRobot, step_m: float = 0.025, extent_m: float = 0.45,
            orientation_rad=(0.0, 0.0, 0.0), margin_n: float | None = None) -> WorkspaceReport:
    """Grid over the cube [−extent, extent]³ (nozzle tip) plus the configured printing box."""
    vol = robot.machine.volume
    orient = np.asarray(orientation_rad, dtype=float)
    ax = np.arange(-extent_m, extent_m + 1e-12, step_m)
    gx, gy, gz = np.meshgrid(ax, ax, ax, indexing="ij")
    tips = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    chk = robot.check_poses(tip_to_platform(robot, tips, orient), margin_n)
    shape = gx.shape
    feasible = chk.ok.reshape(shape)
    reasons = Counter(r for r in chk.reason if r)

    # the configured printing box, sampled at the same step including its faces
    bx = [np.unique(np.append(np.arange(lo, hi, step_m), hi))
          for lo, hi in zip(vol.box_min_m, vol.box_max_m, strict=True)]
    bgrid = np.stack([g.ravel() for g in np.meshgrid(*bx, indexing="ij")], axis=1)
    bchk = robot.check_poses(tip_to_platform(robot, bgrid, orient), margin_n)
    return WorkspaceReport(
        step_m=step_m, orientation_rad=orient, axes_m=(ax, ax, ax), feasible=feasible,
        margin_n=chk.margin_n.reshape(shape), reasons=reasons, box_min_m=vol.box_min_m,
        box_max_m=vol.box_max_m, box_feasible=bool(bchk.ok.all()),
        box_min_margin_n=float(bchk.margin_n.min()), largest_box_m=largest_box(feasible, ax))


def largest_box(feasible: np.ndarray, ax: np.ndarray):
    """The largest box centred in x and y whose every grid point is feasible: (min, max) or None.

    For each half-width h the square layers at every z are tested; the longest run of fully feasible
    layers gives the height. The box of largest volume wins.
    """
    n = len(ax)
    centre = int(np.argmin(np.abs(ax)))
    best = None
    best_vol = 0.0
    for k in range(0, min(centre, n - 1 - centre) + 1):
        sl = slice(centre - k, centre + k + 1)
        layer_ok = feasible[sl, sl, :].all(axis=(0, 1))
        run = 0
        for j in range(n):
            run = run + 1 if layer_ok[j] else 0
            if run >= 2:
                width = ax[centre + k] - ax[centre - k]
                vol = max(width, 1e-12) ** 2 * (ax[j] - ax[j - run + 1])
                if vol > best_vol:
                    best_vol = vol
                    best = (np.array([ax[centre - k], ax[centre - k], ax[j - run + 1]]),
                            np.array([ax[centre + k], ax[centre + k], ax[j]]))
    return best
