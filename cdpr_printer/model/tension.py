"""Wrench matrix and tension distribution for 8 cables and 6 DoF (§3.1.3, eqs. 23–31).

Equilibrium (eq. 26): W t = −w_ext with W = J^t (6 × 8, eq. 24), t_min ≤ t ≤ t_max.
The solution set is t = t_p + H λ, λ ∈ R² (eq. 27): a convex polygon in the λ plane.

Two methods:
- `closed_form` — eqs. 29–31 (Pott & Bruckmann): t = t_m − W⁺(w_ext + W t_m), then clipped to the bounds
  (the clipped tensions no longer balance the wrench, as the paper says).
- `exact` — the tensions closest, in the Euclidean norm, to a reference t_ref among all that balance the
  wrench within the bounds: the projection of λ* = Hᵀ(t_ref − t_p) onto the polygon. It finds a solution
  whenever one exists (the projection lies on an edge or a vertex if λ* is outside), reports when none
  does, and varies continuously along a path because the projection onto a convex set is continuous.
  With t_ref = t_m and λ* inside the polygon it equals the unclipped closed form.
All functions are vectorised over N poses; W has shape (N, 6, 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FEAS_TOL_N = 1e-9


def wrench_rows(ux, uy, uz, rx, ry, rz) -> np.ndarray:
    """Eq. 24 cable-major: (6, 8, N) from (8, N) unit vectors u_i (B_i → A_i) and lever arms r_i = B_i − C;
    row k of W for every pose. `exact` works on this layout (each step is one elementwise pass over N)."""
    w = np.empty((6, *ux.shape))
    w[0], w[1], w[2] = ux, uy, uz
    np.multiply(ry, uz, out=w[3])
    w[3] -= rz * uy
    np.multiply(rz, ux, out=w[4])
    w[4] -= rx * uz
    np.multiply(rx, uy, out=w[5])
    w[5] -= ry * ux
    return w


def wrench_matrix(ux, uy, uz, rx, ry, rz) -> np.ndarray:
    """Eq. 24 from (8, N) unit vectors u_i (B_i → A_i) and lever arms r_i = B_i − C: (N, 6, 8)."""
    return np.ascontiguousarray(wrench_rows(ux, uy, uz, rx, ry, rz).transpose(2, 0, 1))


@dataclass
class TensionResult:
    """Tensions (N, 8) in N; feasible (N,) bool; margin_n (N,): distance of the tensions to the nearest
    bound (negative if outside); limiting (N, 8) bool: cables at or past a bound (of those infeasible,
    the cables whose bounds conflict)."""

    tension_n: np.ndarray
    feasible: np.ndarray
    margin_n: np.ndarray
    limiting: np.ndarray


def _decompose(w: np.ndarray, w_ext: np.ndarray):
    """Particular solution t_p (N, 8) of W t = −w_ext (minimum norm) and an orthonormal kernel basis
    H (N, 8, 2), from one QR of Wᵀ. A singular W (a wrench no cable can balance: R1 has a zero pivot) would
    stop the solve; its pivot is raised to eps times the pose's largest, as an ill-conditioned W's already is
    by rounding, so t_p comes out enormous and the bounds mark the pose infeasible."""
    q, r = np.linalg.qr(np.transpose(w, (0, 2, 1)), mode="complete")  # Wᵀ = Q R, Q (N,8,8)
    r1 = r[:, :6, :]  # (N, 6, 6) upper triangular
    pivots = np.abs(np.diagonal(r1, axis1=1, axis2=2))
    floor = np.finfo(float).eps * np.maximum(pivots.max(axis=1, keepdims=True), np.finfo(float).tiny)
    zero = pivots < floor
    if zero.any():
        n, k = np.nonzero(zero)
        r1[n, k, k] = floor[n, 0]
    # W = R1ᵀ Q1ᵀ, so t_p = Q1 R1⁻ᵀ (−w_ext)
    y = np.linalg.solve(np.transpose(r1, (0, 2, 1)), -w_ext[..., None])[..., 0]
    t_p = np.einsum("nij,nj->ni", q[:, :, :6], y)
    return t_p, q[:, :, 6:]


def closed_form(w: np.ndarray, w_ext: np.ndarray, t_min: float, t_max: float) -> TensionResult:
    """Eqs. 29–31 with the paper's clipping."""
    t_m = 0.5 * (t_min + t_max)
    t_p, h = _decompose(w, w_ext + t_m * w.sum(axis=2))
    # t_v = −W⁺(w_ext + W t_m) is the minimum-norm solution of W t_v = −(w_ext + W t_m)
    t = t_m + t_p
    raw = t.copy()
    np.clip(t, t_min, t_max, out=t)
    feasible = np.all((raw >= t_min - _FEAS_TOL_N) & (raw <= t_max + _FEAS_TOL_N), axis=1)
    margin = np.minimum(raw - t_min, t_max - raw).min(axis=1)
    limiting = (raw <= t_min + _FEAS_TOL_N) | (raw >= t_max - _FEAS_TOL_N)
    return TensionResult(t, feasible, margin, limiting)


