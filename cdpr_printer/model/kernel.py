"""The inverse chain of `robot.py` as one compiled loop over poses (numba): the fast path of `CableRobot.inverse`.

The same equations as the numpy path (`CableRobot.inverse_numpy`, kept as the reference the tests compare
against), fused per pose so that nothing but the results touches memory: anchors B_i (eq. 1), the frame
pulleys (eqs. 2–11), the wrench matrix (eq. 24), the exact tension distribution (eqs. 26–27, `tension.exact`),
the elastic factor (eq. 22), the winding inverse (eqs. 12–19) by the same fixed point, and each pose's first
limit in `CableRobot._classify`'s order. `compiled_chain.py` binds it to one robot and calls it.

The exact distribution's unconstrained optimum is the tension vector nearest to t_ref that balances the
wrench, t = t_ref − Wᵀ(W Wᵀ)⁻¹(W t_ref + w_ext): the same vector as t_p + H Hᵀ(t_ref − t_p) of
`tension.exact` (both are the orthogonal projection of t_ref onto the affine set W t = −w_ext), found by a
6 × 6 Cholesky solve instead of a QR. Where it leaves the bounds (~0.5 % of poses in the workspace, ~10 %
with the checker's 5 N margin), `_project_onto_polygon` does `tension._project_onto_polygon`'s search with a
null-space basis from the same Cholesky factor. Only a pose whose W Wᵀ is not safely positive definite is
left to the caller (status 2), which solves it with numpy's QR.

numba is optional (`available()`): where it does not install (or CDPR_PRINTER_NO_JIT=1), `robot.py` runs the
numpy path. The compiled chain is cached next to this file (`cache=True`), so only the first run compiles.
"""

from __future__ import annotations

import importlib.util
import math
import os
import threading

import numpy as np

_FEAS_TOL_N = 1e-9  # as tension._FEAS_TOL_N
_THETA_TOL_RAD = 1e-12  # as robot._THETA_TOL_RAD
_MAX_FIXED_POINT = 30
_CHOL_MIN_PIVOT = 1e-10  # W Wᵀ pivots below this (relative to its largest diagonal) go to the QR path
_VERTEX_TOL = 1e-9  # as tension._project_onto_polygon: a candidate this far past a line is still feasible

# Loading the compiled chain costs a fixed time per process (numba's import and its cache: a few tenths of a
# second, more on a busy machine) and about 100 MiB of memory (LLVM), which pays only where many poses follow.
# `CableRobot.inverse` therefore evaluates the first LOAD_AFTER_POSES poses of a process with numpy and then
# calls `load()`; `evaluate` uses the chain only once loaded; a benchmark or a test calls `load()` at once.
# The results agree to rounding either way (tests/test_model_kernel.py).
LOAD_AFTER_POSES = 50_000

inverse_chain = None  # the compiled chain once `load()` has run
_LOAD_LOCK = threading.Lock()


def available() -> bool:
    """True where the compiled chain can run (numba is installed and CDPR_PRINTER_NO_JIT is not set)."""
    return not os.environ.get("CDPR_PRINTER_NO_JIT") and importlib.util.find_spec("numba") is not None


def loaded() -> bool:
    return inverse_chain is not None


def load() -> bool:
    """Compile (the first time; then from numba's cache next to this file) and bind `inverse_chain`.
    Returns False where numba is not available."""
    if inverse_chain is not None:
        return True
    if not available():
        return False
    with _LOAD_LOCK:
        if inverse_chain is None:
            _bind()
    return True


def _bind() -> None:
    global inverse_chain, _seg, _radius_at, _angle_for_wound, _winch_span, _worst_slack, _intersection
    global _project_onto_polygon
    import numba

    inline = numba.njit(inline="always", error_model="numpy")
    _seg = inline(_seg)
    _radius_at = inline(_radius_at)
    _angle_for_wound = inline(_angle_for_wound)
    _winch_span = inline(_winch_span)
    _worst_slack = inline(_worst_slack)
    _intersection = inline(_intersection)
    # the projection is not inlined: it runs for the few poses whose optimum leaves the bounds
    _project_onto_polygon = numba.njit(error_model="numpy")(_project_onto_polygon)
    # contract: a·b + c as one fused multiply-add (one rounding instead of two, within the tests' 1e-10 of the
    # numpy path); 5 % of the chain's time. No other fast-math flag: they bought nothing measurable.
    inverse_chain = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(_inverse_chain)


