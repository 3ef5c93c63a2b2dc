"""Sums in the order numpy's own `.sum` takes them, written out as adds of whole arrays.

    add_in_order(parts) ; add_pairwise(parts) ; sum_sequential(x, axis) ; sum_as_numpy(x, axis)

The input shaper's fast paths (motion/input_shaper.py, motion/rounding_limit.py) replace reductions over strided
or sliding views, which cost 10–30× as much, by shifted adds; adding in numpy's order keeps their output the
same floats as the reduction they replace (tests/test_input_shaper_fast.py compares them).
"""

from __future__ import annotations

import numpy as np


def add_in_order(parts) -> np.ndarray:
    """((p0 + p1) + p2) + … of arrays of one shape: what numpy's sum gives over a short run (< 8) or along an
    axis that is not the innermost."""
    total = parts[0] + parts[1] if len(parts) > 1 else parts[0].copy()
    for part in parts[2:]:
        total += part
    return total


def add_pairwise(parts) -> np.ndarray:
    """p0 + p1 + … in the order numpy's pairwise sum takes a contiguous run of up to 128 values: in order
    below 8, else eight running partial sums over whole groups of 8, joined pairwise, then the rest in order."""
    k = len(parts)
    if k < 8:
        return add_in_order(parts)
    whole = k - k % 8
    r = [part.copy() for part in parts[:8]]
    for i in range(8, whole, 8):
        for j in range(8):
            r[j] += parts[i + j]
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    for part in parts[whole:]:
        total += part
    return total


def sum_sequential(x: np.ndarray, axis: int) -> np.ndarray:
    """x summed along a short axis (< 8) as numpy's `.sum(axis)` does, without its reduction machinery."""
    return add_in_order(np.moveaxis(x, axis, 0))


def sum_as_numpy(x: np.ndarray, axis: int) -> np.ndarray:
    """x summed along `axis` in the order numpy's `.sum` takes a contiguous run of values (`add_pairwise`)."""
    return add_pairwise(np.moveaxis(x, axis, 0))
