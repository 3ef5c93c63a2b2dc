"""What the calibration steps write: SI values rounded into mm, degrees and plain lists for JSON.

`mm_list(v)` m → mm (6 decimals), `rounded(v, nd)`, `pose_json(pose (6,)) -> [x, y, z mm, a, b, c deg]`,
`wrench_json(w (6,)) -> {Fx_N, …, Mz_Nm}`.
"""

from __future__ import annotations

import numpy as np

from cdpr_printer.units import MM


def mm_list(v) -> list:
    """m → mm, rounded to 6 decimals (a nm), as a list."""
    return np.round(np.asarray(v, dtype=float) / MM, 6).tolist()


def rounded(v, nd: int = 6):
    """Rounded to nd decimals, as a list (or a float for a scalar)."""
    return np.round(np.asarray(v, dtype=float), nd).tolist()


def pose_json(pose) -> list:
    """(6,) SI pose → [x, y, z] mm + [a, b, c] degrees."""
    p = np.asarray(pose, dtype=float)
    return rounded(np.concatenate([p[:3] / MM, np.degrees(p[3:])]))


_WRENCH_KEYS = ("Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm")


def wrench_json(w) -> dict:
    """(6,) [Fx Fy Fz] N + [Mx My Mz] N·m → a dict keyed by component and unit."""
    return {k: round(float(v), 4) for k, v in zip(_WRENCH_KEYS, w, strict=True)}