def _seg(prof, row, i, k_n, x, hint):
    """Largest k in [0, k_n − 2] with prof[row, i, k] ≤ x (searchsorted(side='right') − 1, clipped), tried first
    at `hint` (the piece found last time: consecutive poses and steps rarely leave it), else a branch-free count
    over the ~20 breakpoints of a winch. The answer is the same either way."""
    if (hint == 0 or prof[row, i, hint] <= x) and (hint == k_n - 2 or x < prof[row, i, hint + 1]):
        return hint
    k = 0
    for j in range(1, k_n - 1):
        k += prof[row, i, j] <= x
    return k


# prof (4, 8, K): per cable the breakpoints θ, r_e, wound length and each piece's slope dr_e/dθ, as one array:
# every array a helper receives costs numba an atomic reference count pair per call
def _radius_at(prof, i, k_n, th, hint):
    """np.interp(th, θ_b[i], r_b[i]): the piecewise-linear r_e(θ) of cable i, clamped at both ends; and the
    piece (the next hint)."""
    if th <= prof[0, i, 0]:
        return prof[1, i, 0], 0
    if th >= prof[0, i, k_n - 1]:
        return prof[1, i, k_n - 1], k_n - 2
    k = _seg(prof, 0, i, k_n, th, hint)
    return prof[3, i, k] * (th - prof[0, i, k]) + prof[1, i, k], k


def _angle_for_wound(prof, i, k_n, w, hint):
    """RadiusProfile.angle_for_wound of cable i for one value; and the piece (the next hint)."""
    k = _seg(prof, 2, i, k_n, w, hint)
    t0 = prof[0, i, k]
    r0 = prof[1, i, k]
    if prof[2, i, 0] <= w <= prof[2, i, k_n - 1]:
        slope = prof[3, i, k]
    else:
        slope = 0.0
    dw = w - prof[2, i, k]
    disc = math.sqrt(max(r0 * r0 + 2.0 * slope * dw, 0.0))
    return t0 + 2.0 * dw / (r0 + disc), k


def _winch_span(r_e, r_p, d, psi, cfg):
    """winch.winch_span's length for one cable (d = |E − M| and ψ precomputed)."""
    c = (r_e - r_p) if cfg == 1 else -(r_e + r_p)
    q = c / d
    if q > 1.0:
        q = 1.0
    elif q < -1.0:
        q = -1.0
    beta = psi + math.acos(q)
    return math.sqrt(max(d * d - c * c, 0.0)) + r_p * beta


