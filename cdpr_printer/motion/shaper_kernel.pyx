# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The input shaper's per-sample work as compiled loops: the fast path of `InputShaper._shape`
(motion/input_shaper.py, whose text says what the shaper computes and why).

    shape_taps(pv, ee, h, amps, times, w, period_s, compensate, delay_s, moved, e_moved, centroid)

Built at install (setup.py, Cython) where a C compiler is; where it is not, the shaper runs its numpy form, the
same sums in another order (tests/test_shaper_kernel.py holds the two within rounding). One pass over the
samples does what the numpy form does in ~150 passes over (samples × axes × impulses) arrays: per sample and
axis, the impulses of its shaper S (or of F = S·(2·D_d − S), expanded on the fly: 2·A_i at t_i + d, then
−A_i·A_j, twice for i < j, at t_i + t_j), each a linear interpolation between two rows at its fractional
time, summed relative to the sample's own value; E from the X, Y, Z shapers weighted by w; the centroid of
E's taps (the input sample the output belongs to).
"""

from libc.math cimport floor


cdef inline double _tap(const double[:, :, ::1] pv, int field, int row, int axis, double pos) noexcept nogil:
    """pv[field] at fractional row pos ≥ 0 of column axis (rows i0 and i0 + 1; the table repeats its last row)."""
    cdef int i0 = <int>pos  # pos ≥ 0: truncation is the floor
    cdef double frac = pos - i0
    cdef double a = pv[field, i0, axis]
    return a + frac * (pv[field, i0 + 1, axis] - a)


cdef inline double _etap(const double[:, ::1] ee, int field, double pos) noexcept nogil:
    cdef int i0 = <int>pos
    cdef double frac = pos - i0
    cdef double a = ee[field, i0]
    return a + frac * (ee[field, i0 + 1] - a)


def shape_taps(const double[:, :, ::1] pv, const double[:, ::1] ee, int h,
               const double[:, :, ::1] amps, const double[:, :, ::1] times, const double[:, ::1] w,
               double period_s, bint compensate, double delay_s,
               double[:, :, ::1] moved, double[:, ::1] e_moved, double[::1] centroid):
    """Shape rows h .. h + N − 1 of a buffer.

    pv (2, L + 1, 6): poses and velocities, the last row repeated; ee (2, L + 1): E and its rate likewise.
    amps, times (N, 6, n): each row's centred shapers S, positive amplitudes summing to 1, times in s ≥ 0.
    w (N, 3): E's weights of the X, Y, Z shapers. compensate: stream F = S·(2·D_d − S), d = delay_s.
    Out: moved (2, N, 6) and e_moved (2, N), each output minus the row's own value; centroid (N,) s, the
    E-weighted centroid of the taps."""
    cdef Py_ssize_t n_rows = amps.shape[0], n_imp = amps.shape[2]
    cdef Py_ssize_t r, j, i, q, f
    cdef int k
    cdef double inv = 1.0 / period_s
    cdef double ai, ti, aq, tq, a, t, pos, own_p, own_v, sp, sv, se, sr, sc, wj
    for r in range(n_rows):
        k = h + <int>r
        se = 0.0
        sr = 0.0
        sc = 0.0
        own_p = ee[0, k]
        own_v = ee[1, k]
        for j in range(6):
            sp = 0.0
            sv = 0.0
            wj = w[r, j] if j < 3 else 0.0
            for i in range(n_imp):
                ai = amps[r, j, i]
                ti = times[r, j, i]
                if compensate:
                    # 2·A_i at t_i + d, then the pairs −A_i·A_q (twice for i < q) at t_i + t_q
                    a = 2.0 * ai
                    t = ti + delay_s
                    pos = k - t * inv
                    if pos < 0.0:
                        pos = 0.0
                    sp += a * (_tap(pv, 0, k, j, pos) - pv[0, k, j])
                    sv += a * (_tap(pv, 1, k, j, pos) - pv[1, k, j])
                    if j < 3:
                        se += wj * a * (_etap(ee, 0, pos) - own_p)
                        sr += wj * a * (_etap(ee, 1, pos) - own_v)
                        sc += wj * a * t
                    for q in range(i, n_imp):
                        aq = amps[r, j, q]
                        tq = times[r, j, q]
                        a = -ai * aq * (1.0 if q == i else 2.0)
                        t = ti + tq
                        pos = k - t * inv
                        if pos < 0.0:
                            pos = 0.0
                        sp += a * (_tap(pv, 0, k, j, pos) - pv[0, k, j])
                        sv += a * (_tap(pv, 1, k, j, pos) - pv[1, k, j])
                        if j < 3:
                            se += wj * a * (_etap(ee, 0, pos) - own_p)
                            sr += wj * a * (_etap(ee, 1, pos) - own_v)
                            sc += wj * a * t
                else:
                    pos = k - ti * inv
                    if pos < 0.0:
                        pos = 0.0
                    sp += ai * (_tap(pv, 0, k, j, pos) - pv[0, k, j])
                    sv += ai * (_tap(pv, 1, k, j, pos) - pv[1, k, j])
                    if j < 3:
                        se += wj * ai * (_etap(ee, 0, pos) - own_p)
                        sr += wj * ai * (_etap(ee, 1, pos) - own_v)
                        sc += wj * ai * ti
            moved[0, r, j] = sp
            moved[1, r, j] = sv
        e_moved[0, r] = se
        e_moved[1, r] = sr
        centroid[r] = sc
