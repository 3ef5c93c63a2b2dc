"""Quintic corner blends: replace a sharp corner by a C2 curve that stays within a tolerance.

At a corner C between unit directions u1 (in) and u2 (out), the blend leaves the first line at
A = C − d·u1 and joins the second at B = C + d·u2 along the quintic Bézier with control points
    A,  C − d/2·u1,  C,  C,  C + d/2·u2,  B.
Its first three control points are collinear along u1 (and the last three along u2), so at both ends
the tangent is the line's and the curvature is zero: position, velocity and acceleration stay continuous
(C2) when the planner runs the blend at constant speed. The curve is symmetric; its point furthest from
the corner is the middle, p(½) = C + 7d/64·(u2 − u1), at 7d/32·sin(θ/2) from C, θ the turning angle;
the rest of the curve is nearer the original path still. So d = tol·32 / (7·sin(θ/2)) keeps it within tol.
Collected, the Bernstein sum is p(σ) = C − F(σ)·d·u1 + F(1 − σ)·d·u2 with F(σ) = (1 − σ)⁴·(1 + 1.5·σ): the
planner's arc-length tables and the sampled points and directions use that form (`frames`, `arc_length_table`,
`point_and_direction`), `evaluate` and `derivative` the general one (the same to rounding).
Shapes: control points (M, 6, 3), parameters (M,) or (M, K); units are the caller's (metres).
"""

from __future__ import annotations

import math
from itertools import repeat

import numpy as np

# Binomial coefficients of the degree-5 and degree-4 Bernstein bases.
_C5 = np.array([1.0, 5.0, 10.0, 10.0, 5.0, 1.0])
_C4 = np.array([1.0, 4.0, 6.0, 4.0, 1.0])
_C3 = np.array([1.0, 3.0, 3.0, 1.0])
MID_DEVIATION = 7.0 / 32.0  # |p(½) − C| / (d·sin(θ/2))
TABLE_POINTS = 65  # arc-length table knots per blend


def blend_distance(tolerance: float, turn_angle_rad: float) -> float:
    """Distance d from the corner at which a blend must start to stay within tolerance of it."""
    s = math.sin(0.5 * turn_angle_rad)
    if s <= 0.0:
        return math.inf
    return tolerance / (MID_DEVIATION * s)


def control_points(corner, u_in, u_out, d) -> np.ndarray:
    """Bézier control points (M, 6, 3) of blends at corners (M, 3) with unit directions (M, 3), d (M,)."""
    corner = np.atleast_2d(np.asarray(corner, dtype=float))
    u_in = np.atleast_2d(np.asarray(u_in, dtype=float))
    u_out = np.atleast_2d(np.asarray(u_out, dtype=float))
    d = np.atleast_1d(np.asarray(d, dtype=float))[:, None]
    ctrl = np.empty((corner.shape[0], 6, 3))
    ctrl[:, 0] = corner - d * u_in
    ctrl[:, 1] = corner - 0.5 * d * u_in
    ctrl[:, 2] = corner
    ctrl[:, 3] = corner
    ctrl[:, 4] = corner + 0.5 * d * u_out
    ctrl[:, 5] = corner + d * u_out
    return ctrl


