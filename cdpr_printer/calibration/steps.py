"""Calibration of §3.3: laser-tracker and sensor measurements → the numbers of machine.cfg.

- frame registration — the six fixed frame points, tracker vs nominal → the rigid transform tracker → robot;
- pulley (Figure 17) — points swept by turning the pulley → P_i (circle centre) and its swivel axis;
- winch axis (Figure 18) — 4 points on the disk → the disk centre and axis;
- winding pattern (§3.3.2) — draw-wire length vs motor angle → θ_start/θ_end of Table 4 (and layer radii);
- preload (§3.3.3) — motor torques and angles at rest → tensions (Table 5) and the equilibrium of Table 6;
- platform pose (§4.1) — tracker points on the platform → its pose.

The maths works in SI (m, rad, N); the CSV readers at the edge convert from the units named in the header
(mm, deg, N·m) and name the file and line of a bad row. Every `*_json` gives mm and degrees again.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from cdpr_printer.calibration.fitting import CircleFit, RigidFit, RigidTransform, as_points, fit_circle, fit_rigid
from cdpr_printer.config.machine import Machine, Winch
from cdpr_printer.errors import CalibrationError, ConfigError
from cdpr_printer.model.pose import pose_from_matrix, rotation_matrices
from cdpr_printer.model.winch import TWO_PI, layer_index, radius_profile

MM = 1e-3
DEG = math.pi / 180.0
TRACKER_ACCURACY_M = 21e-6  # laser tracker, at 1 m (§3.3)
DRAW_WIRE_RESOLUTION_M = 0.2e-3  # Micro-Epsilon WPS-750 (§3.3.2)

# --- CSV ---------------------------------------------------------------------------------------------

_UNITS = {"mm": "mm", "m": "m", "deg": "degrees", "rad": "radians", "nm": "N·m", "n": "N"}


@dataclass
class Table:
    """A CSV read and checked: numeric columns (N,) arrays in the header's units, text columns lists,
    and the file line of each row (for messages)."""

    source: str
    numbers: dict
    texts: dict
    lines: list

    def __len__(self) -> int:
        return len(self.lines)

    def where(self, row: int) -> str:
        return f"{self.source}:{self.lines[row]}"

    def subset(self, rows) -> Table:
        rows = list(rows)
        return Table(self.source, {k: v[rows] for k, v in self.numbers.items()},
                     {k: [v[i] for i in rows] for k, v in self.texts.items()}, [self.lines[i] for i in rows])


def _split_unit(name: str):
    base, _, unit = name.rpartition("_")
    return (base, unit) if base and unit in _UNITS else (name, "")


def read_csv(path, numeric: tuple = (), text: tuple = (), optional_numeric: tuple = (),
             optional_text: tuple = (), what: str = "measurements") -> Table:
    """Read a CSV with a header row. numeric names carry their unit (`x_mm`, `angle_deg`, `torque_nm`);
    a column with the right name and another unit, an unknown or missing column, a non-numeric or
    non-finite value are ConfigErrors naming the file and line. Blank lines and lines starting with # are
    skipped. Header names are case-insensitive."""
    path = Path(path)
    src = str(path)
    try:
        raw = path.read_text(encoding="utf-8-sig").splitlines()
    except OSError as e:
        raise ConfigError(f"{src}: cannot read the {what}: {e.strerror}") from None
    rows = [(i + 1, line) for i, line in enumerate(raw) if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise ConfigError(f"{src}: the file has no header row (expected columns: "
                          f"{', '.join(numeric + text)})")
    head_line, head = rows[0]
    header = [h.strip().lower() for h in next(csv.reader([head]))]
    known = set(numeric + text + optional_numeric + optional_text)
    wanted_units = {_split_unit(n)[0]: n for n in numeric + optional_numeric if _split_unit(n)[1]}
    for h in header:
        if h in known:
            continue
        base, unit = _split_unit(h)
        if base in wanted_units:
            want = wanted_units[base]
            raise ConfigError(f"{src}:{head_line}: column {h!r} is in {_UNITS.get(unit, unit)}; this tool "
                              f"expects {want!r} ({_UNITS[_split_unit(want)[1]]})")
        optional = ", ".join(optional_numeric + optional_text) or "-"
        raise ConfigError(f"{src}:{head_line}: unknown column {h!r} (expected: "
                          f"{', '.join(numeric + text)}; optional: {optional})")
    if len(set(header)) != len(header):
        raise ConfigError(f"{src}:{head_line}: a column appears twice in the header")
    for n in numeric + text:
        if n not in header:
            raise ConfigError(f"{src}:{head_line}: required column {n!r} is missing (header: {', '.join(header)})")
    num_cols = [h for h in header if h in numeric + optional_numeric]
    numbers = {h: [] for h in num_cols}
    texts = {h: [] for h in header if h not in numbers}
    lines = []
    for line_no, line in rows[1:]:
        cells = [c.strip() for c in next(csv.reader([line]))]
        if len(cells) != len(header):
            raise ConfigError(f"{src}:{line_no}: expected {len(header)} values ({', '.join(header)}), "
                              f"got {len(cells)}")
        for h, c in zip(header, cells, strict=True):
            if h in numbers:
                try:
                    v = float(c)
                except ValueError:
                    raise ConfigError(f"{src}:{line_no}: column {h}: expected a number, got {c!r}") from None
                if not math.isfinite(v):
                    raise ConfigError(f"{src}:{line_no}: column {h}: the value is not finite ({c})")
                numbers[h].append(v)
            else:
                if not c:
                    raise ConfigError(f"{src}:{line_no}: column {h}: empty value")
                texts[h].append(c)
        lines.append(line_no)
    if not lines:
        raise ConfigError(f"{src}: no data rows after the header")
    return Table(src, {k: np.array(v) for k, v in numbers.items()}, texts, lines)


POINT_COLUMNS = ("x_mm", "y_mm", "z_mm")


def read_points(path, require_names: bool = False, what: str = "tracker points") -> Table:
    """CSV of points: [point,] [cable,] x_mm, y_mm, z_mm. Adds a 'points_m' (N, 3) number column."""
    optional = () if require_names else ("point", "cable")
    t = read_csv(path, POINT_COLUMNS, ("point",) if require_names else (), (), optional, what)
    t.numbers["points_m"] = np.column_stack([t.numbers[c] for c in POINT_COLUMNS]) * MM
    if "point" in t.texts:
        seen = {}
        for i, name in enumerate(t.texts["point"]):
            if name in seen:
                raise ConfigError(f"{t.where(i)}: point {name!r} already measured on line {t.lines[seen[name]]}")
            seen[name] = i
    return t


def group_by_cable(t: Table, cable: str | None, names: list) -> dict:
    """{cable index: sub-table}: from the CSV's cable column, or all rows for the one `cable` given."""
    if "cable" in t.texts:
        groups: dict = {}
        for i, c in enumerate(t.texts["cable"]):
            groups.setdefault(resolve_cable(c, names, t.where(i)), []).append(i)
        if cable is not None:
            k = resolve_cable(cable, names, "--cable")
            if k not in groups:
                raise ConfigError(f"{t.source}: no rows for cable {cable}")
            groups = {k: groups[k]}
        return {k: t.subset(rows) for k, rows in sorted(groups.items())}
    if cable is None:
        raise ConfigError(f"{t.source}: the file has no 'cable' column; say which cable with --cable")
    return {resolve_cable(cable, names, "--cable"): t}