def _inverse_chain(poses, tens_in, w_ext_in, given, has_wext, elastic, lo, hi, torque_max, tref,
                   cab, cabi, prof, span_tab, scal,
                   l_robot_o, l_winch_o, length_o, free_o, tension_o, theta_o, radius_o, layer_o,
                   torque_o, wound_o, pose_f_o, pose_i_o, u_o, r_o):
    """The whole inverse chain for N poses; see the module text. The machine's constants come packed by
    `pack_constants` (cab, cabi, prof, span_tab, scal); lo, hi the tension bounds (N), torque_max N·m.

    given: 0 the exact distribution, 1 the tensions tens_in (N, 8), classified against [lo, hi] as
    CableRobot.inverse_numpy does, 2 tens_in without a tension classification (the caller has one).
    pose_f_o (2, N): the tension margin (N) and the limit's amount; pose_i_o (3, N): status (0 done, 2 W Wᵀ is
    not safely positive definite: nothing else is set and the caller solves the pose), the limit kind as
    CableRobot._classify orders them (0 none, 1 tension, 2 unwound, 3 capacity, 4 torque) and its cable
    (-1 none singled out). The amount: for a tension failure how far the tensions miss [lo, hi] (N), else
    the worst cable's excess (mm of cable past the clamp or the capacity, N·m over the motor; 0 for none).
    Returns the number of poses with status 2."""
    n_pose = poses.shape[0]
    m = cab.shape[1]
    want_geo = u_o.shape[0] > 0
    es, weight_n, mm_unit = scal[0], scal[1], scal[5]
    cog_x, cog_y, cog_z = scal[2], scal[3], scal[4]
    wmat = np.empty((6, m))
    lr = np.empty(m)
    cb_a = np.empty(m)  # cos β, sin β of each cable's frame pulley wrap
    sb_a = np.empty(m)
    t = np.empty(m)
    mm = np.empty((6, 6))
    b = np.empty(6)
    # the polygon projection's scratch
    pj_z, pj_p, pj_h = np.empty((6, m)), np.empty((m, m)), np.empty((2, m))
    pj_tp, pj_g, pj_c = np.empty(m), np.empty((2, 2 * m)), np.empty(2 * m)
    hint_w = np.zeros(m, dtype=np.int64)  # the pieces of r_e(θ) each cable was on at the last pose
    hint_t = np.zeros(m, dtype=np.int64)
    n_unsolved = 0
    for n in range(n_pose):
        a_ang, b_ang, c_ang = poses[n, 3], poses[n, 4], poses[n, 5]
        ca, sa = math.cos(a_ang), math.sin(a_ang)
        cb, sb = math.cos(b_ang), math.sin(b_ang)
        cc, sc = math.cos(c_ang), math.sin(c_ang)
        r00, r01, r02 = cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa
        r10, r11, r12 = sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa
        r20, r21, r22 = -sb, cb * sa, cb * ca
        for i in range(m):
            ax, ay, az = cab[0, i], cab[1, i], cab[2, i]
            rx = r00 * ax + r01 * ay + r02 * az
            ry = r10 * ax + r11 * ay + r12 * az
            rz = r20 * ax + r21 * ay + r22 * az
            dx = rx + poses[n, 0] - cab[3, i]
            dy = ry + poses[n, 1] - cab[4, i]
            dz = rz + poses[n, 2] - cab[5, i]
            x = cab[6, i] * dx + cab[7, i] * dy + cab[8, i] * dz
            y = cab[9, i] * dx + cab[10, i] * dy + cab[11, i] * dz
            z = cab[12, i] * dx + cab[13, i] * dy + cab[14, i] * dz
            rho = math.sqrt(x * x + y * y)
            if rho > 0.0:
                calp, salp = x / rho, y / rho
            else:  # arctan2(0, 0) = 0
                calp, salp = 1.0, 0.0
            rp = cab[15, i]
            mx = rho - rp
            d = math.sqrt(mx * mx + z * z)
            q1 = min(max(z / d, -1.0), 1.0)
            q2 = min(max(rp / d, -1.0), 1.0)
            # β = acos q1 + asin q2 (in [0, 3π/2]: q2 = r_p/d > 0): its cosine and sine by the sum formulas,
            # β itself by one atan2 (one libm call instead of two; acos is the slowest of them)
            s1 = math.sqrt(1.0 - q1 * q1)
            c2 = math.sqrt(1.0 - q2 * q2)
            cos_b = q1 * c2 - s1 * q2
            sin_b = s1 * c2 + q1 * q2
            cb_a[i], sb_a[i] = cos_b, sin_b
            sx2 = rho - rp * (1.0 - cos_b)
            sz = z - rp * sin_b
            span = math.sqrt(sx2 * sx2 + sz * sz)
            lr[i] = span
            inv = 1.0 / span
            u2 = -sx2 * inv
            uzp = -sz * inv
            uxp, uyp = calp * u2, salp * u2
            ux = cab[6, i] * uxp + cab[9, i] * uyp + cab[12, i] * uzp
            uy = cab[7, i] * uxp + cab[10, i] * uyp + cab[13, i] * uzp
            uz = cab[8, i] * uxp + cab[11, i] * uyp + cab[14, i] * uzp
            wmat[0, i] = ux
            wmat[1, i] = uy
            wmat[2, i] = uz
            wmat[3, i] = ry * uz - rz * uy
            wmat[4, i] = rz * ux - rx * uz
            wmat[5, i] = rx * uy - ry * ux
            if want_geo:
                u_o[n, i, 0], u_o[n, i, 1], u_o[n, i, 2] = ux, uy, uz
                r_o[n, i, 0], r_o[n, i, 1], r_o[n, i, 2] = rx, ry, rz
        # the wrap angles in a loop of their own: the loop above then has no call, and its square roots and
        # divisions of the eight cables overlap
        for i in range(m):
            beta = math.atan2(sb_a[i], cb_a[i])
            if beta < 0.0:
                beta += 2.0 * math.pi
            lr[i] = cab[15, i] * beta + lr[i]
            l_robot_o[n, i] = lr[i]
        status = 0
        t_kind_cable = -2  # the tensions' own verdict: -2 within the bounds, else kind 1 with that cable
        if given:
            for i in range(m):
                t[i] = tens_in[n, i]
            if given == 1:  # as inverse_numpy: feasible within [lo, hi], limiting the cables at or past one
                off = False
                for i in range(m):
                    off = off or t[i] < lo or t[i] > hi
                if off:
                    t_kind_cable = -1
                    for i in range(m):
                        if t[i] <= lo or t[i] >= hi:
                            t_kind_cable = i
                            break
        else:
            # b = W t_ref + w_ext; M = W Wᵀ
            if has_wext:
                for k in range(6):
                    b[k] = w_ext_in[n, k]
            else:  # gravity about the platform origin: F = (0, 0, −m g), M = (R cog) × F
                cgx = r00 * cog_x + r01 * cog_y + r02 * cog_z
                cgy = r10 * cog_x + r11 * cog_y + r12 * cog_z
                fz = -weight_n
                b[0] = 0.0
                b[1] = 0.0
                b[2] = fz
                b[3] = cgy * fz
                b[4] = -cgx * fz
                b[5] = 0.0
            # cable by cable into 6 + 21 independent sums (each a chain of 8 additions, in the same order as
            # before): the chains overlap instead of waiting on one another's adds
            for k in range(6):
                for j in range(k + 1):
                    mm[k, j] = 0.0
            for i in range(m):
                ti = tref[i]
                for k in range(6):
                    wk = wmat[k, i]
                    b[k] += wk * ti
                    for j in range(k + 1):
                        mm[k, j] += wk * wmat[j, i]
            # Cholesky M = L Lᵀ in the lower triangle of mm
            scale_d = 0.0
            for k in range(6):
                scale_d = max(scale_d, mm[k, k])
            for k in range(6):
                s = mm[k, k]
                for j in range(k):
                    s -= mm[k, j] * mm[k, j]
                if s <= _CHOL_MIN_PIVOT * scale_d:
                    status = 2
                    break
                piv = math.sqrt(s)
                mm[k, k] = piv
                for r in range(k + 1, 6):
                    s2 = mm[r, k]
                    for j in range(k):
                        s2 -= mm[r, j] * mm[k, j]
                    mm[r, k] = s2 / piv
            if status == 0:
                for k in range(6):  # L z = b
                    s = b[k]
                    for j in range(k):
                        s -= mm[k, j] * b[j]
                    b[k] = s / mm[k, k]
                for k in range(5, -1, -1):  # Lᵀ y = z
                    s = b[k]
                    for j in range(k + 1, 6):
                        s -= mm[j, k] * b[j]
                    b[k] = s / mm[k, k]
                outside = False
                for i in range(m):
                    s = tref[i]
                    for k in range(6):
                        s -= wmat[k, i] * b[k]
                    t[i] = s
                    outside = outside or s < lo - _FEAS_TOL_N or s > hi + _FEAS_TOL_N
                if outside:  # tension.exact's projection onto the polygon, its verdict and limiting cable
                    t_kind_cable = _project_onto_polygon(wmat, mm, t, tref, lo, hi, pj_z, pj_p, pj_h, pj_tp, pj_g, pj_c)
        pose_i_o[0, n] = status
        if status:
            n_unsolved += 1
            continue
        marg = np.inf
        for i in range(m):
            marg = min(marg, t[i] - lo, hi - t[i])
        pose_f_o[0, n] = marg
        for i in range(m):
            ti = t[i]
            tension_o[n, i] = ti
            sc_e = es / (ti + es) if elastic else 1.0
            outer = cab[16, i] + lr[i]
            target = cab[17, i] - outer * sc_e
            k_n = cabi[0, i]
            # no array is bound to a new name inside the pose loop: each such binding costs numba an atomic
            # reference count pair (NRT_incref/decref), which took a third of this loop's time
            rp, d, psi, cfg = cab[18, i], cab[19, i], cab[20, i], cabi[1, i]
            # the span is remembered with its radius: on a flat piece of r_e(θ) it is not computed again
            r_last = prof[1, i, 0]
            lw = cab[21, i]
            th, kw = _angle_for_wound(prof, i, k_n, target - sc_e * lw, hint_w[i])
            done = False
            kt = hint_t[i]
            for _ in range(_MAX_FIXED_POINT):
                r, kt = _radius_at(prof, i, k_n, th, kt)
                if r == r_last:  # the next step would repeat this one exactly: θ has converged
                    break
                # on a flat piece r is that piece's breakpoint radius exactly, whose span is tabulated
                if prof[3, i, kt] == 0.0 and r == prof[1, i, kt]:
                    lw = span_tab[i, kt]
                else:
                    lw = _winch_span(r, rp, d, psi, cfg)
                r_last = r
                th_new, kw = _angle_for_wound(prof, i, k_n, target - sc_e * lw, kw)
                moved = abs(th_new - th) >= _THETA_TOL_RAD
                th = th_new
                if not moved:
                    done = True
                    break
            if done or _ == _MAX_FIXED_POINT - 1:  # r and lw are those of the θ before the last step
                r, kt = _radius_at(prof, i, k_n, th, kt)
                if r != r_last:
                    if prof[3, i, kt] == 0.0 and r == prof[1, i, kt]:
                        lw = span_tab[i, kt]
                    else:
                        lw = _winch_span(r, rp, d, psi, cfg)
            hint_w[i], hint_t[i] = kw, kt
            theta_o[n, i] = th
            radius_o[n, i] = r
            l_winch_o[n, i] = lw
            wound_o[n, i] = target - sc_e * lw
            length = lw + outer
            length_o[n, i] = length
            free_o[n, i] = length * sc_e
            torque_o[n, i] = ti * r
            if cabi[2, i]:
                layer_o[n, i] = max(int(math.floor((th - cab[22, i]) / (2.0 * math.pi))) + 1, 0)
            else:
                layer_o[n, i] = 0
        # the limits in _classify's order: tension, −wound > 0, wound − capacity > 0, torque − torque_max > 0
        kind = 0
        worst = -1
        excess = 0.0
        if t_kind_cable > -2:
            kind, worst, excess = 1, t_kind_cable, max(-marg, 0.0)
        else:
            for code in range(2, 5):
                for i in range(m):
                    if code == 2:
                        e = -wound_o[n, i]
                    elif code == 3:
                        e = wound_o[n, i] - cab[23, i]
                    else:
                        e = torque_o[n, i] - torque_max
                    if worst < 0 or e > excess:
                        worst, excess = i, e
                if excess > 0.0:
                    kind = code
                    excess = excess / mm_unit if code < 4 else excess
                    break
                worst = -1
        pose_i_o[1, n] = kind
        pose_i_o[2, n] = worst
        pose_f_o[1, n] = excess if kind else 0.0
    return n_unsolved