def _bernstein(sigma: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """Bernstein basis (…, n+1) at sigma (…)."""
    n = len(coeffs) - 1
    s = sigma[..., None]
    k = np.arange(n + 1)
    return coeffs * s**k * (1.0 - s) ** (n - k)


def evaluate(ctrl: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Points (M, 3), or (M, K, 3) for sigma (M, K), of the blends at parameters sigma in [0, 1]."""
    b = _bernstein(sigma, _C5)
    if sigma.ndim == 1:
        return np.einsum("mk,mkc->mc", b, ctrl)
    return np.einsum("mjk,mkc->mjc", b, ctrl)


def derivative(ctrl: np.ndarray, sigma: np.ndarray, order: int = 1) -> np.ndarray:
    """d^order p / dσ^order at sigma, same shapes as `evaluate`; order 1, 2 or 3."""
    diff = ctrl
    scale = 1.0
    for n in range(5, 5 - order, -1):
        diff = np.diff(diff, axis=1)
        scale *= n
    coeffs = {1: _C4, 2: _C3, 3: np.array([1.0, 2.0, 1.0])}[order]
    b = _bernstein(sigma, coeffs)
    if sigma.ndim == 1:
        return scale * np.einsum("mk,mkc->mc", b, diff)
    return scale * np.einsum("mjk,mkc->mjc", b, diff)


def _quadrature(knots: int):
    """Gauss-Legendre nodes (4 per knot interval) on [0, 1] and, at the nodes of the first half of the intervals
    (the middle one included when their count is odd), w²·G and w²·H (w the node's weight): a blend's speed
    there is |p'(σ)| = d·sqrt(G + H·cos θ) (`arc_length_table`), so w·|p'| = d·sqrt(w²·G + w²·H·cos θ)."""
    sigma = np.linspace(0.0, 1.0, knots)
    x, w = np.polynomial.legendre.leggauss(4)
    h = sigma[1] - sigma[0]
    half = knots // 2  # intervals computed: ceil((knots − 1) / 2)
    nodes = (sigma[:half, None] + 0.5 * h * (x + 1.0)).ravel()
    weights = np.tile(w * 0.5 * h, half)
    g_in, g_out = _speed_weights(nodes)
    w2 = weights * weights
    return sigma, w2 * (g_in * g_in + g_out * g_out), w2 * (2.0 * g_in * g_out)


def _speed_weights(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(g_in, g_out) at sigma: dp/dσ = g_in·(C − A) + g_out·(B − C) for a blend of the module's form (the five
    control-point differences of the Bernstein derivative are d/2·u1, d/2·u1, 0, d/2·u2, d/2·u2)."""
    q = 1.0 - sigma
    return 2.5 * q * q * q * (1.0 + 3.0 * sigma), 2.5 * sigma * sigma * sigma * (1.0 + 3.0 * q)


_QUADRATURE = {TABLE_POINTS: _quadrature(TABLE_POINTS)}


def frames(ctrl: np.ndarray) -> np.ndarray:
    """(M, 3, 3): each blend's corner C and the vectors C − A = d·u1 and B − C = d·u2, from its control points
    (M, 6, 3) of the module's form (A, C − d/2·u1, C, C, C + d/2·u2, B)."""
    out = np.empty((ctrl.shape[0], 3, 3))
    corner = ctrl[:, 2]
    out[:, 0] = corner
    np.subtract(corner, ctrl[:, 0], out=out[:, 1])
    np.subtract(ctrl[:, 5], corner, out=out[:, 2])
    return out


def arc_length_table(ctrl: np.ndarray, knots: int = TABLE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(sigma (knots,), s (M, knots)): cumulative arc length at uniform σ knots, by 4-point Gauss-Legendre, of
    blends of the module's form (control points (M, 6, 3)).

    Their speed is |p'(σ)| = d·sqrt(G(σ) + H(σ)·cos θ) with G = g_in² + g_out², H = 2·g_in·g_out
    (`_speed_weights`; |C − A| = |B − C| = d, cos θ = u1·u2), one product, sum and root per node; and the
    curve is symmetric (p(1 − σ) mirrors p(σ)), so the second half of the knot intervals repeats the first
    half's lengths in reverse. The four nodes of an interval are added in index order."""
    if knots not in _QUADRATURE:
        _QUADRATURE[knots] = _quadrature(knots)
    sigma, w2g, w2h = _QUADRATURE[knots]
    m = ctrl.shape[0]
    f = frames(ctrl)
    d_in, d_out = f[:, 1], f[:, 2]
    a = np.sqrt(np.einsum("ij,ij->i", d_in, d_in))
    b = np.sqrt(np.einsum("ij,ij->i", d_out, d_out))
    ab = a * b
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.where(ab > 0.0, np.einsum("ij,ij->i", d_in, d_out) / ab, 1.0)
    np.clip(cos, -1.0, 1.0, out=cos)
    speed = np.multiply.outer(cos, w2h)  # w·|p'|/d at the first half's nodes (M, 4·half)
    speed += w2g
    np.sqrt(speed, out=speed)
    r = speed.reshape(m, -1, 4)
    intervals = knots - 1
    half = r.shape[1]
    pieces = np.empty((m, intervals))
    first = pieces[:, :half]
    np.add(r[..., 0], r[..., 1], out=first)
    first += r[..., 2]
    first += r[..., 3]
    pieces[:, half:] = first[:, intervals - half - 1::-1] if intervals > half else first[:, :0]
    pieces *= (0.5 * (a + b))[:, None]
    s = np.zeros((m, knots))
    np.cumsum(pieces, axis=1, out=s[:, 1:])
    return sigma, s


def sigma_at(table_s: np.ndarray, s: np.ndarray) -> np.ndarray:
    """σ (N,) at arc lengths s (N,) for rows of table_s (N, knots), one row per sample."""
    knots = table_s.shape[1]
    idx = np.empty(s.shape, dtype=np.intp)
    # Per-row search: table rows are monotone; a vectorised count is cheap for 129 knots.
    idx[:] = (table_s <= s[:, None]).sum(axis=1) - 1
    np.clip(idx, 0, knots - 2, out=idx)
    rows = np.arange(s.size)
    s0 = table_s[rows, idx]
    s1 = table_s[rows, idx + 1]
    frac = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
    return (idx + np.clip(frac, 0.0, 1.0)) / (knots - 1)


def sigma_at_rows(table_flat: np.ndarray, knots: int, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """`sigma_at(table[rows], s)`, bit for bit, from the tables raveled (table_flat (R·knots,)) without
    gathering whole rows: the count of a row's knots at or below s (rows are nondecreasing) by a branchless
    binary search, then the same interpolation."""
    base = rows * knots
    if knots >= 3 and (knots - 1) & (knots - 2) == 0:
        # knots − 2 = 2^n − 1 interior knots (65 = TABLE_POINTS): the interval index is the count of the
        # interior knots at or below s (the clip of the general search below, for nondecreasing rows), found
        # by n halvings that never leave the row, so no bounds test and no clip.
        at = base.copy()
        step = (knots - 1) >> 1
        while step:
            at += step * (table_flat.take(at + step) <= s)
            step >>= 1
        idx = at - base
        s0 = table_flat.take(at)
        s1 = table_flat.take(at + 1)
        frac = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
        return (idx + np.clip(frac, 0.0, 1.0)) / (knots - 1)
    count = np.zeros(s.shape, dtype=np.intp)
    step = 1 << (knots.bit_length() - 1)
    while step:
        cand = count + step
        ok = cand <= knots
        probe = table_flat.take(base + np.minimum(cand, knots) - 1)
        count += step * (ok & (probe <= s))
        step >>= 1
    idx = count - 1
    np.clip(idx, 0, knots - 2, out=idx)
    at = base + idx
    s0 = table_flat.take(at)
    s1 = table_flat.take(at + 1)
    frac = np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
    return (idx + np.clip(frac, 0.0, 1.0)) / (knots - 1)


def point_and_direction(frame: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), unit tangents (N, 3)) of blends at sigma (N,), each given by its `frames` row (N, 3, 3):
    the Bernstein sum of the module's control points collected, p = C − F(σ)·(C − A) + F(1 − σ)·(B − C) with
    F(σ) = (1 − σ)⁴·(1 + 1.5·σ), and p' = g_in·(C − A) + g_out·(B − C) (`_speed_weights`) normalised. What
    `evaluate` and `derivative` give to rounding, with a few products per sample instead of two Bernstein bases."""
    q = 1.0 - sigma
    s3 = sigma * sigma * sigma
    q3 = q * q * q
    f_in = q3 * q * (1.0 + 1.5 * sigma)
    f_out = s3 * sigma * (1.0 + 1.5 * q)
    corner, d_in, d_out = frame[:, 0], frame[:, 1], frame[:, 2]
    point = corner - f_in[:, None] * d_in
    point += f_out[:, None] * d_out
    tangent = (q3 * (1.0 + 3.0 * sigma))[:, None] * d_in
    tangent += (s3 * (1.0 + 3.0 * q))[:, None] * d_out
    tangent /= np.sqrt(np.einsum("ij,ij->i", tangent, tangent))[:, None]
    return point, tangent


def geometry_bounds(ctrl: np.ndarray, samples: int = 257) -> tuple[np.ndarray, np.ndarray]:
    """(κ_max (M,) 1/m, g_max (M,) 1/m²) over each blend.

    κ is the curvature; g = |d²T/ds²|, so at constant speed v the acceleration is v²·κ and the jerk v³·g.
    Evaluated on a fine σ grid with a small safety factor for what falls between grid points.
    """
    m = ctrl.shape[0]
    sigma = np.broadcast_to(np.linspace(0.0, 1.0, samples), (m, samples)).copy()
    d1 = derivative(ctrl, sigma, 1)
    d2 = derivative(ctrl, sigma, 2)
    d3 = derivative(ctrl, sigma, 3)
    w = np.linalg.norm(d1, axis=-1)  # ds/dσ
    w2 = w * w
    t = d1 / w[..., None]
    tp2 = (t * d2).sum(axis=-1)
    # r'' = dT/ds = (p'' − T (T·p''))/|p'|²
    r2 = (d2 - t * tp2[..., None]) / w2[..., None]
    kappa = np.linalg.norm(r2, axis=-1)
    # r''' = d(r'')/ds = (d r''/dσ)/|p'|; differentiate r'' analytically in σ.
    dw = tp2  # d|p'|/dσ
    dt = (d2 - t * tp2[..., None]) / w[..., None]  # dT/dσ
    dtp2 = (dt * d2).sum(axis=-1) + (t * d3).sum(axis=-1)
    num = d2 - t * tp2[..., None]
    dnum = d3 - dt * tp2[..., None] - t * dtp2[..., None]
    dr2 = dnum / w2[..., None] - 2.0 * num * (dw / (w2 * w))[..., None]
    r3 = dr2 / w[..., None]
    g = np.linalg.norm(r3, axis=-1)
    safety = 1.02
    return kappa.max(axis=1) * safety, g.max(axis=1) * safety


def max_speed(kappa_max: np.ndarray, g_max: np.ndarray, accel: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """Highest constant speed (M,) on blends with these bounds: v²κ ≤ accel and v³g ≤ jerk."""
    with np.errstate(divide="ignore"):
        v_a = np.sqrt(accel / kappa_max)
        v_j = np.cbrt(jerk / g_max)
    return np.minimum(v_a, v_j)


def _shape_table(points: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """κ_max·d and g_max·d² of the blend shape as functions of the turning angle (they scale with d)."""
    theta = np.linspace(1e-3, np.radians(179.0), points)
    u_in = np.tile([1.0, 0.0, 0.0], (points, 1))
    u_out = np.stack([np.cos(theta), np.sin(theta), np.zeros(points)], axis=1)
    kappa, g = geometry_bounds(control_points(np.zeros((points, 3)), u_in, u_out, np.ones(points)))
    return theta, kappa, g


_THETA, _KAPPA_D, _G_D2 = _shape_table()


def estimated_speed(turn_angle_rad: float, d: float, accel: float, jerk: float) -> float:
    """Constant speed (m/s) a blend of size d at this turning angle allows (table lookup, no curve)."""
    k = float(np.interp(turn_angle_rad, _THETA, _KAPPA_D)) / d
    g = float(np.interp(turn_angle_rad, _THETA, _G_D2)) / (d * d)
    return min(math.sqrt(accel / k), (jerk / g) ** (1.0 / 3.0))


def estimated_speeds(turn_angle_rad: np.ndarray, d: np.ndarray, accel: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """`estimated_speed` of M blends at once (arrays (M,)), bit-identical to it: the same interpolation,
    divisions and square root in numpy, the cube root by Python's ** per blend (numpy's power may round
    differently)."""
    k = np.interp(turn_angle_rad, _THETA, _KAPPA_D) / d
    g = np.interp(turn_angle_rad, _THETA, _G_D2) / (d * d)
    v_j = np.array(list(map(pow, (jerk / g).tolist(), repeat(1.0 / 3.0))))  # pow(x, y) is x ** y
    return np.minimum(np.sqrt(accel / k), v_j)


def shape_bounds(turn_angle_rad: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(κ_max (M,), g_max (M,)) of blends of size d (M,) at these turning angles, from the shape table."""
    return np.interp(turn_angle_rad, _THETA, _KAPPA_D) / d, np.interp(turn_angle_rad, _THETA, _G_D2) / (d * d)
