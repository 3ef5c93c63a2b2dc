# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The input shaper's per-sample work as compiled loops: the fast path of `InputShaper._shape`
(motion/input_shaper.py, whose text says what the shaper computes and why).

    moving_axes(table, active)
    delayed_rows(table, h, shift_rows, out)
    centred_impulses(kind, freq_hz, damping, delay_s, ei_damping, ei_amps, ei_times, active, amps, times)
    e_weights(table, h, times, compensate, delay_s, period_s, w)
    shape_taps(table, h, amps, times, w, period_s, compensate, delay_s, active, moved, centroid)

Built at install (setup.py, Cython) where a C compiler is; where it is not, the shaper runs its numpy form, the
same sums in another order (tests/test_input_shaper_fast.py holds the two within rounding). One pass over the
samples does what the numpy form does in ~150 passes over (samples × axes × impulses) arrays: per sample and
axis, the impulses of its shaper S (or of F = S·(2·D_d − S), expanded on the fly: 2·A_i at t_i + d, then
−A_i·A_j, twice for i < j, at t_i + t_j), each a linear interpolation between two rows at its fractional
time, summed relative to the sample's own value; E from the X, Y, Z shapers weighted by w; the centroid of
E's taps (the input sample the output belongs to). An axis that does not move in the whole buffer (`active`
false: a print's rotations, a layer's Z) is skipped: each of its taps would add A·0 to the sample's own value,
so the output is that value exactly, as the full sum gives it; its impulses are needed only for E (X, Y, Z).
"""

import numpy as np

from libc.math cimport ceil, exp, sqrt

cdef double PI = 3.141592653589793
cdef double SQRT2 = 1.4142135623730951


def moving_axes(const double[:, ::1] table, unsigned char[::1] active):
    """active[j] (6,) = 1 where axis j's pose or velocity (table columns j, 6 + j) is not the same in every row."""
    cdef Py_ssize_t rows = table.shape[0], j, c, row
    for j in range(6):
        active[j] = 0
        for c in (j, 6 + j):
            for row in range(1, rows):
                if table[row, c] != table[0, c]:
                    active[j] = 1
                    break
            if active[j]:
                break


def delayed_rows(const double[:, ::1] table, int h, double shift_rows, double[:, ::1] out):
    """Rows h .. of the table's buffer (table (L + 1, 14), the last row repeated) shift_rows later: each row the
    linear interpolation at row k − shift_rows, clamped to 0 .. L − 1 (`InputShaper._delayed`). out (N, 14)."""
    cdef Py_ssize_t n_rows = out.shape[0], cols = table.shape[1], r, c
    cdef double last = table.shape[0] - 2, pos, frac, a
    cdef int i0
    for r in range(n_rows):
        pos = (h + r) - shift_rows
        if pos < 0.0:
            pos = 0.0
        elif pos > last:
            pos = last
        i0 = <int>pos
        frac = pos - i0
        for c in range(cols):
            a = table[i0, c]
            out[r, c] = a + frac * (table[i0 + 1, c] - a)


