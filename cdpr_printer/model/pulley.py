"""Frame exit pulleys: the inverse model with swivelling pulleys of §3.1.1 (eqs. 1–11).

Arrays are laid out cable-major, (8, N): one row per cable, one column per pose, so every step is a
plain elementwise numpy operation over contiguous rows.

Orientation convention (Figure 13). The pulley frame R_Pi has its origin at P_i, the point where the cable
runs onto the pulley from the winch side; e_zi is the swivel axis and points away from the winch side, so
the cable leaves P_i towards the winch along -e_zi. The support swivels by α_p about e_zi (eq. 2); the
pulley centre M_i lies at r_p along e_x2i (eq. 4); A_i, where the cable leaves the pulley towards the
platform, follows eq. 8 as printed. The wrap angle is the one that makes the segment A_iB_i tangent to
the pulley, β_p = arccos(z_PB / d) + arcsin(r_p / d). Eq. 6 as printed, π − arccos(z_PB/d) − arcsin(r_p/d),
is the same angle for the opposite orientation of e_zi; with eq. 8 as printed it is not tangent, which
`tests/test_pulley.py` checks for ours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PulleyGeometry:
    """Result of `pulley_geometry` for 8 cables × N poses (all (8, N), lengths in m, angles in rad)."""

    alpha: np.ndarray  # swivel angle α_p, eq. 2
    beta: np.ndarray  # wrap angle β_p
    span_m: np.ndarray  # l_i = |A_i B_i|, eq. 10
    l_robot_m: np.ndarray  # r_p β_p + l_i, eq. 11
    ux: np.ndarray  # u_i in the robot frame: unit vector from B_i towards A_i (eq. 9)
    uy: np.ndarray
    uz: np.ndarray


def pulley_geometry(bx, by, bz, px, py, pz, rot, r_p) -> PulleyGeometry:
    """Eqs. 1–11 for platform anchors B_i given in the robot frame.

    bx, by, bz: (8, N) anchor positions in m. px, py, pz: (8, 1) pulley points P_i.
    rot: (8, 3, 3) R_0Pi. r_p: (8, 1) effective pulley radius (pulley + cable radius).
    """
    dx, dy, dz = bx - px, by - py, bz - pz
    r = [[rot[:, i, j][:, None] for j in range(3)] for i in range(3)]
    # eq. 1: p_i b_i in the pulley frame
    x = r[0][0] * dx + r[0][1] * dy + r[0][2] * dz
    y = r[1][0] * dx + r[1][1] * dy + r[1][2] * dz
    z = r[2][0] * dx + r[2][1] * dy + r[2][2] * dz
    alpha = np.arctan2(y, x)  # eq. 2
    rho = np.hypot(x, y)  # distance from the swivel axis: x_PB in R_P2i
    # eqs. 4–5: M_i at (r_p, 0, 0) in R_P2i
    mx = rho - r_p
    d = np.sqrt(mx * mx + z * z)
    beta = np.arccos(np.clip(z / d, -1.0, 1.0)) + np.arcsin(np.clip(r_p / d, -1.0, 1.0))
    cb, sb = np.cos(beta), np.sin(beta)
    # eq. 8 in R_P2i: A = M + (-r_p cos β, 0, r_p sin β)
    ax2 = r_p * (1.0 - cb)
    az = r_p * sb
    # eqs. 9–10: the segment A→B
    sx2 = rho - ax2
    sz = z - az
    span = np.sqrt(sx2 * sx2 + sz * sz)
    l_robot = r_p * beta + span  # eq. 11
    # u = (A - B)/|A - B|, back to the robot frame through R_P2iP_i then R_0Pi^T
    ca, sa = np.cos(alpha), np.sin(alpha)
    inv = 1.0 / span
    u2 = -sx2 * inv
    uzp = -sz * inv
    uxp, uyp = ca * u2, sa * u2
    ux = r[0][0] * uxp + r[1][0] * uyp + r[2][0] * uzp
    uy = r[0][1] * uxp + r[1][1] * uyp + r[2][1] * uzp
    uz = r[0][2] * uxp + r[1][2] * uyp + r[2][2] * uzp
    return PulleyGeometry(alpha, beta, span, l_robot, ux, uy, uz)


def tangent_points(bx, by, bz, px, py, pz, rot, r_p):
    """A_i and M_i in the robot frame ((8, N) each component) — for tests, plots and interference checks."""
    g = pulley_geometry(bx, by, bz, px, py, pz, rot, r_p)
    ca, sa = np.cos(g.alpha), np.sin(g.alpha)
    ax2 = r_p * (1.0 - np.cos(g.beta))
    azp = r_p * np.sin(g.beta)
    a_pulley = (ca * ax2, sa * ax2, azp)
    m_pulley = (ca * r_p + 0 * azp, sa * r_p + 0 * azp, 0 * azp)
    rt = np.transpose(rot, (0, 2, 1))

    def to_robot(v):
        out = []
        for i in range(3):
            out.append(px * (i == 0) + py * (i == 1) + pz * (i == 2)
                       + rt[:, i, 0][:, None] * v[0] + rt[:, i, 1][:, None] * v[1]
                       + rt[:, i, 2][:, None] * v[2])
        return tuple(out)

    return to_robot(a_pulley), to_robot(m_pulley)