def resolve_cable(token: str, names: list, where: str) -> int:
    """'3', 'cable3' or a cable name from machine.cfg → the 0-based cable index."""
    s = str(token).strip()
    if s in names:
        return names.index(s)
    digits = s.lower().removeprefix("cable")
    if digits.isdigit() and 1 <= int(digits) <= len(names):
        return int(digits) - 1
    raise ConfigError(f"{where}: unknown cable {token!r} (expected 1..{len(names)} or one of {', '.join(names)})")


def load_transform(path) -> RigidTransform:
    """The tracker → robot transform saved by `calibrate frame --json FILE`."""
    src = str(path)
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        rot = np.array(d["rotation"], dtype=float)
        t = np.array(d["translation_mm"], dtype=float) * MM
    except OSError as e:
        raise ConfigError(f"{src}: cannot read the frame transform: {e.strerror}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{src}: not a frame transform from `calibrate frame` (need rotation and "
                          f"translation_mm): {e}") from None
    if rot.shape != (3, 3) or t.shape != (3,) or not np.all(np.isfinite(rot)) or not np.all(np.isfinite(t)):
        raise ConfigError(f"{src}: rotation must be 3×3 and translation_mm 3 finite numbers")
    if np.max(np.abs(rot @ rot.T - np.eye(3))) > 1e-6 or np.linalg.det(rot) < 0:
        raise ConfigError(f"{src}: rotation is not a proper rotation matrix")
    return RigidTransform(rot, t)