def centred_impulses(int kind, const double[:, ::1] freq_hz, const double[:, ::1] damping, double delay_s,
                     const double[::1] ei_damping, const double[:, ::1] ei_amps, const double[:, ::1] ei_times,
                     const unsigned char[::1] active, double[:, :, ::1] amps, double[:, :, ::1] times):
    """Each row's and axis's shaper of `kind` (1 ZV, 2 MZV, 3 EI from its table: damping grid (G,), amplitudes
    and unit times (G, 3)) for modes freq_hz, damping (N, 6), amplitudes normalised to sum 1, its impulses
    moved so that its centroid lies at delay_s (none before 0): `impulses` and `InputShaper._centred`.
    amps, times (N, 6, n) out, n = 2 (ZV) or 3; of the rotation axes only where `active` (6,) (X, Y, Z always:
    E is shaped with them)."""
    cdef Py_ssize_t n_rows = freq_hz.shape[0], r, j, i, n = amps.shape[2]
    cdef Py_ssize_t g = ei_damping.shape[0], i0
    cdef double f, z, root, td, k, total, c, pos, frac, t
    cdef double a[3]
    cdef double u[3]
    for r in range(n_rows):
        for j in range(6):
            if j >= 3 and not active[j]:
                continue
            f = freq_hz[r, j]
            z = damping[r, j]
            root = sqrt(1.0 - z * z)
            td = 1.0 / (f * root)
            if kind == 1:
                k = exp(-z * PI / root)
                a[0] = 1.0
                a[1] = k
                u[0] = 0.0
                u[1] = 0.5
            elif kind == 2:
                k = exp(-0.75 * z * PI / root)
                a[0] = 1.0
                a[1] = k * SQRT2
                a[2] = k * k
                u[0] = 0.0
                u[1] = 0.375
                u[2] = 0.75
            else:
                pos = z / ei_damping[g - 1] * (g - 1)
                if pos < 0.0:
                    pos = 0.0
                elif pos > g - 1:
                    pos = g - 1
                i0 = <Py_ssize_t>pos
                if i0 > g - 2:
                    i0 = g - 2
                frac = pos - i0
                for i in range(3):
                    a[i] = ei_amps[i0, i] * (1.0 - frac) + ei_amps[i0 + 1, i] * frac
                    u[i] = ei_times[i0, i] * (1.0 - frac) + ei_times[i0 + 1, i] * frac
            total = 0.0
            for i in range(n):
                total += a[i]
            c = 0.0
            for i in range(n):
                a[i] /= total
                c += a[i] * (td * u[i])
            for i in range(n):
                t = td * u[i] + (delay_s - c)
                amps[r, j, i] = a[i]
                times[r, j, i] = t if t > 0.0 else 0.0


def e_weights(const double[:, ::1] table, int h, const double[:, :, ::1] times, bint compensate, double delay_s,
              double period_s, double[:, ::1] w):
    """E's weights of the X, Y, Z shapers for rows h .. h + N − 1 of the buffer, from its tip velocities (the
    table's columns 6..8; table (L + 1, 14) as `shape_taps` takes it): Σ v_j²/|v| over Σ |v| across the window
    of ceil(longest / period) + 1 rows up to each row, `longest` the latest impulse of the row's X, Y, Z shapers
    as streamed (times (N, 6, n) of S; F's latest is 2·S's, or S's + d if that is later), equal weights where
    nothing moved in it; each row's weights sum to 1 (`_e_weights`). w (N, 3) out. The window sums are
    differences of running sums, as the numpy form's."""
    cdef Py_ssize_t length = table.shape[0] - 1, n_rows = w.shape[0], n_imp = times.shape[2], r, j, i, row, lo
    cdef double speed, sq, den, total, window, longest, v
    cdef double[:, ::1] c_share = np.zeros((length + 1, 3))
    cdef double[::1] c_speed = np.zeros(length + 1)
    for row in range(length):
        sq = table[row, 6] * table[row, 6] + table[row, 7] * table[row, 7] + table[row, 8] * table[row, 8]
        speed = sqrt(sq)
        for j in range(3):
            v = table[row, 6 + j]
            c_share[row + 1, j] = c_share[row, j] + (v * v / speed if speed > 0.0 else 0.0)
        c_speed[row + 1] = c_speed[row] + speed
    for r in range(n_rows):
        row = h + r
        longest = 0.0
        for j in range(3):
            for i in range(n_imp):
                if times[r, j, i] > longest:
                    longest = times[r, j, i]
        if compensate:
            longest = longest + (longest if longest > delay_s else delay_s)
        window = ceil(longest / period_s) + 1.0
        lo = row + 1 - <Py_ssize_t>window
        if lo < 0:
            lo = 0
        den = c_speed[row + 1] - c_speed[lo]
        if den > 1e-300:
            for j in range(3):
                w[r, j] = (c_share[row + 1, j] - c_share[lo, j]) / den
        else:
            for j in range(3):
                w[r, j] = 1.0 / 3.0
        total = w[r, 0] + w[r, 1] + w[r, 2]
        for j in range(3):
            w[r, j] /= total