def exact(w: np.ndarray, w_ext: np.ndarray, t_min: float, t_max: float,
          t_ref: float | None = None) -> TensionResult:
    """The feasible tensions nearest to t_ref (default the mid tension of eq. 30).

    w (N, 6, 8) in any memory order (a (N, 6, 8) view of `wrench_rows` is the fast one). The unconstrained
    optimum comes from `_nearest_balanced` (a 6 × 6 Cholesky solve); poses where it leaves the bounds, or whose
    W Wᵀ is not safely positive definite, are solved again from the QR of `_decompose` and, if still outside,
    projected onto the polygon (`_project_onto_polygon`)."""
    if t_ref is None:
        t_ref = 0.5 * (t_min + t_max)
    t, solved = _nearest_balanced(w.transpose(1, 2, 0), w_ext, t_ref)
    ok = solved & np.all((t >= t_min - _FEAS_TOL_N) & (t <= t_max + _FEAS_TOL_N), axis=1)
    feasible = ok.copy()
    limiting = np.zeros(t.shape, dtype=bool)
    bad = np.flatnonzero(~ok)
    if bad.size:
        t_p, h = _decompose(w[bad], w_ext[bad])
        lam = np.einsum("nij,ni->nj", h, t_ref - t_p)
        tb = t_p + np.einsum("nij,nj->ni", h, lam)
        okb = np.all((tb >= t_min - _FEAS_TOL_N) & (tb <= t_max + _FEAS_TOL_N), axis=1)
        out = np.flatnonzero(~okb)
        if out.size:
            tb[out], fb, lb = _project_onto_polygon(t_p[out], h[out], lam[out], t_min, t_max)
            okb[out] = fb
            limiting[bad[out]] = lb
        t[bad] = tb
        feasible[bad] = okb
    margin = np.minimum(t - t_min, t_max - t).min(axis=1)
    limiting |= feasible[:, None] & ((t <= t_min + 1e-6) | (t >= t_max - 1e-6))
    return TensionResult(t, feasible, margin, limiting)


# a pivot of W Wᵀ's Cholesky factor must keep this share of its diagonal entry (the share does not change when
# W's rows are scaled, forces against moments); poses below it go to the QR. The robots' poses keep ≥ 0.19 even
# far outside the workspace (cond W ≤ 75); random W that pass have cond W ≲ 1e3 and errors ≤ 1e-12 relative.
_CHOL_MIN_SHARE = 1e-2
_LOWER = [(k, j) for k in range(6) for j in range(k + 1)]


def _nearest_balanced(rows: np.ndarray, w_ext: np.ndarray, t_ref):
    """The tensions nearest to t_ref that balance the wrench, t = t_ref − Wᵀ(W Wᵀ)⁻¹(W t_ref + w_ext): (N, 8),
    and (N,) bool where W Wᵀ = L Lᵀ has every pivot above _CHOL_MIN_SHARE × its diagonal entry (elsewhere t is
    not meaningful). rows (6, 8, N) is W cable-major; the Cholesky factor and both triangular solves run as
    elementwise passes over the N poses.

    This is the vector t_p + H Hᵀ(t_ref − t_p) of the QR (the orthogonal projection of t_ref onto the affine set
    W t = −w_ext) by another route: the two agree to rounding, ~1e-15 relative with the condition numbers of
    W in the workspace (≈ 20), ≤ 1e-12 for any W it accepts (tests/test_tension.py compares them)."""
    n = rows.shape[2]
    tr = np.broadcast_to(np.asarray(t_ref, dtype=float), (rows.shape[1],))
    m = np.empty((6, 6, n))  # W Wᵀ: its lower triangle (all the factorisation reads), row by row
    for k in range(6):
        np.einsum("in,jin->jn", rows[k], rows[:k + 1], out=m[k, :k + 1])
    b = np.einsum("kin,i->kn", rows, tr)
    b += w_ext.T
    # Cholesky W Wᵀ = L Lᵀ into m's lower triangle, column by column; the sums of products by einsum
    # (no temporaries)
    solved = np.ones(n, dtype=bool)
    for k in range(6):
        s = m[k, k] - np.einsum("jn,jn->n", m[k, :k], m[k, :k]) if k else m[k, k].copy()
        solved &= s > _CHOL_MIN_SHARE * m[k, k]
        np.sqrt(np.where(solved, s, 1.0), out=m[k, k])
        if k < 5:
            if k:
                m[k + 1:, k] -= np.einsum("rjn,jn->rn", m[k + 1:, :k], m[k, :k])
            m[k + 1:, k] /= m[k, k]
    y = b
    for k in range(6):  # L z = b
        if k:
            y[k] -= np.einsum("jn,jn->n", m[k, :k], y[:k])
        y[k] /= m[k, k]
    for k in range(5, -1, -1):  # Lᵀ y = z
        if k < 5:
            y[k] -= np.einsum("jn,jn->n", m[k + 1:, k], y[k + 1:])
        y[k] /= m[k, k]
    t = tr[:, None] - np.einsum("kin,kn->in", rows, y)
    return t.T, solved


