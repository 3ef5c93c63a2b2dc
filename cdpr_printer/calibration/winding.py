"""Winding pattern (§3.3.2): draw-wire length vs motor angle → θ_start/θ_end of Table 4 (and layer radii).

`fit_winding(cable, winch, angle_rad (N,), length_m (N,), phase (N,) or None, fit_span, fit_radius, fit_pitch,
resolution_m) -> WindingFit`: the winch with the fitted angles (rad) and what the fit leaves (m of wound cable).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from cdpr_printer.config.machine import Winch
from cdpr_printer.errors import CalibrationError
from cdpr_printer.model.winch import layer_index, radius_profile
from cdpr_printer.units import DEG, MM, TWO_PI

DRAW_WIRE_RESOLUTION_M = 0.2e-3  # Micro-Epsilon WPS-750 (§3.3.2)


@dataclass
class WindingFit:
    """The layer model fitted to one winch's draw-wire samples (§3.3.2), and what it leaves.

    winch: the machine's winch with the fitted theta_start/end (and r_init, pitch if fitted).
    sign: +1 if the reading grows as cable winds on, −1 if it shrinks. angle_rad, measured_m, phase (N,):
    the samples. linear_residual_m: measured − eq. 33 with the layer-0 radius (Figure 19);
    linear_fit_*: eq. 33 with its best radius; layer_residual_m: measured − layer model (Figure 20),
    all as wound length (m) after each phase's own offset. sigma: 1-σ of the fitted parameters.
    """

    cable: int
    winch: Winch
    sign: int
    angle_rad: np.ndarray
    measured_m: np.ndarray
    phase: np.ndarray
    linear_residual_m: np.ndarray
    linear_fit_radius_m: float
    linear_fit_residual_m: np.ndarray
    layer_residual_m: np.ndarray
    layer: np.ndarray
    fitted: tuple
    sigma: dict = field(default_factory=dict)
    resolution_m: float = DRAW_WIRE_RESOLUTION_M

    def config_updates(self) -> dict:
        k = f"cables[{self.cable}].winch"
        out = {f"{k}.theta_start": round(math.degrees(self.winch.theta_start_rad), 3),
               f"{k}.theta_end": round(math.degrees(self.winch.theta_end_rad), 3)}
        if "r_init" in self.fitted:
            out[f"{k}.disk_radius"] = round(self.winch.disk_radius_m / MM, 4)
        return out

    def to_json(self) -> dict:
        w = self.winch
        rms = lambda r: round(float(np.sqrt(np.mean(r**2))) / MM, 6)  # noqa: E731
        mx = lambda r: round(float(np.max(np.abs(r))) / MM, 6)  # noqa: E731
        layers = sorted(set(self.layer.tolist()))
        return {
            "kind": "winding", "cable": self.cable + 1, "samples": len(self.angle_rad),
            "phases": len(set(self.phase.tolist())), "fitted": list(self.fitted),
            "theta_start_deg": round(math.degrees(w.theta_start_rad), 4),
            "theta_end_deg": round(math.degrees(w.theta_end_rad), 4),
            "span_deg": round(math.degrees(w.theta_end_rad - w.theta_start_rad), 4),
            "r_init_mm": round(w.r_init_m / MM, 6), "layer_pitch_mm": round(w.layer_pitch_m / MM, 6),
            "layer_radii_mm": {str(n): round((w.r_init_m + n * w.layer_pitch_m) / MM, 6) for n in layers},
            "sigma": {k: round(v, 6) for k, v in self.sigma.items()},
            "reading": "grows as cable winds on" if self.sign > 0 else "shrinks as cable winds on",
            "resolution_mm": self.resolution_m / MM,
            "before": {"model": "eq. 33, r = layer-0 radius", "rms_mm": rms(self.linear_residual_m),
                       "max_mm": mx(self.linear_residual_m)},
            "linear_best": {"radius_mm": round(self.linear_fit_radius_m / MM, 6),
                            "rms_mm": rms(self.linear_fit_residual_m), "max_mm": mx(self.linear_fit_residual_m)},
            "after": {"model": "layer model (Algorithm 1)", "rms_mm": rms(self.layer_residual_m),
                      "max_mm": mx(self.layer_residual_m)},
            "within_resolution": bool(np.sqrt(np.mean(self.layer_residual_m**2)) <= self.resolution_m),
        }


def _candidate(winch: Winch, ts: float, span: float, r0: float, pitch: float) -> Winch:
    return replace(winch, theta_start_rad=ts, theta_end_rad=ts + span,
                   disk_radius_m=r0 - 0.5 * winch.cable_diameter_m, layer_pitch_m=pitch)


def _wound(winch: Winch, theta: np.ndarray, ts, span, r0, pitch) -> np.ndarray:
    turns = max(1, int(np.ceil((theta.max() - ts) / TWO_PI)) + 2)
    return radius_profile(_candidate(winch, ts, span, r0, pitch), turns).wound_length(theta)


def _phase_demean(x: np.ndarray, phase_idx: np.ndarray, n_phase: int) -> np.ndarray:
    """x minus the mean of its phase: each phase's draw-wire offset, eliminated linearly."""
    sums = np.bincount(phase_idx, weights=x, minlength=n_phase)
    counts = np.bincount(phase_idx, minlength=n_phase)
    return x - (sums / counts)[phase_idx]