def shape_taps(const double[:, ::1] table, int h, const double[:, :, ::1] amps, const double[:, :, ::1] times,
               const double[:, ::1] w, double period_s, bint compensate, double delay_s,
               const unsigned char[::1] active, double[:, ::1] moved, double[::1] centroid):
    """Shape rows h .. h + N − 1 of a buffer.

    table (L + 1, 14): per row the pose (6), velocities (6), E and its rate, the last row repeated.
    amps, times (N, 6, n ≤ 3): each row's centred shapers S, positive amplitudes summing to 1, times in s ≥ 0.
    w (N, 3): E's weights of the X, Y, Z shapers. compensate: stream F = S·(2·D_d − S), d = delay_s.
    active (6,): the axes that move in the buffer (the others' rows are moved by exactly 0).
    Out: moved (N, 14), each output minus the row's own value (in the table's columns); centroid (N,) s, the
    E-weighted centroid of the taps."""
    cdef Py_ssize_t n_rows = amps.shape[0], n_imp = amps.shape[2], cols = table.shape[1]
    cdef Py_ssize_t r, j, i, q, m, n_taps
    cdef int k, i0
    cdef double inv = 1.0 / period_s
    cdef double ai, ti, pos, frac, wj, se, sr, sc, sp, sv, s_e, s_r, ct
    cdef double a[9]
    cdef double t[9]
    cdef const double* base = &table[0, 0]
    cdef const double* own
    cdef const double* lo
    cdef const double* hi
    for r in range(n_rows):
        k = h + <int>r
        own = base + k * cols
        se = 0.0
        sr = 0.0
        sc = 0.0
        for j in range(6):
            if not active[j]:
                moved[r, j] = 0.0
                moved[r, 6 + j] = 0.0
                if j >= 3:
                    continue
            # the impulses of this axis's shaper as streamed: S's, or F's (2·A_i at t_i + d, then the pairs
            # −A_i·A_q, twice for i < q, at t_i + t_q)
            n_taps = 0
            for i in range(n_imp):
                ai = amps[r, j, i]
                ti = times[r, j, i]
                if compensate:
                    a[n_taps] = 2.0 * ai
                    t[n_taps] = ti + delay_s
                    n_taps += 1
                    for q in range(i, n_imp):
                        a[n_taps] = -ai * amps[r, j, q] * (1.0 if q == i else 2.0)
                        t[n_taps] = ti + times[r, j, q]
                        n_taps += 1
                else:
                    a[n_taps] = ai
                    t[n_taps] = ti
                    n_taps += 1
            sp = 0.0
            sv = 0.0
            s_e = 0.0
            s_r = 0.0
            ct = 0.0
            for m in range(n_taps):
                pos = k - t[m] * inv
                if pos < 0.0:
                    pos = 0.0
                i0 = <int>pos  # pos ≥ 0: truncation is the floor
                frac = pos - i0
                lo = base + i0 * cols
                hi = lo + cols
                if active[j]:
                    sp += a[m] * (lo[j] + frac * (hi[j] - lo[j]) - own[j])
                    sv += a[m] * (lo[6 + j] + frac * (hi[6 + j] - lo[6 + j]) - own[6 + j])
                if j < 3:
                    s_e += a[m] * (lo[12] + frac * (hi[12] - lo[12]) - own[12])
                    s_r += a[m] * (lo[13] + frac * (hi[13] - lo[13]) - own[13])
                    ct += a[m] * t[m]
            if active[j]:
                moved[r, j] = sp
                moved[r, 6 + j] = sv
            if j < 3:
                wj = w[r, j]
                se += wj * s_e
                sr += wj * s_r
                sc += wj * ct
        moved[r, 12] = se
        moved[r, 13] = sr
        centroid[r] = sc
