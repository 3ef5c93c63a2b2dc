"""Platform poses: position (m) and orientation A, B, C (rad) about x, y, z, R_0E = Rz(C)·Ry(B)·Rx(A).

A pose array has shape (N, 6): [x, y, z, a, b, c]. Rotations are returned as the nine components
r[i][j] (each (N,)) so that callers can work in structure-of-arrays layout (`rotation_components`), or as
(N, 3, 3): `rotation_matrices(poses (N, 6))`, `rotation_from_angles(abc (N, 3))`.
"""

from __future__ import annotations

import numpy as np


def as_poses(poses) -> np.ndarray:
    """(6,) or (N, 6) array-like -> (N, 6) float array."""
    p = np.asarray(poses, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 6:
        raise ValueError(f"poses must have shape (N, 6), got {p.shape}")
    return p


def rotation_components(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Rz(c)·Ry(b)·Rx(a) as a 3×3 nested tuple of (N,) arrays."""
    ca, sa = np.cos(a), np.sin(a)
    cb, sb = np.cos(b), np.sin(b)
    cc, sc = np.cos(c), np.sin(c)
    return (
        (cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa),
        (sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa),
        (-sb, cb * sa, cb * ca),
    )


def rotation_from_angles(abc) -> np.ndarray:
    """(N, 3) angles [a, b, c] in rad -> (N, 3, 3) rotation matrices Rz(c)·Ry(b)·Rx(a)."""
    abc = np.asarray(abc, dtype=float)
    r = rotation_components(abc[:, 0], abc[:, 1], abc[:, 2])
    return np.stack([np.stack(row, axis=-1) for row in r], axis=-2)


def rotation_matrices(poses) -> np.ndarray:
    """(N, 6) poses -> (N, 3, 3) rotation matrices R_0E (`rotation_from_angles` of their last three columns)."""
    return rotation_from_angles(as_poses(poses)[:, 3:])


def angular_velocity(poses, pose_rates) -> np.ndarray:
    """(N, 3) robot-frame angular velocity ω for Euler-angle rates [ȧ, ḃ, ċ] of (N, 6) poses."""
    p = as_poses(poses)
    q = as_poses(pose_rates)
    b, c = p[:, 4], p[:, 5]
    da, db, dc = q[:, 3], q[:, 4], q[:, 5]
    cb, sb, cc, sc = np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    # ω = ċ·z + ḃ·Rz(c)·y + ȧ·Rz(c)·Ry(b)·x
    wx = -sc * db + cc * cb * da
    wy = cc * db + sc * cb * da
    wz = dc - sb * da
    return np.stack([wx, wy, wz], axis=-1)


def pose_from_matrix(position_m, rotation) -> np.ndarray:
    """(3,) position and a 3×3 rotation -> (6,) pose [x, y, z, a, b, c] (b in [-π/2, π/2])."""
    r = np.asarray(rotation, dtype=float)
    b = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    a = np.arctan2(r[2, 1], r[2, 2])
    c = np.arctan2(r[1, 0], r[0, 0])
    return np.concatenate([np.asarray(position_m, dtype=float), [a, b, c]])
