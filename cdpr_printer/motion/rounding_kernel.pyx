# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The input shaper's rounding limit as one compiled pass over a block: the fast path of `RoundingLimit`
(motion/rounding_limit.py, whose text says what the limit computes and why).

    limit_rows(held z ×4, held x ×4, new z ×4, new x ×4, raw, lead, spread_half, back, ahead, strength_half,
               max_rounding_m, moving_tol_m_s, period_s, out poses, velocities, e, e rate)
        -> (samples, alpha_sum, limited)

Built at install (setup.py, Cython) where a C compiler is; where it is not, the limit runs its numpy steps
(`rounding_spread`, `raw_strength`, `limited_strength`, `blend`), and this does the same arithmetic in the same
order (the window sums as `ordered_sums` adds them, the dot products as numpy's einsum), so the two give the same
floats (built with -ffp-contract=off: no fused multiply-add where the processor has one). The rows are the held
rows followed by the new ones, read where they lie (no concatenation): the rounding across the path of each row
with a whole spread window, its spread and raw strength, the least raw strength over back + ahead + 1 rows (a
monotone queue, exact), its mean over ±strength_half rows, and the blend of poses, velocities, E and its rate
with α̇ times the rounding; the bookkeeping of the samples handed on while moving at the end.
"""

from libc.math cimport sqrt
from libc.stdlib cimport free, malloc


cdef struct Rows:
    # the fields the limit blends, of one run of rows (the held ones or the new ones), each at its address with
    # its strides in doubles: poses and velocities (rows, 6) of z (the shaped stream) and of x (the delayed
    # plan), then E and its rate (rows,) of each
    const double* zp
    const double* zv
    const double* xp
    const double* xv
    const double* ze
    const double* zev
    const double* xe
    const double* xev
    Py_ssize_t zp_r, zp_c, zv_r, zv_c, xp_r, xp_c, xv_r, xv_c, ze_r, zev_r, xe_r, xev_r


cdef Rows _rows(const double[:, :] zp, const double[:, :] zv, const double[:] ze, const double[:] zev,
                const double[:, :] xp, const double[:, :] xv, const double[:] xe, const double[:] xev):
    cdef Rows f
    cdef Py_ssize_t d = sizeof(double)
    f.zp, f.zp_r, f.zp_c = &zp[0, 0], zp.strides[0] // d, zp.strides[1] // d
    f.zv, f.zv_r, f.zv_c = &zv[0, 0], zv.strides[0] // d, zv.strides[1] // d
    f.xp, f.xp_r, f.xp_c = &xp[0, 0], xp.strides[0] // d, xp.strides[1] // d
    f.xv, f.xv_r, f.xv_c = &xv[0, 0], xv.strides[0] // d, xv.strides[1] // d
    f.ze, f.ze_r = &ze[0], ze.strides[0] // d
    f.zev, f.zev_r = &zev[0], zev.strides[0] // d
    f.xe, f.xe_r = &xe[0], xe.strides[0] // d
    f.xev, f.xev_r = &xev[0], xev.strides[0] // d
    return f


cdef void _across(Rows f, Py_ssize_t r0, Py_ssize_t r1, double moving_tol_m_s, double* across,
                  double* sq) noexcept nogil:
    """Rows r0 .. r1 − 1 of f: the rounding b = z − x (X, Y, Z) without its part along the summed velocity of z
    and x (rounding_spread's), into across (3 a row), and |b|² into sq."""
    cdef Py_ssize_t r, i
    cdef double b0, b1, b2, u0, u1, u2, speed, d
    for r in range(r0, r1):
        i = r - r0
        b0 = f.zp[r * f.zp_r] - f.xp[r * f.xp_r]
        b1 = f.zp[r * f.zp_r + f.zp_c] - f.xp[r * f.xp_r + f.xp_c]
        b2 = f.zp[r * f.zp_r + 2 * f.zp_c] - f.xp[r * f.xp_r + 2 * f.xp_c]
        u0 = f.zv[r * f.zv_r] + f.xv[r * f.xv_r]
        u1 = f.zv[r * f.zv_r + f.zv_c] + f.xv[r * f.xv_r + f.xv_c]
        u2 = f.zv[r * f.zv_r + 2 * f.zv_c] + f.xv[r * f.xv_r + 2 * f.xv_c]
        speed = sqrt((u0 * u0 + u1 * u1) + u2 * u2)
        if speed > moving_tol_m_s:
            u0 = u0 / speed
            u1 = u1 / speed
            u2 = u2 / speed
        else:
            u0 = u1 = u2 = 0.0
        d = (b0 * u0 + b2 * u2) + b1 * u1  # numpy's einsum adds the third term second
        b0 = b0 - d * u0
        b1 = b1 - d * u1
        b2 = b2 - d * u2
        across[3 * i] = b0
        across[3 * i + 1] = b1
        across[3 * i + 2] = b2
        sq[i] = (b0 * b0 + b2 * b2) + b1 * b1


cdef void _blend_rows(Rows f, Py_ssize_t r0, Py_ssize_t r1, const double* alpha, double period_s,
                      double* out_p, double* out_v, double* out_e, double* out_ev, long* counts,
                      double* alpha_sum) noexcept nogil:
    """Rows r0 .. r1 − 1 of f blended, x + α·(z − x) from its nearer end (rounding_limit.blend), the rates
    plus α̇·(z − x); alpha[1 + i] is the α of row r0 + i, alpha[i] and alpha[i + 2] its neighbours'. Out row i
    for row r0 + i; counts[0] += the rows with a rate not zero, alpha_sum += their α, counts[1] += those with
    α < 1."""
    cdef Py_ssize_t r, i, j
    cdef double a, w, rate, z, x, v, ez, ex
    cdef bint near, moving
    for r in range(r0, r1):
        i = r - r0
        a = alpha[i + 1]
        rate = alpha[i + 2] - alpha[i]
        if rate != 0.0:
            rate = rate / (2.0 * period_s)
        near = a >= 0.5  # x + α·(z − x) as z + (1 − α)·(x − z), else as x − α·(x − z)
        w = 1.0 - a if near else -a
        moving = False
        for j in range(6):
            z = f.zp[r * f.zp_r + j * f.zp_c]
            x = f.xp[r * f.xp_r + j * f.xp_c]
            out_p[6 * i + j] = (x - z) * w + (z if near else x)
            z = z - x
            x = f.xv[r * f.xv_r + j * f.xv_c]
            v = f.zv[r * f.zv_r + j * f.zv_c]
            v = ((x - v) * w + (v if near else x)) + rate * z
            out_v[6 * i + j] = v
            moving = moving | (v != 0.0)
        ez = f.ze[r * f.ze_r]
        ex = f.xe[r * f.xe_r]
        out_e[i] = (ex - ez) * w + (ez if near else ex)
        z = f.zev[r * f.zev_r]
        x = f.xev[r * f.xev_r]
        v = ((x - z) * w + (z if near else x)) + rate * (ez - ex)
        out_ev[i] = v
        if moving or v != 0.0:
            counts[0] += 1
            alpha_sum[0] += a
            if a < 1.0:
                counts[1] += 1


cdef inline double _add_pairwise(const double* x, Py_ssize_t k) noexcept nogil:
    """x[0] + … + x[k − 1] in ordered_sums.add_pairwise's order (numpy's over a short contiguous run)."""
    cdef double r0, r1, r2, r3, r4, r5, r6, r7, total
    cdef Py_ssize_t i, whole
    if k < 8:
        total = x[0]
        for i in range(1, k):
            total += x[i]
        return total
    whole = k - k % 8
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    for i in range(8, whole, 8):
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(whole, k):
        total += x[i]
    return total


def limit_rows(const double[:, :] zp_held, const double[:, :] zv_held, const double[:] ze_held,
               const double[:] zev_held, const double[:, :] xp_held, const double[:, :] xv_held,
               const double[:] xe_held, const double[:] xev_held,
               const double[:, :] zp, const double[:, :] zv, const double[:] ze, const double[:] zev,
               const double[:, :] xp, const double[:, :] xv, const double[:] xe, const double[:] xev,
               double[::1] raw, int lead, int spread_half, int back, int ahead, int strength_half,
               double max_rounding_m, double moving_tol_m_s, double period_s,
               double[:, ::1] out_p, double[:, ::1] out_v, double[::1] out_e, double[::1] out_ev):
    """One block through the limit.

    z: the shaped stream (S x), x: the delayed plan (x_d); each field's 2·lead held rows (…_held) and the block's
    N ≥ 1 new ones: poses and velocities (·, 6), E and its rate (·,). raw (keep + N,): the held raw strengths,
    keep = back + ahead + 2·strength_half + 2 of them, then the N new ones written here. Out (N rows): the rows
    lead .. lead + N − 1 of held and new, x_d + α·(S x − x_d), their rates with α̇·(S x − x_d). Returns the
    samples handed on while moving (a rate not zero), Σα over them and how many had α < 1. A summed velocity
    slower than moving_tol_m_s has no direction along the path."""
    cdef Py_ssize_t n = zp.shape[0], hold = zp_held.shape[0]
    cdef Py_ssize_t keep = raw.shape[0] - n
    cdef Py_ssize_t width = back + ahead + 1, n_least = keep + n - width + 1, n_alpha = n + 2
    cdef Py_ssize_t n_spread = 2 * spread_half + 1, n_mean = 2 * strength_half + 1
    cdef Py_ssize_t lo = hold - 2 * spread_half, m = n + 2 * spread_half, split
    cdef Py_ssize_t i, t, r, head, tail
    cdef Rows held = _rows(zp_held, zv_held, ze_held, zev_held, xp_held, xv_held, xe_held, xev_held)
    cdef Rows new = _rows(zp, zv, ze, zev, xp, xv, xe, xev)
    cdef double m0, m1, m2, spread, a
    cdef double alpha_sum = 0.0
    cdef long counts[2]
    cdef double* across = <double*>malloc(4 * m * sizeof(double))  # b across the path (m, 3), then |b|² (m,)
    cdef double* sq = across + 3 * m
    cdef double* least = <double*>malloc((n_least + n_alpha) * sizeof(double))
    cdef double* alpha = least + n_least
    cdef Py_ssize_t* queue = <Py_ssize_t*>malloc((keep + n) * sizeof(Py_ssize_t))
    if across == NULL or least == NULL or queue == NULL:
        free(across)
        free(least)
        free(queue)
        raise MemoryError()
    counts[0] = counts[1] = 0
    with nogil:
        # the rounding across the path of the held rows lo.. and of the new ones
        _across(held, lo, hold, moving_tol_m_s, across, sq)
        _across(new, 0, n, moving_tol_m_s, across + 3 * (hold - lo), sq + (hold - lo))
        # each new row's spread (RMS about the window mean over ±spread_half rows) and raw strength
        for i in range(n):
            m0 = across[3 * i]
            m1 = across[3 * i + 1]
            m2 = across[3 * i + 2]
            for t in range(1, n_spread):
                m0 += across[3 * (i + t)]
                m1 += across[3 * (i + t) + 1]
                m2 += across[3 * (i + t) + 2]
            m0 = m0 / n_spread
            m1 = m1 / n_spread
            m2 = m2 / n_spread
            spread = _add_pairwise(sq + i, n_spread) / n_spread - ((m0 * m0 + m2 * m2) + m1 * m1)
            spread = sqrt(spread) if spread > 0.0 else 0.0
            a = max_rounding_m / (spread if spread > 1e-300 else 1e-300)
            raw[keep + i] = a if a < 1.0 else 1.0
        # the least raw strength over each run of width rows (a queue of rows whose values rise), then α
        head = tail = 0
        for r in range(keep + n):
            while tail > head and raw[queue[tail - 1]] >= raw[r]:
                tail -= 1
            queue[tail] = r
            tail += 1
            if queue[head] <= r - width:
                head += 1
            if r >= width - 1:
                least[r - width + 1] = raw[queue[head]]
        for i in range(n_alpha):
            alpha[i] = _add_pairwise(least + i, n_mean) / n_mean
        # rows lead .. lead + N − 1 blended: the held ones up to hold, then the new ones
        split = min(hold, lead + n)
        _blend_rows(held, lead, split, alpha, period_s, &out_p[0, 0], &out_v[0, 0], &out_e[0], &out_ev[0],
                    counts, &alpha_sum)
        i = split - lead
        _blend_rows(new, 0, lead + n - split, alpha + i, period_s, &out_p[0, 0] + 6 * i, &out_v[0, 0] + 6 * i,
                    &out_e[0] + i, &out_ev[0] + i, counts, &alpha_sum)
    free(across)
    free(least)
    free(queue)
    return counts[0], alpha_sum, counts[1]