def _mm(v) -> list:
    return np.round(np.asarray(v, dtype=float) / MM, 6).tolist()


def _r(v, nd: int = 6):
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def pose_json(pose) -> list:
    """(6,) SI pose → [x, y, z] mm + [a, b, c] degrees."""
    p = np.asarray(pose, dtype=float)
    return _r(np.concatenate([p[:3] / MM, np.degrees(p[3:])]))


# --- frame registration ------------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameRegistration:
    """tracker → robot transform from the fixed frame points; names and fit per point."""

    names: list
    fit: RigidFit

    @property
    def transform(self) -> RigidTransform:
        return self.fit.transform

    def to_json(self) -> dict:
        tr = self.transform
        return {
            "kind": "frame_registration",
            "rotation": _r(tr.rotation, 9),
            "translation_mm": _mm(tr.translation_m),
            "pose": pose_json(pose_from_matrix(tr.translation_m, tr.rotation)),
            "rms_mm": round(self.fit.rms_m / MM, 6),
            "max_mm": round(self.fit.max_m / MM, 6),
            "tracker_accuracy_mm": round(TRACKER_ACCURACY_M / MM, 6),
            "points": [{"point": n, "residual_mm": _mm(r), "distance_mm": round(float(d) / MM, 6)}
                       for n, r, d in zip(self.names, self.fit.residuals_m, self.fit.distances_m, strict=True)],
        }


def register_frame(names: list, measured_m, nominal_m) -> FrameRegistration:
    """Rigid transform taking tracker coordinates (N, 3) onto the nominal robot-frame ones (N, 3)."""
    return FrameRegistration(list(names), fit_rigid(measured_m, nominal_m, "frame points"))


def match_points(measured: Table, reference: Table) -> tuple[list, np.ndarray, np.ndarray]:
    """Pair two point tables by name: (names, measured (N, 3), reference (N, 3)) in measured order."""
    ref = {n: i for i, n in enumerate(reference.texts["point"])}
    names, a, b = [], [], []
    for i, n in enumerate(measured.texts["point"]):
        if n not in ref:
            raise ConfigError(f"{measured.where(i)}: point {n!r} is not in {reference.source} "
                              f"(it has {', '.join(ref)})")
        names.append(n)
        a.append(measured.numbers["points_m"][i])
        b.append(reference.numbers["points_m"][ref[n]])
    return names, np.array(a), np.array(b)