def _worst_slack(g, c, k_n, x, y, stop):
    """max_k g_k·(x, y) − c_k over the polygon's k_n lines, given up as soon as it passes `stop`."""
    worst = -np.inf
    for k in range(k_n):
        s = g[0, k] * x + g[1, k] * y - c[k]
        if s > worst:
            worst = s
            if worst > stop:
                break
    return worst


def _intersection(g, c, p, q):
    """Where the polygon's lines p and q meet: (True, x, y), or (False, 0, 0) when they are parallel."""
    det = g[0, p] * g[1, q] - g[1, p] * g[0, q]
    if abs(det) <= 1e-12:
        return False, 0.0, 0.0
    return True, (c[p] * g[1, q] - c[q] * g[1, p]) / det, (g[0, p] * c[q] - g[0, q] * c[p]) / det


def _project_onto_polygon(wmat, chol, t, tref, lo, hi, z, pm, h, tp, g, c):
    """tension.exact's projection for one pose whose optimum t (m,) leaves [lo, hi]: the same candidates (λ*
    projected onto each of the 2m lines, then the lines' pairwise intersections, in the same order) and the
    same choice (the nearest feasible one; else the least violating). t becomes those tensions. Returns -2
    if they are within the bounds, else the first cable of the conflicting bounds (-1 if none).

    The null-space basis H comes from P = I − Wᵀ(W Wᵀ)⁻¹W = I − ZᵀZ, Z = L⁻¹W with the chain's Cholesky
    factor L, not from a QR: H differs from tension.exact's by a rotation of the λ plane, which moves
    neither the polygon's lines nor the nearest point in tension space."""
    m = t.shape[0]
    for i in range(m):
        for k in range(6):
            s = wmat[k, i]
            for j in range(k):
                s -= chol[k, j] * z[j, i]
            z[k, i] = s / chol[k, k]
    for i in range(m):
        for j in range(i, m):
            s = 1.0 if i == j else 0.0
            for k in range(6):
                s -= z[k, i] * z[k, j]
            pm[i, j] = s
            pm[j, i] = s
    for i in range(m):  # the minimum-norm particular solution t_p = t − P t_ref
        s = t[i]
        for j in range(m):
            s -= pm[i, j] * tref[j]
        tp[i] = s
    # H: P's largest column, normalised, then the column that keeps most of its length once that one is
    # taken out (|P e_j|² = P_jj), Gram–Schmidt done twice
    j1 = 0
    for j in range(1, m):
        if pm[j, j] > pm[j1, j1]:
            j1 = j
    s = 0.0
    for i in range(m):
        s += pm[i, j1] * pm[i, j1]
    s = math.sqrt(s)
    for i in range(m):
        h[0, i] = pm[i, j1] / s
    j2 = -1
    best = -1.0
    for j in range(m):
        if j != j1:
            left = pm[j, j] - h[0, j] * h[0, j]
            if left > best:
                j2, best = j, left
    for i in range(m):
        h[1, i] = pm[i, j2]
    for _ in range(2):
        s = 0.0
        for i in range(m):
            s += h[0, i] * h[1, i]
        for i in range(m):
            h[1, i] -= s * h[0, i]
    s = 0.0
    for i in range(m):
        s += h[1, i] * h[1, i]
    s = math.sqrt(s)
    for i in range(m):
        h[1, i] /= s
    l0 = 0.0
    l1 = 0.0
    for i in range(m):
        l0 += h[0, i] * (tref[i] - tp[i])
        l1 += h[1, i] * (tref[i] - tp[i])
    # the 2m half-planes g·λ ≤ c of lo ≤ t_p + Hλ ≤ hi, |g| = 1 (tension._polygon_lines)
    k_n = 2 * m
    for k in range(m):
        nrm = math.sqrt(h[0, k] * h[0, k] + h[1, k] * h[1, k])
        if nrm < 1e-12:
            nrm = 1e-12
        g[0, k] = h[0, k] / nrm
        g[1, k] = h[1, k] / nrm
        c[k] = (hi - tp[k]) / nrm
        g[0, k + m] = -h[0, k] / nrm
        g[1, k + m] = -h[1, k] / nrm
        c[k + m] = (tp[k] - lo) / nrm
    # the nearest feasible candidate (the first of equals, as np.argmin)
    best = np.inf
    bx = by = 0.0
    for q in range(k_n):
        viol = g[0, q] * l0 + g[1, q] * l1 - c[q]
        x = l0 - viol * g[0, q]
        y = l1 - viol * g[1, q]
        d = (x - l0) ** 2 + (y - l1) ** 2
        if d < best and _worst_slack(g, c, k_n, x, y, _VERTEX_TOL) <= _VERTEX_TOL:
            best, bx, by = d, x, y
    for p in range(k_n):
        for q in range(p + 1, k_n):
            if q - p == m:  # a cable's two parallel bounds
                continue
            meet, x, y = _intersection(g, c, p, q)
            if not meet:
                continue
            d = (x - l0) ** 2 + (y - l1) ** 2
            if d < best and _worst_slack(g, c, k_n, x, y, _VERTEX_TOL) <= _VERTEX_TOL:
                best, bx, by = d, x, y
    found = best < np.inf
    least = np.inf
    if not found:  # no feasible point: the least violating candidate (the first of equals)
        for q in range(k_n):
            viol = g[0, q] * l0 + g[1, q] * l1 - c[q]
            x = l0 - viol * g[0, q]
            y = l1 - viol * g[1, q]
            w = _worst_slack(g, c, k_n, x, y, np.inf)
            if w < least:
                least, bx, by = w, x, y
        for p in range(k_n):
            for q in range(p + 1, k_n):
                if q - p == m:
                    continue
                meet, x, y = _intersection(g, c, p, q)
                if not meet:
                    continue
                w = _worst_slack(g, c, k_n, x, y, np.inf)
                if w < least:
                    least, bx, by = w, x, y
    for i in range(m):
        t[i] = tp[i] + h[0, i] * bx + h[1, i] * by
    if found:
        return -2
    for i in range(m):  # the cables whose bounds are tight at the least violating point
        if (g[0, i] * bx + g[1, i] * by - c[i] >= least - _VERTEX_TOL
                or g[0, i + m] * bx + g[1, i + m] * by - c[i + m] >= least - _VERTEX_TOL):
            return i
    return -1
