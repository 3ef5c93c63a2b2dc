# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The mode map's per-pose look-up as one compiled loop: the fast path of `ModeMap.axis_modes` (model/modes.py,
whose text says what the map holds and why a decided cell's picks are known in advance).

    axis_modes(poses, lo, step, top, hi_cell, cell_strides, cell_modes, decided, out, undecided) -> count

Built at install (setup.py, Cython) where a C compiler is; where it is not, `axis_modes` runs its numpy form,
the same weights and the same eight-term sums (tests/test_input_shaper_fast.py holds both to
`axis_modes_reference`). Per pose: its cell and trilinear weights as `ModeMap._cells` computes them, then the
12 values of the cell's picked modes summed over its corners, with no (N, 8, 12) gather in memory. A pose
whose cell is not decided is only flagged: the caller picks its modes the plain way.
"""


def axis_modes(const double[:, ::1] poses, const double[::1] lo, const double[::1] step, const double[::1] top,
               const Py_ssize_t[::1] hi_cell, const Py_ssize_t[::1] cell_strides,
               const double[:, :, ::1] cell_modes, const unsigned char[::1] decided,
               double[:, ::1] out, unsigned char[::1] undecided):
    """poses (N, 6) -> out (N, 12): each axis's picked frequency (6) and damping ratio (6) where the pose's cell is
    decided; undecided (N,) set to 1 where it is not (out's row left as it was). Returns how many are not.

    lo, step (3,): the grid's first node and spacing per axis (m); top (3,) the last node's index (as a float:
    positions clamp to [0, top]); hi_cell (3,) the last cell's index; cell_strides (3,) a cell's flat index
    per axis step; cell_modes (cells, 8, 12) and decided (cells,) as `ModeMap._cell_picks` gives them."""
    cdef Py_ssize_t n = poses.shape[0], r, a, c, v, index, count = 0
    cdef Py_ssize_t cell[3]
    cdef double hi[3]
    cdef double low[3]
    cdef double w[8]
    cdef double x, wxy, acc
    for r in range(n):
        index = 0
        for a in range(3):
            x = (poses[r, a] - lo[a]) / step[a]
            if not x >= 0.0:  # below the box (or NaN): its first node
                x = 0.0
            elif x > top[a]:
                x = top[a]
            cell[a] = <Py_ssize_t>x  # x ≥ 0: truncation is the floor
            if cell[a] > hi_cell[a]:
                cell[a] = hi_cell[a]
            hi[a] = x - cell[a]
            low[a] = 1.0 - hi[a]
            index += cell[a] * cell_strides[a]
        if not decided[index]:
            undecided[r] = 1
            count += 1
            continue
        # corner 4i + 2j + k is the upper node on x where i, on y where j, on z where k (`ModeMap._corners`)
        for c in range(4):
            wxy = (hi[0] if c & 2 else low[0]) * (hi[1] if c & 1 else low[1])
            w[2 * c] = wxy * low[2]
            w[2 * c + 1] = wxy * hi[2]
        for v in range(12):
            acc = 0.0
            for c in range(8):
                acc = acc + w[c] * cell_modes[index, c, v]
            out[r, v] = acc
    return count