# --- pulley and winch axis ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PulleyCalibration:
    """P_i (3,) m, the swivel axis e_z (3,) unit, a pulley-frame x direction (3,) and the circle fit."""

    cable: int
    position_m: np.ndarray
    axis: np.ndarray
    x_direction: np.ndarray
    circle: CircleFit
    axis_sign_from: str  # what decided the axis sign: "hint" or "fit (unresolved)"

    def config_updates(self) -> dict:
        k = f"cables[{self.cable}].pulley"
        return {f"{k}.position": np.round(self.position_m / MM, 4).tolist(), f"{k}.axis": _r(self.axis, 6)}

    def to_json(self) -> dict:
        return {"kind": "pulley", "cable": self.cable + 1, "position_mm": _mm(self.position_m),
                "axis": _r(self.axis, 9), "x_direction": _r(self.x_direction, 9),
                "axis_sign_from": self.axis_sign_from, **_circle_json(self.circle)}


def _circle_json(c: CircleFit) -> dict:
    return {"points": len(c.residuals_m), "circle_radius_mm": round(c.radius_m / MM, 6),
            "arc_deg": round(c.arc_deg, 3), "rms_mm": round(c.rms_m / MM, 6), "max_mm": round(c.max_m / MM, 6),
            "residuals_mm": _mm(c.residuals_m), "out_of_plane_rms_mm": round(
                float(np.sqrt(np.mean(c.out_of_plane_m**2))) / MM, 6),
            "centre_sigma_mm": _mm(c.centre_sigma_m), "axis_sigma_deg": round(math.degrees(c.normal_sigma_rad), 6)}


def calibrate_pulley(cable: int, points_m, axis_hint=None, x_direction_hint=None,
                     axis_offset_m: float = 0.0) -> PulleyCalibration:
    """Figure 17: the points the tracker ball draws as the pulley turns about its swivel axis.

    P_i = circle centre (+ axis_offset_m along the axis, for an adapter whose ball sits off P_i's plane);
    the axis is the circle normal, signed to agree with axis_hint (the current machine.cfg axis, which
    points away from the winch side). x_direction: x_direction_hint projected on the pulley plane, or
    towards the first point.
    """
    c = fit_circle(points_m, f"cable {cable + 1} pulley points", min_points=4, orient=axis_hint)
    n = c.normal
    d = None
    if x_direction_hint is not None:
        d = np.asarray(x_direction_hint, dtype=float)
        d = d - np.dot(d, n) * n
        if np.linalg.norm(d) < 1e-3:
            d = None
    if d is None:
        d = as_points(points_m)[0] - c.centre_m
        d = d - np.dot(d, n) * n
    return PulleyCalibration(cable, c.centre_m + axis_offset_m * n, n, d / np.linalg.norm(d), c,
                             "hint" if axis_hint is not None else "fit (unresolved)")


@dataclass(frozen=True)
class WinchAxisCalibration:
    """Figure 18: disk centre (3,) m, disk axis (3,) and the direction of the encoder's 0° (first point)."""

    cable: int
    centre_m: np.ndarray
    axis: np.ndarray
    zero_direction: np.ndarray
    circle: CircleFit

    def to_json(self) -> dict:
        return {"kind": "winch_axis", "cable": self.cable + 1, "centre_mm": _mm(self.centre_m),
                "axis": _r(self.axis, 9), "zero_direction": _r(self.zero_direction, 9), **_circle_json(self.circle)}


def calibrate_winch_axis(cable: int, points_m, axis_hint=None) -> WinchAxisCalibration:
    """Disk axis from ≥ 4 points on the disk; the first point is taken at the encoder's 0° (§3.3.1)."""
    c = fit_circle(points_m, f"cable {cable + 1} winch points", min_points=4, orient=axis_hint)
    d = as_points(points_m)[0] - c.centre_m
    d = d - np.dot(d, c.normal) * c.normal
    return WinchAxisCalibration(cable, c.centre_m, c.normal, d / np.linalg.norm(d), c)


