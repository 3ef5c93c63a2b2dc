"""Geometry fits for calibration: rigid transforms, planes and circles in space, with their residuals.

Pure functions over (N, 3) point arrays in metres. Every fit checks its input first and raises
`CalibrationError` for what cannot give a trustworthy answer — too few points, NaN or infinite values,
collinear points, a circle seen over too short an arc — instead of returning a wrong one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from cdpr_printer.errors import CalibrationError
from cdpr_printer.units import TWO_PI

# in-plane spread of the second principal direction over the first below which points count as collinear
_COLLINEAR_RATIO = 1e-3


def as_points(points, what: str = "points", min_points: int = 1) -> np.ndarray:
    """(N, 3) float array of finite points, at least min_points of them, or CalibrationError."""
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.size == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"{what}: expected (N, 3) coordinates, got an array of shape {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=1)
    if bad.any():
        raise CalibrationError(f"{what}: point {int(np.flatnonzero(bad)[0]) + 1} is not finite "
                               f"({p[bad][0].tolist()})")
    if len(p) < min_points:
        raise CalibrationError(f"{what}: {len(p)} point(s) given, the fit needs at least {min_points}")
    return p


def _principal(p: np.ndarray):
    """Centroid, principal directions (rows, by decreasing spread) and singular values of points."""
    c = p.mean(axis=0)
    _u, s, vt = np.linalg.svd(p - c, full_matrices=True)
    s = np.concatenate([s, np.zeros(3 - len(s))])
    return c, vt, s


def require_not_collinear(p: np.ndarray, what: str) -> None:
    """CalibrationError if the points lie on one line (or on one point)."""
    _c, _vt, s = _principal(p)
    if s[0] <= 1e-12 or s[1] < _COLLINEAR_RATIO * s[0]:
        raise CalibrationError(f"{what}: the {len(p)} points are collinear (spread across the line "
                               f"{s[1] / max(s[0], 1e-300):.1e} of the spread along it); the fit is undetermined")


# --- rigid transform --------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigidTransform:
    """q = R p + t: rotation (3, 3) and translation_m (3,) from a source frame to a target frame."""

    rotation: np.ndarray
    translation_m: np.ndarray

    def apply(self, points) -> np.ndarray:
        """(N, 3) or (3,) points of the source frame → the same in the target frame."""
        p = np.asarray(points, dtype=float)
        return p @ self.rotation.T + self.translation_m

    def inverse(self) -> RigidTransform:
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation_m)


@dataclass(frozen=True)
class RigidFit:
    """Least-squares rigid transform source → target and what is left: residuals_m (N, 3) target − fit."""

    transform: RigidTransform
    residuals_m: np.ndarray

    @property
    def distances_m(self) -> np.ndarray:
        return np.linalg.norm(self.residuals_m, axis=1)

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residuals_m**2, axis=1))))

    @property
    def max_m(self) -> float:
        return float(self.distances_m.max())


def fit_rigid(source, target, what: str = "points") -> RigidFit:
    """Rotation and translation that best map source (N, 3) onto target (N, 3), N ≥ 3 not collinear.

    Kabsch / SVD: the least-squares optimum over proper rotations (no reflection).
    """
    p = as_points(source, f"{what} (source)", 3)
    q = as_points(target, f"{what} (target)", 3)
    if len(p) != len(q):
        raise CalibrationError(f"{what}: {len(p)} source points but {len(q)} target points")
    require_not_collinear(p, f"{what} (source)")
    require_not_collinear(q, f"{what} (target)")
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    h = (p - pc).T @ (q - qc)
    u, _s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = qc - rot @ pc
    tr = RigidTransform(rot, t)
    return RigidFit(tr, q - tr.apply(p))


# --- plane ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlaneFit:
    """Best plane (total least squares): point_m (3,) on it (the centroid), unit normal (3,),
    residuals_m (N,) signed distances of the points."""

    point_m: np.ndarray
    normal: np.ndarray
    residuals_m: np.ndarray

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m**2)))


def fit_plane(points, what: str = "points") -> PlaneFit:
    """Plane through N ≥ 3 non-collinear points (orthogonal distances, SVD)."""
    p = as_points(points, what, 3)
    require_not_collinear(p, what)
    c, vt, _s = _principal(p)
    n = vt[2]
    return PlaneFit(c, n, (p - c) @ n)


# --- circle in space --------------------------------------------------------------------------------

@dataclass(frozen=True)
class CircleFit:
    """Best circle in space (Levenberg–Marquardt on the orthogonal distances).

    centre_m (3,), normal (3,) unit (sign as given by `orient`), radius_m. residuals_m (N,): each point's
    distance to the circle; out_of_plane_m and radial_m (N,) its two components. arc_deg: the arc the
    points cover. centre_sigma_m (3,), normal_sigma_rad, radius_sigma_m: 1-σ from the fit's Jacobian and
    the residual scatter (zero when the points leave no redundancy).
    """

    centre_m: np.ndarray
    normal: np.ndarray
    radius_m: float
    residuals_m: np.ndarray
    out_of_plane_m: np.ndarray
    radial_m: np.ndarray
    arc_deg: float
    centre_sigma_m: np.ndarray
    normal_sigma_rad: float
    radius_sigma_m: float

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m**2)))

    @property
    def max_m(self) -> float:
        return float(np.max(self.residuals_m))


def _basis(n: np.ndarray):
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _covered_arc_deg(angles: np.ndarray) -> float:
    a = np.sort(np.mod(angles, TWO_PI))
    gaps = np.diff(np.concatenate([a, [a[0] + TWO_PI]]))
    return float(np.degrees(TWO_PI - gaps.max()))


def fit_circle(points, what: str = "points", min_points: int = 4, min_arc_deg: float = 10.0,
               orient=None) -> CircleFit:
    """Circle through N ≥ min_points points in space: centre, plane normal, radius and residuals.

    Start: the best plane and the algebraic (Kåsa) circle in it; then LM (scipy) on the 2N orthogonal
    components (distance to the plane, in-plane distance to the circle) over the centre, the normal's
    direction and the radius. orient (3,): the normal is returned with a positive component along it.
    """
    p = as_points(points, what, max(min_points, 3))
    require_not_collinear(p, what)
    plane = fit_plane(p, what)
    n0 = plane.normal
    e1, e2 = _basis(n0)
    d0 = p - plane.point_m
    u, v = d0 @ e1, d0 @ e2
    a = np.column_stack([2 * u, 2 * v, np.ones_like(u)])
    (cu, cv, k), *_ = np.linalg.lstsq(a, u * u + v * v, rcond=None)
    r0 = float(np.sqrt(max(k + cu * cu + cv * cv, 0.0)))
    spread = float(np.ptp(np.column_stack([u, v]), axis=0).max())
    if not np.isfinite(r0) or r0 <= 0 or r0 > 1e3 * spread:
        raise CalibrationError(f"{what}: the points do not bend into a circle (radius {r0:.3g} m over a "
                               f"spread of {spread:.3g} m); they are (nearly) collinear")

    def unpack(x):
        c = plane.point_m + x[0] * e1 + x[1] * e2 + x[2] * n0
        n = n0 + x[3] * e1 + x[4] * e2
        return c, n / np.linalg.norm(n), x[5]

    def parts(x):
        c, n, r = unpack(x)
        d = p - c
        h = d @ n
        rho = np.linalg.norm(d - h[:, None] * n, axis=1)
        return h, rho - r

    def residual(x):
        h, radial = parts(x)
        return np.concatenate([h, radial])

    x0 = np.array([cu, cv, 0.0, 0.0, 0.0, r0])
    scale = max(r0, 1e-6)
    sol = least_squares(residual, x0, method="lm", x_scale=np.array([scale, scale, scale, 1, 1, scale]),
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f"{what}: the circle fit did not converge ({sol.message})")
    c, n, r = unpack(sol.x)
    h, radial = parts(sol.x)
    if r <= 0:
        raise CalibrationError(f"{what}: the circle fit gave a non-positive radius")
    d = p - c
    ang = np.arctan2(d @ np.cross(n, _basis(n)[0]), d @ _basis(n)[0])
    arc = _covered_arc_deg(ang)
    if arc < min_arc_deg:
        raise CalibrationError(f"{what}: the points cover only {arc:.1f}° of the circle (need ≥ {min_arc_deg}°); "
                               "turn further between measurements")
    dof = 2 * len(p) - 6
    jac = sol.jac
    if dof > 0:
        s2 = float(np.sum(sol.fun**2)) / dof
        try:
            cov = s2 * np.linalg.inv(jac.T @ jac)
        except np.linalg.LinAlgError:
            raise CalibrationError(f"{what}: the circle is undetermined by these points") from None
    else:
        cov = np.zeros((6, 6))
    b = np.column_stack([e1, e2, n0])
    centre_sigma = np.sqrt(np.maximum(np.diag(b @ cov[:3, :3] @ b.T), 0.0))
    if orient is not None and np.dot(n, np.asarray(orient, dtype=float)) < 0:
        n = -n
    return CircleFit(centre_m=c, normal=n, radius_m=float(r), residuals_m=np.hypot(h, radial),
                     out_of_plane_m=h, radial_m=radial, arc_deg=arc, centre_sigma_m=centre_sigma,
                     normal_sigma_rad=float(np.sqrt(max(cov[3, 3] + cov[4, 4], 0.0))),
                     radius_sigma_m=float(np.sqrt(max(cov[5, 5], 0.0))))