def _polygon_lines(t_p, h, t_min, t_max):
    """The 16 half-planes g·λ ≤ c of lo ≤ t_p + Hλ ≤ hi, normalised so that |g| = 1 (c in N)."""
    g = np.concatenate([h, -h], axis=1)  # (M, 16, 2)
    c = np.concatenate([t_max - t_p, t_p - t_min], axis=1)  # (M, 16)
    norm = np.linalg.norm(g, axis=2)
    norm = np.where(norm < 1e-12, 1e-12, norm)
    return g / norm[..., None], c / norm


_PAIRS = np.array([(i, j) for i in range(16) for j in range(i + 1, 16) if (j - i) != 8])


def _project_onto_polygon(t_p, h, lam_star, t_min, t_max):
    """For poses whose λ* lies outside the polygon: the nearest feasible λ (an edge or a vertex)."""
    m = t_p.shape[0]
    g, c = _polygon_lines(t_p, h, t_min, t_max)
    # edge candidates: λ* projected onto each line
    viol = np.einsum("mkj,mj->mk", g, lam_star) - c
    edge = lam_star[:, None, :] - viol[..., None] * g
    # vertex candidates: intersections of two non-parallel lines
    g1, g2 = g[:, _PAIRS[:, 0]], g[:, _PAIRS[:, 1]]
    c1, c2 = c[:, _PAIRS[:, 0]], c[:, _PAIRS[:, 1]]
    det = g1[..., 0] * g2[..., 1] - g1[..., 1] * g2[..., 0]
    safe = np.abs(det) > 1e-12
    det = np.where(safe, det, 1.0)
    vx = (c1 * g2[..., 1] - c2 * g1[..., 1]) / det
    vy = (g1[..., 0] * c2 - g2[..., 0] * c1) / det
    vert = np.stack([vx, vy], axis=-1)
    cand = np.concatenate([edge, vert], axis=1)  # (M, 16 + 112, 2)
    slack = np.einsum("mkj,mqj->mqk", g, cand) - c[:, None, :]  # (M, Q, 16)
    worst = slack.max(axis=2)
    worst[:, 16:] = np.where(safe, worst[:, 16:], np.inf)
    feasible_cand = worst <= 1e-9
    dist = np.sum((cand - lam_star[:, None, :]) ** 2, axis=2)
    dist = np.where(feasible_cand, dist, np.inf)
    best = np.argmin(dist, axis=1)
    found = np.isfinite(dist[np.arange(m), best])
    # no feasible point: report the least-violating vertex and the cables it violates
    least = np.argmin(worst, axis=1)
    pick = np.where(found, best, least)
    lam = cand[np.arange(m), pick]
    t = t_p + np.einsum("mij,mj->mi", h, lam)
    s = slack[np.arange(m), pick]  # (M, 16)
    limiting = np.zeros(t.shape, dtype=bool)
    if (~found).any():
        worst_pick = worst[np.arange(m), pick]
        tight = s >= worst_pick[:, None] - 1e-9
        limiting = (tight[:, :8] | tight[:, 8:]) & ~found[:, None]
    return t, found, limiting


def gravity_wrench(mass_kg: float, cog_world_m: np.ndarray, g: float = 9.81) -> np.ndarray:
    """(N, 6) external wrench of gravity about the platform origin: F = (0, 0, −m g), M = r_cog × F.

    cog_world_m: (N, 3) the centre of gravity relative to the platform origin, in the robot frame.
    """
    f = np.zeros_like(cog_world_m)
    f[:, 2] = -mass_kg * g
    return np.concatenate([f, np.cross(cog_world_m, f)], axis=1)


def mark_tension_failures(kind, cable, amount, tension_ok, limiting, margin_n) -> None:
    """Into a robot's limit arrays (N,) (kind codes as CableRobot.LIMIT_KINDS): a tension failure is a pose's
    first limit (kind 1), its cable the first one flagged as limiting (-1 if none is singled out), its amount
    how far the best tensions miss the bounds (0 when margin_n is None)."""
    bad = ~tension_ok
    if not bad.any():
        return
    idx = np.flatnonzero(bad)
    flagged = limiting[idx]
    kind[idx] = 1
    cable[idx] = np.where(flagged.any(axis=1), np.argmax(flagged, axis=1), -1)
    amount[idx] = 0.0 if margin_n is None else np.maximum(-margin_n[idx], 0.0)