# --- winding pattern ---------------------------------------------------------------------------------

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
            dw = _phase_demean(_wound(winch, th, ts, span0, r_init + 1e-3, pitch0), ph_idx, n_ph) - w1
            r_start[j] = r_init + 1e-3 * float(np.dot(dw, wy - w1) / np.dot(dw, dw))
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
    fitted_winch = replace(fitted_winch, max_angle_rad=float(
        radius_profile(fitted_winch).angle_for_wound(fitted_winch.capacity_m)))
    return WindingFit(cable, fitted_winch, sign, th, y, ph, lin_res, r_lin, lin_fit_res, res,
                      layer_index(fitted_winch, th), tuple(names), sigma, resolution_m)


def read_winding(path) -> Table:
    """CSV: [cable,] [phase,] angle_deg, length_mm (the draw-wire reading)."""
    return read_csv(path, ("angle_deg", "length_mm"), (), (), ("cable", "phase"), "draw-wire samples")


# --- preload and static equilibrium ------------------------------------------------------------------

_WRENCH_KEYS = ("Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm")


def wrench_json(w) -> dict:
    return {k: round(float(v), 4) for k, v in zip(_WRENCH_KEYS, w, strict=True)}


@dataclass(frozen=True)
class PreloadReport:
    """§3.3.3: tensions t_i = τ_i / r_e(θ_i) (8,) N and the equilibrium check of Table 6.

    wrench_n: the cables' Σ t_i u_i, Σ r_i × t_i u_i (6,) about the platform origin (robot frame) at the
    measured pose; theoretical_n: what they must balance, the platform weight (−w_ext); discrepancy_n:
    wrench − theoretical.
    """

    names: list
    pose: np.ndarray
    angle_rad: np.ndarray
    torque_nm: np.ndarray
    radius_m: np.ndarray
    tension_n: np.ndarray
    wrench_n: np.ndarray
    theoretical_n: np.ndarray

    @property
    def discrepancy_n(self) -> np.ndarray:
        return self.wrench_n - self.theoretical_n

    def to_json(self) -> dict:
        return {
            "kind": "preload", "pose": pose_json(self.pose),
            "cables": [{"cable": n, "angle_deg": round(math.degrees(a), 4), "torque_nm": round(float(q), 5),
                        "radius_mm": round(float(r) / MM, 5), "tension_n": round(float(t), 4)}
                       for n, a, q, r, t in zip(self.names, self.angle_rad, self.torque_nm, self.radius_m,
                                                self.tension_n, strict=True)],
            "mean_tension_n": round(float(np.mean(self.tension_n)), 4),
            "table_6": {"cables": wrench_json(self.wrench_n), "theoretical": wrench_json(self.theoretical_n),
                        "discrepancy": wrench_json(self.discrepancy_n)},
            "force_discrepancy_n": round(float(np.linalg.norm(self.discrepancy_n[:3])), 4),
            "moment_discrepancy_nm": round(float(np.linalg.norm(self.discrepancy_n[3:])), 4),
        }


