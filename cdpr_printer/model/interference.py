"""Cable–part interference: a height map of what is already printed, and straight cable segments against it.

The part is a height map over the bed: a grid of square cells in the robot frame's xy plane, each holding the
highest deposited tip z (m, robot frame) or −inf where nothing is printed. A cable is the straight segment
from its frame pulley's tangent point A_i to its platform anchor B_i (`pulley.tangent_points`); a point of
it lies inside the part when it is above the bed and more than `tolerance_m` below the height of its cell.
The height map over-estimates the part (a cell is as high as the highest bead that touches it), which is
what the tolerance absorbs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_printer.units import MM

_EDGE_M = 1e-9


@dataclass
class Penetration:
    """Per segment (N,): depth_m, how far the deepest point lies below the part's top (0 when clear), and
    that point x_m, y_m, z_m (robot frame; NaN when clear)."""

    depth_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray


class HeightMap:
    """Heights of the printed part over a rectangle of the bed.

    x0_m, y0_m: robot-frame corner of cell (0, 0); cell_m: cell size; nx, ny: cells along x and y;
    bed_z_m: the bed surface (robot frame z of G-code Z0). heights_m (nx, ny): −inf where nothing is printed.
    """

    def __init__(self, x0_m: float, y0_m: float, cell_m: float, nx: int, ny: int, bed_z_m: float):
        if not cell_m > 0 or nx < 1 or ny < 1:
            raise ValueError(f"a height map needs a positive cell and at least one cell, got {cell_m}, {nx}×{ny}")
        self.x0_m, self.y0_m, self.cell_m = float(x0_m), float(y0_m), float(cell_m)
        self.nx, self.ny = int(nx), int(ny)
        self.bed_z_m = float(bed_z_m)
        self.heights_m = np.full((self.nx, self.ny), -np.inf)
        self._lo = np.array([self.nx, self.ny])  # printed cells' index range, empty while lo > hi
        self._hi = np.array([-1, -1])
        self.top_m = -np.inf  # highest printed z

    @classmethod
    def over_box(cls, box_min_m, box_max_m, cell_m: float = MM) -> HeightMap:
        """A map over the xy extents of a printing box (robot frame, m), its bed at the box's bottom."""
        lo, hi = np.asarray(box_min_m, dtype=float), np.asarray(box_max_m, dtype=float)
        n = np.maximum(np.ceil((hi[:2] - lo[:2]) / cell_m - 1e-9).astype(int), 1)
        return cls(lo[0], lo[1], cell_m, n[0], n[1], lo[2])

    @property
    def empty(self) -> bool:
        return bool(self._lo[0] > self._hi[0])

    def cells(self, x, y):
        """Cell indices (ix, iy) of points (arrays in m) and whether each lies on the map."""
        ix = np.floor((np.asarray(x) - self.x0_m) / self.cell_m).astype(np.int64)
        iy = np.floor((np.asarray(y) - self.y0_m) / self.cell_m).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return ix, iy, inside

    def height_at(self, x, y) -> np.ndarray:
        """Part height (m, robot z) under points (arrays in m); −inf off the map or where nothing is printed."""
        ix, iy, inside = self.cells(x, y)
        out = np.full(np.shape(ix), -np.inf)
        out[inside] = self.heights_m[ix[inside], iy[inside]]
        return out

    def deposit(self, x, y, z) -> None:
        """Raise the cells under points (x, y) to at least z (arrays in m); points off the map are ignored."""
        ix, iy, inside = self.cells(x, y)
        if not inside.any():
            return
        ix, iy, z = ix[inside], iy[inside], np.broadcast_to(np.asarray(z, dtype=float), inside.shape)[inside]
        np.maximum.at(self.heights_m, (ix, iy), z)
        self._lo = np.minimum(self._lo, [ix.min(), iy.min()])
        self._hi = np.maximum(self._hi, [ix.max(), iy.max()])
        self.top_m = max(self.top_m, float(z.max()))

    def bounds(self):
        """(lo (3,), hi (3,)) robot-frame box around everything printed (bed to top), or None when empty."""
        if self.empty:
            return None
        c = self.cell_m
        lo = np.array([self.x0_m + self._lo[0] * c, self.y0_m + self._lo[1] * c, self.bed_z_m])
        hi = np.array([self.x0_m + (self._hi[0] + 1) * c, self.y0_m + (self._hi[1] + 1) * c, self.top_m])
        return lo, hi


