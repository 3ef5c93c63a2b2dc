"""Calibration input at the edge: CSV tables with units in their headers, and the frame transform file.

`read_csv(path, numeric, text, optional_numeric, optional_text, what) -> Table`: numeric columns carry their unit
(`x_mm`, `angle_deg`, `torque_nm`); every bad header, row or value is a ConfigError naming the file and line.
The readers of each step: `read_points` (adds 'points_m' (N, 3) m), `read_winding`, `read_preload`;
`group_by_cable`, `resolve_cable`, `match_points` (pair two point tables by name) and `load_transform`
(the tracker → robot transform `calibrate frame --json` saved). Values stay in the file's units except
'points_m' and the transform, which are SI.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_printer.calibration.fitting import RigidTransform
from cdpr_printer.errors import ConfigError
from cdpr_printer.units import MM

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


def read_winding(path) -> Table:
    """CSV: [cable,] [phase,] angle_deg, length_mm (the draw-wire reading)."""
    return read_csv(path, ("angle_deg", "length_mm"), (), (), ("cable", "phase"), "draw-wire samples")


def read_preload(path) -> Table:
    """CSV: cable, angle_deg, torque_nm (motor angle and torque of each winch at rest)."""
    return read_csv(path, ("angle_deg", "torque_nm"), ("cable",), (), (), "motor torques")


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
