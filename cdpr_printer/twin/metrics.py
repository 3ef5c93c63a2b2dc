"""Path errors of a simulated print: statistics, the distance to the commanded path, the lag along it.

    error_stats(err_m (K, 3), name) -> {name_{3d,horizontal,vertical}_{rms,max}_um: float}
    contour_errors(points_m (K, 3), index (K,), path_m (M, 3), window=CONTOUR_WINDOW, behind=0) -> (K, 3) m
    behind_samples(delay_s (K,) or s, period_s) -> samples the contour search reaches back for a stream delay
    lag_s(time_s (K,), commanded_m (K, 3), error_m (K, 3)) -> s   delay along the path where it is fast
    layer_z_mm(tips_m (K, 3), extruding (K,), origin_z_m) -> G-code Z (mm) of a layer, or None
    extruding_of(e_m (K,)) -> (K,) bool   the filament position rises at that sample
    high_pass(time_s (K,), x (K, ...), cutoff_hz=VIBRATION_CUTOFF_HZ) -> (filtered (K, ...), valid (K,) bool)
    vibration_stats(time_s (K,), err_m (K, 3), name, mask=None) -> {name_vibration_{x,y,z,horizontal,3d}_rms_um,
                                                                     name_vibration_3d_max_um, ..._samples}
    filtered_stats(hp_m (K, 3), valid (K,), name, mask=None) -> the same from `high_pass`'s output

The vibration error (issue 17): the part of a path error time series above VIBRATION_CUTOFF_HZ (5 Hz), where
the platform's modes lie (9–48 Hz on the twin) and the path's own slow deviations (the CSP delay times a speed
that changes over a move, the drift of an elastic error along the print) do not. A zero-phase Butterworth
high-pass (order 4, scipy.signal `butter` + `sosfiltfilt`: magnitude 1 / (1 + (f_c/f)^8), 1.0 − 9·10⁻⁴ at
12 Hz, 2.6·10⁻⁶ at 1 Hz) on each contiguous stretch of samples (a gap of more than 1.5 sample periods, the
heating holds `simulate` leaves out, starts a new one). At the ends of a stretch the filter starts on the odd
extension of the signal (scipy's `padtype="odd"`, VIBRATION_EDGE_S long), which carries a value and slope
through without a step; what is left of its start-up transient decays with the slowest pole,
ω_c·sin(π/8) ≈ 12 /s, so the first and last VIBRATION_EDGE_S (0.4 s, ≈ 5 time constants) of each stretch are
left out of the RMS (`valid`); a stretch shorter than 3 × VIBRATION_EDGE_S gives no samples.

The contour error (the distance to the commanded path) is a nearest-point search over the path's segments
near each point's same-time sample: CONTOUR_WINDOW samples either side, and `behind` samples further back
where the points follow the path late by a known delay. An input shaper delays the whole stream behind the
plan by its `delay_s` (d, 2d compensated, plus the rounding limit's 52 ms look-ahead: 103–118 ms for the
compensated limited MZV), so the platform at time t is near the plan at t − delay_s, past the ±100 ms window;
`simulate` passes behind = the shaper's delay in samples (`behind_samples`) and the search then covers ±100 ms
about the delayed sample as well. Widening the search changes a point's error only where a nearer point lies
in the samples added, so a run whose nearest points lay within ±100 ms keeps its figures
(tests/test_contour_window.py checks both on runs through the host).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

VIBRATION_CUTOFF_HZ = 5.0  # issue 17: "RMS of the path error above 5 Hz"
VIBRATION_ORDER = 4
VIBRATION_EDGE_S = 0.4  # left out at each end of a stretch: the filter's start-up (slowest pole ≈ 12 /s)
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


def behind_samples(delay_s, period_s: float) -> np.ndarray:
    """Samples (int, scalar or per point) the contour search reaches back beyond its window for a stream
    that runs delay_s (s, ≥ 0) behind the path sampled every period_s: the delay rounded up."""
    return np.ceil(np.asarray(delay_s, dtype=float) / period_s - 1e-9).clip(0).astype(int)


def contour_errors(points_m: np.ndarray, index: np.ndarray, path_m: np.ndarray,
                   window: int = CONTOUR_WINDOW, behind=0) -> np.ndarray:
    """(K, 3) points (K, 3) − their nearest point on the polyline path (M, 3), searched over the segments from
    window + behind samples before index (K,) (each point's same-time sample) to window samples after it;
    behind (int or (K,) ints, ≥ 0): how many samples the points follow the path late (the stream's delay)."""
    m = len(path_m)
    if m < 2:
        return points_m - path_m[np.clip(index, 0, m - 1)] if m else np.zeros_like(points_m)
    back = np.broadcast_to(np.asarray(behind, dtype=int), (len(points_m),))
    if back.size and back.min() < 0:
        raise ValueError("behind must be ≥ 0 samples")
    best = np.full(len(points_m), np.inf)
    out = np.zeros_like(points_m)
    for o in range(-window - (int(back.max()) if back.size else 0), window):
        j = np.clip(index + o, 0, m - 2)
        a, b = path_m[j], path_m[j + 1]
        ab = b - a
        den = np.einsum("ij,ij->i", ab, ab)
        u = np.where(den > 0, np.einsum("ij,ij->i", points_m - a, ab) / np.where(den > 0, den, 1.0), 0.0)
        d = points_m - (a + np.clip(u, 0.0, 1.0)[:, None] * ab)
        dist = np.einsum("ij,ij->i", d, d)
        closer = (dist < best) & (o >= -window - back)
        best[closer] = dist[closer]
        out[closer] = d[closer]
    return out


def extruding_of(e_m: np.ndarray) -> np.ndarray:
    """(K,) bool: the filament position rises at that sample."""
    return np.diff(np.concatenate([e_m[:1], e_m])) > 0 if len(e_m) else np.zeros(0, dtype=bool)


def _stretches(time_s: np.ndarray) -> list[slice]:
    """Contiguous runs of samples: a step of more than 1.5 × the median sample period starts a new one."""
    if len(time_s) < 2:
        return [slice(0, len(time_s))] if len(time_s) else []
    dt = np.diff(time_s)
    cuts = np.flatnonzero(dt > 1.5 * np.median(dt)) + 1
    edges = np.concatenate([[0], cuts, [len(time_s)]])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def high_pass(time_s: np.ndarray, x: np.ndarray, cutoff_hz: float = VIBRATION_CUTOFF_HZ,
              edge_s: float = VIBRATION_EDGE_S) -> tuple[np.ndarray, np.ndarray]:
    """(filtered (K, ...), valid (K,) bool): x (K, ...) sampled at time_s (K,, s, uniform within a stretch)
    through the zero-phase high-pass at cutoff_hz, stretch by stretch; valid is False within edge_s of a
    stretch's ends (and for all of a stretch shorter than 3 edge_s, whose output is 0). See the module
    docstring."""
    t = np.asarray(time_s, dtype=float)
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    valid = np.zeros(len(t), dtype=bool)
    for sl in _stretches(t):
        ts = t[sl]
        if len(ts) < 2 or ts[-1] - ts[0] < 3 * edge_s:
            continue
        dt = float(np.median(np.diff(ts)))
        if cutoff_hz >= 0.5 / dt:
            raise ValueError(f"a {cutoff_hz:g} Hz high-pass needs samples faster than {2 * cutoff_hz:g} Hz, "
                             f"these are {1 / dt:g} Hz")
        sos = butter(VIBRATION_ORDER, cutoff_hz, btype="highpass", fs=1.0 / dt, output="sos")
        pad = min(len(ts) - 1, int(round(edge_s / dt)))
        out[sl] = sosfiltfilt(sos, x[sl], axis=0, padtype="odd", padlen=pad)
        valid[sl] = (ts >= ts[0] + edge_s - 1e-9) & (ts <= ts[-1] - edge_s + 1e-9)
    return out, valid


def vibration_stats(time_s: np.ndarray, err_m: np.ndarray, name: str, mask: np.ndarray | None = None,
                    cutoff_hz: float = VIBRATION_CUTOFF_HZ, components=("x", "y", "z")) -> dict:
    """The vibration error of a path error (K, 3) m at time_s (K,): RMS (µm) above cutoff_hz of each
    component (named by `components`), of the first two together (`horizontal`) and of the 3-D norm (√ of the
    components' mean squares summed), the 3-D max, over the valid samples (`high_pass`) where mask (K,) bool
    is set (all by default); NaN without any. The filter runs over the whole series, so a mask (a layer) does
    not add ends of its own."""
    hp, valid = high_pass(time_s, np.asarray(err_m, dtype=float).reshape(len(time_s), 3), cutoff_hz)
    return filtered_stats(hp, valid, name, mask, components)


def filtered_stats(hp_m: np.ndarray, valid: np.ndarray, name: str, mask: np.ndarray | None = None,
                   components=("x", "y", "z")) -> dict:
    """`vibration_stats` of an error already through `high_pass` (hp_m (K, 3) m, valid (K,)): one filter run
    for many masks (the layers of a print)."""
    if mask is not None:
        valid = valid & np.asarray(mask, dtype=bool)
    keys = (*components, "horizontal", "3d")
    if not valid.any():
        out = {f"{name}_vibration_{k}_rms_um": float("nan") for k in keys}
        out[f"{name}_vibration_3d_max_um"] = float("nan")
        out[f"{name}_vibration_samples"] = 0
        return out
    e = hp_m[valid] * 1e6
    ms = np.mean(e * e, axis=0)
    out = {f"{name}_vibration_{k}_rms_um": float(np.sqrt(v))
           for k, v in zip(keys, (ms[0], ms[1], ms[2], ms[0] + ms[1], ms.sum()), strict=True)}
    out[f"{name}_vibration_3d_max_um"] = float(np.linalg.norm(e, axis=1).max())
    out[f"{name}_vibration_samples"] = int(valid.sum())
    return out