def clip_to_box(a: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Slab method: parameters t0 ≤ t1 in [0, 1] where a + t·d (N, 3) lies in the box, and whether it does."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (lo - a) * inv
        tb = (hi - a) * inv
    t_near = np.where(d != 0, np.minimum(ta, tb), -np.inf)
    t_far = np.where(d != 0, np.maximum(ta, tb), np.inf)
    # a segment parallel to a slab is inside it for all t, or for none
    outside = (d == 0) & ((a < lo) | (a > hi))
    t0 = np.maximum(t_near.max(axis=1), 0.0)
    t1 = np.minimum(t_far.min(axis=1), 1.0)
    hit = (t0 <= t1) & ~outside.any(axis=1)
    return t0, t1, hit


def penetration(hmap: HeightMap, a_m: np.ndarray, b_m: np.ndarray, tolerance_m: float = 0.2e-3,
                spacing_m: float | None = None) -> Penetration:
    """How deep N straight segments a_m → b_m ((N, 3) robot frame, m) run into the printed part.

    Points are taken along each segment where it crosses the box around the part, at most spacing_m apart in
    xy (default half a cell) and always at both ends of that stretch. A point counts when it is above the
    bed and more than tolerance_m below its cell's height; its depth is the cell height minus its z.
    """
    a = np.asarray(a_m, dtype=float).reshape(-1, 3)
    b = np.asarray(b_m, dtype=float).reshape(-1, 3)
    n = a.shape[0]
    depth = np.zeros(n)
    nan = np.full(n, np.nan)
    out = Penetration(depth, nan.copy(), nan.copy(), nan.copy())
    box = hmap.bounds()
    if box is None or n == 0:
        return out
    lo, hi = box
    # a nanometre inside the printed cells' edges, so that a stretch's end rounds into its cell
    lo = lo + [_EDGE_M, _EDGE_M, 0.0]
    hi = hi - [_EDGE_M, _EDGE_M, tolerance_m]  # above top − tolerance nothing can count
    if hi[2] <= lo[2]:
        return out
    d = b - a
    t0, t1, hit = clip_to_box(a, d, lo, hi)
    rows = np.flatnonzero(hit)
    if rows.size == 0:
        return out
    spacing = 0.5 * hmap.cell_m if spacing_m is None else spacing_m
    xy_len = np.hypot(d[rows, 0], d[rows, 1]) * (t1[rows] - t0[rows])
    counts = np.maximum(np.ceil(xy_len / spacing).astype(np.int64), 1) + 1  # both ends, ≤ spacing apart
    owner = np.repeat(np.arange(rows.size), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(owner.size) - first[owner]
    frac = k / np.maximum(counts[owner] - 1, 1)
    seg = rows[owner]
    t = t0[seg] + (t1[seg] - t0[seg]) * frac
    p = a[seg] + d[seg] * t[:, None]
    deep = hmap.height_at(p[:, 0], p[:, 1]) - p[:, 2]
    inside = (deep > tolerance_m) & (p[:, 2] >= hmap.bed_z_m)
    if not inside.any():
        return out
    sel = np.flatnonzero(inside)
    # the deepest point of each segment: sort by (segment, depth), take the last of each segment
    order = sel[np.lexsort((deep[sel], seg[sel]))]
    last = np.flatnonzero(np.append(seg[order][1:] != seg[order][:-1], True))
    pick = order[last]
    s = seg[pick]
    depth[s] = deep[pick]
    out.x_m[s], out.y_m[s], out.z_m[s] = p[pick, 0], p[pick, 1], p[pick, 2]
    return out