def preload_report(machine: Machine, angle_rad, torque_nm, pose) -> PreloadReport:
    """Tensions from motor torques at rest and the static equilibrium of eq. 26 at the measured pose."""
    from cdpr_printer.model.robot import CableRobot

    n = machine.n_cables
    a = np.asarray(angle_rad, dtype=float).ravel()
    q = np.asarray(torque_nm, dtype=float).ravel()
    p = np.asarray(pose, dtype=float).ravel()
    if a.size != n or q.size != n:
        raise CalibrationError(f"preload: need an angle and a torque for each of the {n} cables, "
                               f"got {a.size} and {q.size}")
    if p.size != 6 or not np.all(np.isfinite(p)):
        raise CalibrationError(f"preload: the platform pose must be 6 finite numbers, got {p.tolist()}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(q))):
        raise CalibrationError("preload: the angles and torques must be finite")
    radius = np.array([radius_profile(c.winch).radius_at(a[i]) for i, c in enumerate(machine.cables)])
    t = q / radius
    if np.any(t < 0):
        i = int(np.argmin(t))
        raise CalibrationError(f"preload: {machine.cables[i].name} has a negative torque ({q[i]} N·m); a cable "
                               "only pulls — check the torque sign convention")
    robot = CableRobot(machine)
    w = robot.wrench_matrix(p[None, :])[0] @ t
    theo = -robot.external_wrench(p[None, :])[0]
    return PreloadReport([c.name for c in machine.cables], p, a, q, radius, t, w, theo)


def read_preload(path) -> Table:
    """CSV: cable, angle_deg, torque_nm (motor angle and torque of each winch at rest)."""
    return read_csv(path, ("angle_deg", "torque_nm"), ("cable",), (), (), "motor torques")


def preload_from_table(machine: Machine, t: Table, pose) -> PreloadReport:
    names = [c.name for c in machine.cables]
    idx = [resolve_cable(c, names, t.where(i)) for i, c in enumerate(t.texts["cable"])]
    missing = sorted(set(range(len(names))) - set(idx))
    if missing:
        raise ConfigError(f"{t.source}: no row for {', '.join(names[i] for i in missing)}; the equilibrium needs "
                          "all cables")
    if len(idx) != len(set(idx)):
        dup = next(i for i in idx if idx.count(i) > 1)
        raise ConfigError(f"{t.source}: {names[dup]} appears more than once")
    order = np.argsort(idx)
    return preload_report(machine, t.numbers["angle_deg"][order] * DEG, t.numbers["torque_nm"][order], pose)


# --- platform pose -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlatformPose:
    """§4.1: the platform pose (6,) m, rad from tracker points and their platform-frame positions."""

    names: list
    pose: np.ndarray
    fit: RigidFit

    def config_updates(self) -> dict:
        return {"print_volume.home_pose": pose_json(self.pose)}

    def to_json(self) -> dict:
        return {"kind": "platform_pose", "pose": pose_json(self.pose), "rms_mm": round(self.fit.rms_m / MM, 6),
                "max_mm": round(self.fit.max_m / MM, 6),
                "points": [{"point": n, "residual_mm": _mm(r), "distance_mm": round(float(d) / MM, 6)}
                           for n, r, d in zip(self.names, self.fit.residuals_m, self.fit.distances_m,
                                              strict=True)]}


def fit_platform_pose(names: list, platform_points_m, measured_m) -> PlatformPose:
    """Rigid fit of measured robot-frame points onto their platform-frame positions (≥ 3, not collinear):
    3 points on the Optim platform, 6 (two planes) on Init X."""
    fit = fit_rigid(platform_points_m, measured_m, "platform points")
    tr = fit.transform
    return PlatformPose(list(names), pose_from_matrix(tr.translation_m, tr.rotation), fit)


def anchor_number(name: str) -> int | None:
    """'2', 'CB2', 'B2', 'anchor2' → 2 (the platform anchor a sight is on), else None."""
    s = name.strip().lower()
    for prefix in ("anchor", "cb", "b"):
        if s.startswith(prefix) and s[len(prefix):].isdigit():
            return int(s[len(prefix):])
    return int(s) if s.isdigit() else None


def platform_points_from_anchors(machine: Machine, measured: Table) -> tuple[list, np.ndarray]:
    """Platform-frame positions of measured points named after platform anchors (Table 1)."""
    anchors = machine.platform.anchors_m
    out = []
    for i, n in enumerate(measured.texts["point"]):
        k = anchor_number(n)
        if k is None or not 1 <= k <= len(anchors):
            raise ConfigError(f"{measured.where(i)}: point {n!r} is not an anchor 1..{len(anchors)} "
                              "(name it 2, CB2 or anchor2, or give --platform-points)")
        out.append(anchors[k - 1])
    return list(measured.texts["point"]), np.array(out)


def pose_rotation(pose) -> np.ndarray:
    return rotation_matrices(np.asarray(pose, dtype=float)[None, :])[0]
