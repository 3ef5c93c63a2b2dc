"""Path errors of a simulated print: statistics, the distance to the commanded path, the lag along it.

    error_stats(err_m (K, 3), name) -> {name_{3d,horizontal,vertical}_{rms,max}_um: float}
    contour_errors(points_m (K, 3), index (K,), path_m (M, 3), window=CONTOUR_WINDOW) -> (K, 3) m
    lag_s(time_s (K,), commanded_m (K, 3), error_m (K, 3)) -> s   delay along the path where it is fast
    layer_z_mm(tips_m (K, 3), extruding (K,), origin_z_m) -> G-code Z (mm) of a layer, or None
    extruding_of(e_m (K,)) -> (K,) bool   the filament position rises at that sample
"""

from __future__ import annotations

import numpy as np

CONTOUR_WINDOW = 25  # commanded samples either side searched for the nearest path point (±100 ms at 4 ms)


def error_stats(err_m: np.ndarray, name: str) -> dict:
    """RMS and max (µm) of the 3-D error (K, 3), of its horizontal (xy) norm and of its vertical part."""
    if len(err_m) == 0:
        nan = float("nan")
        return {f"{name}_{p}_{s}_um": nan for p in ("3d", "horizontal", "vertical") for s in ("rms", "max")}
    e = np.asarray(err_m) * 1e6
    parts = {"3d": np.linalg.norm(e, axis=1), "horizontal": np.hypot(e[:, 0], e[:, 1]), "vertical": np.abs(e[:, 2])}
    out = {}
    for p, v in parts.items():
        out[f"{name}_{p}_rms_um"] = float(np.sqrt(np.mean(v * v)))
        out[f"{name}_{p}_max_um"] = float(v.max())
    return out


def layer_z_mm(tips_m: np.ndarray, extruding: np.ndarray, origin_z_m: float) -> float | None:
    """G-code Z (mm) of a layer: the median commanded tip height of its extruding samples (or of all)."""
    sel = tips_m[extruding] if extruding.any() else tips_m
    return float(np.median(sel[:, 2]) - origin_z_m) * 1e3 if len(sel) else None


def lag_s(time_s, commanded_m, error_m) -> float:
    """Along-path error / speed, averaged where the commanded speed is above half its maximum."""
    if len(time_s) < 3:
        return 0.0
    vel = np.gradient(commanded_m, time_s, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    fast = speed > 0.5 * speed.max()
    if not fast.any() or speed.max() <= 0:
        return 0.0
    along = np.einsum("ij,ij->i", error_m[fast], vel[fast]) / speed[fast]
    return float(-np.mean(along / speed[fast]))


def contour_errors(points_m: np.ndarray, index: np.ndarray, path_m: np.ndarray,
                   window: int = CONTOUR_WINDOW) -> np.ndarray:
    """(K, 3) points (K, 3) − their nearest point on the polyline path (M, 3), searched over the segments
    within `window` samples of index (K,) (each point's same-time sample)."""
    m = len(path_m)
    if m < 2:
        return points_m - path_m[np.clip(index, 0, m - 1)] if m else np.zeros_like(points_m)
    best = np.full(len(points_m), np.inf)
    out = np.zeros_like(points_m)
    for o in range(-window, window):
        j = np.clip(index + o, 0, m - 2)
        a, b = path_m[j], path_m[j + 1]
        ab = b - a
        den = np.einsum("ij,ij->i", ab, ab)
        u = np.where(den > 0, np.einsum("ij,ij->i", points_m - a, ab) / np.where(den > 0, den, 1.0), 0.0)
        d = points_m - (a + np.clip(u, 0.0, 1.0)[:, None] * ab)
        dist = np.einsum("ij,ij->i", d, d)
        closer = dist < best
        best[closer] = dist[closer]
        out[closer] = d[closer]
    return out


def extruding_of(e_m: np.ndarray) -> np.ndarray:
    """(K,) bool: the filament position rises at that sample."""
    return np.diff(np.concatenate([e_m[:1], e_m])) > 0 if len(e_m) else np.zeros(0, dtype=bool)