def fit_winding(cable: int, winch: Winch, angle_rad, length_m, phase=None, fit_span: bool = False,
                fit_radius: bool = False, fit_pitch: bool = False,
                resolution_m: float = DRAW_WIRE_RESOLUTION_M) -> WindingFit:
    """θ_start (and optionally the span θ_end − θ_start, r_init, pitch) of one layered winch.

    Model: reading = offset_phase + sign · W(θ), with W the wound length of `winch.radius_profile` on a
    candidate winch, so the fit and the runtime model are one function; each phase (the sensor re-hooked)
    has its own offset. The start comes from a scan of θ_start over every 1° from a turn before the first
    sample to the last one, scoring how well the staircase of slope changes of the eq. 33 residual is
    explained (this also picks the turn, which a free r_init could not); then scipy least_squares.
    Fixed parameters keep the winch's values (span from its θ_end − θ_start).
    """
    if winch.kind != "layered":
        raise CalibrationError(f"cable {cable + 1}: the winding-pattern fit is for layered winches, this one is "
                               f"{winch.kind!r}")
    th = np.asarray(angle_rad, dtype=float).ravel()
    y = np.asarray(length_m, dtype=float).ravel()
    if th.shape != y.shape:
        raise CalibrationError(f"cable {cable + 1}: {th.size} angles but {y.size} lengths")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(y))):
        raise CalibrationError(f"cable {cable + 1}: the samples contain NaN or infinite values")
    ph = np.zeros(th.size, dtype=object) if phase is None else np.asarray(phase, dtype=object).ravel()
    labels, ph_idx = np.unique(ph.astype(str), return_inverse=True)
    labels = [str(x) for x in labels]
    n_ph = len(labels)
    n_free = 1 + fit_span + fit_radius + fit_pitch
    if th.size < 20:
        raise CalibrationError(f"cable {cable + 1}: {th.size} samples; the winding fit needs at least 20")
    counts = np.bincount(ph_idx)
    if counts.min() < 3:
        raise CalibrationError(f"cable {cable + 1}: phase {labels[np.argmin(counts)]!r} has only "
                               f"{counts.min()} sample(s); each phase needs at least 3")
    if np.ptp(th) < TWO_PI:
        raise CalibrationError(f"cable {cable + 1}: the samples span {math.degrees(np.ptp(th)):.0f}°; at least "
                               "360° is needed to see a layer transition")
    for k in range(n_ph):
        if np.ptp(th[ph_idx == k]) <= 0:
            raise CalibrationError(f"cable {cable + 1}: phase {labels[k]!r} does not move the motor")

    r_init, pitch0 = winch.r_init_m, winch.layer_pitch_m
    span0 = winch.theta_end_rad - winch.theta_start_rad

    # eq. 33: the linear model, with the layer-0 radius and with its own best radius
    slope = np.polyfit(_phase_demean(th, ph_idx, n_ph), _phase_demean(y, ph_idx, n_ph), 1)[0]
    sign = 1 if slope >= 0 else -1
    wy = _phase_demean(sign * y, ph_idx, n_ph)  # measured wound length, up to each phase's offset
    tdm = _phase_demean(th, ph_idx, n_ph)
    lin_res = wy - r_init * tdm
    r_lin = float(np.dot(tdm, wy) / np.dot(tdm, tdm))
    lin_fit_res = wy - r_lin * tdm

    def residual_for(ts, span, r0, pitch):
        return wy - _phase_demean(_wound(winch, th, ts, span, r0, pitch), ph_idx, n_ph)

    grid = np.arange(np.floor(np.degrees(th.min())) - 360.0, np.degrees(th.max()), 1.0) * DEG
    r_start = np.full(grid.size, r_init)
    if fit_radius:
        # W is linear in r_init (every layer radius is r_init + n·pitch): solve it for each θ_start. A turn
        # more of θ_start and a pitch less of radius fit alike, so keep the turn nearest the nominal radius.
        for j, ts in enumerate(grid):
            w1 = _phase_demean(_wound(winch, th, ts, span0, r_init, pitch0), ph_idx, n_ph)
            dw = _phase_demean(_wound(winch, th, ts, span0, r_init + MM, pitch0), ph_idx, n_ph) - w1
            r_start[j] = r_init + MM * float(np.dot(dw, wy - w1) / np.dot(dw, dw))
    costs = np.array([np.sum(residual_for(ts, span0, r, pitch0) ** 2) for ts, r in zip(grid, r_start, strict=True)])
    if fit_radius:
        costs[np.abs(r_start - r_init) > 0.5 * pitch0] = np.inf
    if not np.any(np.isfinite(costs)):
        raise CalibrationError(f"cable {cable + 1}: no layer-0 radius within half a pitch of the nominal "
                               f"{r_init / MM:.3f} mm explains the samples")
    best = int(np.argmin(costs))
    ts0, r_init0 = float(grid[best]), float(r_start[best])

    names = ["theta_start"] + ["span"] * fit_span + ["r_init"] * fit_radius + ["pitch"] * fit_pitch

    def unpack(x):
        v = dict(zip(names, x, strict=True))
        return (v["theta_start"], v.get("span", span0), v.get("r_init", r_init), v.get("pitch", pitch0))

    x0 = np.array([ts0, span0, r_init0, pitch0])[[0] + [1] * fit_span + [2] * fit_radius + [3] * fit_pitch]
    lo = {"theta_start": ts0 - 5 * DEG, "span": 0.05 * DEG, "r_init": 0.5 * r_init, "pitch": 0.05 * pitch0}
    hi = {"theta_start": ts0 + 5 * DEG, "span": 90 * DEG, "r_init": 1.5 * r_init, "pitch": 5 * pitch0}
    scale = {"theta_start": 1 * DEG, "span": 1 * DEG, "r_init": 1e-5, "pitch": 1e-5}
    x0 = np.clip(x0, [lo[n] for n in names], [hi[n] for n in names])
    # residuals in mm: in metres the gradient of a good fit falls below scipy's absolute gtol at once
    sol = least_squares(lambda x: residual_for(*unpack(x)) / MM, x0, bounds=([lo[n] for n in names],
                        [hi[n] for n in names]), x_scale=np.array([scale[n] for n in names]),
                        diff_step=1e-7, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    if not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f"cable {cable + 1}: the winding fit did not converge ({sol.message})")
    ts, span, r0, pitch = unpack(sol.x)
    res = sol.fun * MM
    dof = th.size - n_free - n_ph
    sigma = {}
    if dof > 0:
        s2 = float(np.sum(sol.fun**2)) / dof
        jtj = sol.jac.T @ sol.jac
        try:
            cov = s2 * np.linalg.inv(jtj)
        except np.linalg.LinAlgError:
            cov = np.full((n_free, n_free), np.inf)
        for i, n in enumerate(names):
            s = math.sqrt(max(cov[i, i], 0.0))
            sigma[{"theta_start": "theta_start_deg", "span": "span_deg", "r_init": "r_init_mm",
                   "pitch": "pitch_mm"}[n]] = math.degrees(s) if n in ("theta_start", "span") else s / MM
    fitted_winch = _candidate(winch, ts, span, r0, pitch)
    return WindingFit(cable, fitted_winch, sign, th, y, ph, lin_res, r_lin, lin_fit_res, res,
                      layer_index(fitted_winch, th), tuple(names), sigma, resolution_m)
