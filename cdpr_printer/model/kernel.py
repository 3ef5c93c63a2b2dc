"""The inverse chain of `robot.py` as one compiled loop over poses (numba): the fast path of `CableRobot.inverse`.

The same equations as the numpy path (`CableRobot.inverse_numpy`, kept as the reference the tests compare
against), fused per pose so that nothing but the results touches memory: anchors B_i (eq. 1), the frame
pulleys (eqs. 2–11), the wrench matrix (eq. 24), the exact tension distribution while its unconstrained
optimum is feasible, the elastic factor (eq. 22) and the winding inverse (eqs. 12–19) by the same fixed point.

The exact distribution's unconstrained optimum is the tension vector nearest to t_ref that balances the
wrench, t = t_ref − Wᵀ(W Wᵀ)⁻¹(W t_ref + w_ext): the same vector as t_p + H Hᵀ(t_ref − t_p) of
`tension.exact` (both are the orthogonal projection of t_ref onto the affine set W t = −w_ext), found by a
6 × 6 Cholesky solve instead of a QR. A pose whose optimum leaves the bounds (or whose W Wᵀ is not safely
positive definite) is marked, and `robot.py` gives it to the numpy projection onto the polygon, then calls
this kernel again with those tensions given.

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
    global inverse_chain, _seg, _radius_at, _angle_for_wound, _winch_span
    import numba

    inline = numba.njit(inline="always", error_model="numpy")
    _seg = inline(_seg)
    _radius_at = inline(_radius_at)
    _angle_for_wound = inline(_angle_for_wound)
    _winch_span = inline(_winch_span)
    inverse_chain = numba.njit(cache=True, nogil=True, error_model="numpy")(_inverse_chain)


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


def _inverse_chain(poses, tens_in, w_ext_in, given, has_wext, elastic,
                   anchors, pp, rot, rpl, const_len, cut_len,
                   prof, prof_n, wrp, wd, wpsi, wcfg, span0, span_tab, layered, theta_end,
                   es, weight_n, cog, lo, hi, tref, capacity, torque_max,
                   l_robot_o, l_winch_o, length_o, free_o, tension_o, theta_o, radius_o, layer_o,
                   torque_o, wound_o, status_o, margin_o, u_o, r_o, limit_o, limit_cable_o, limit_excess_o):
    """The whole inverse chain for N poses; see the module text. status_o: 0 done, 1 the distribution's
    optimum is out of bounds or W Wᵀ is ill-conditioned (tensions left to the caller; winches not solved).
    limit_o: the first winch or motor limit the pose breaks, as CableRobot._classify orders them (0 none,
    2 unwound, 3 capacity, 4 torque), limit_cable_o the worst cable (the first of equals, as np.argmax) and
    limit_excess_o its excess (m of cable past the clamp or the capacity, N·m over the motor; 0 for none)."""
    n_pose = poses.shape[0]
    m = anchors.shape[0]
    want_geo = u_o.shape[0] > 0
    wmat = np.empty((6, m))
    lr = np.empty(m)
    cb_a = np.empty(m)  # cos β, sin β of each cable's frame pulley wrap
    sb_a = np.empty(m)
    t = np.empty(m)
    mm = np.empty((6, 6))
    b = np.empty(6)
    hint_w = np.zeros(m, dtype=np.int64)  # the pieces of r_e(θ) each cable was on at the last pose
    hint_t = np.zeros(m, dtype=np.int64)
    for n in range(n_pose):
        a_ang, b_ang, c_ang = poses[n, 3], poses[n, 4], poses[n, 5]
        ca, sa = math.cos(a_ang), math.sin(a_ang)
        cb, sb = math.cos(b_ang), math.sin(b_ang)
        cc, sc = math.cos(c_ang), math.sin(c_ang)
        r00, r01, r02 = cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa
        r10, r11, r12 = sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa
        r20, r21, r22 = -sb, cb * sa, cb * ca
        for i in range(m):
            ax, ay, az = anchors[i, 0], anchors[i, 1], anchors[i, 2]
            rx = r00 * ax + r01 * ay + r02 * az
            ry = r10 * ax + r11 * ay + r12 * az
            rz = r20 * ax + r21 * ay + r22 * az
            dx = rx + poses[n, 0] - pp[i, 0]
            dy = ry + poses[n, 1] - pp[i, 1]
            dz = rz + poses[n, 2] - pp[i, 2]
            x = rot[i, 0, 0] * dx + rot[i, 0, 1] * dy + rot[i, 0, 2] * dz
            y = rot[i, 1, 0] * dx + rot[i, 1, 1] * dy + rot[i, 1, 2] * dz
            z = rot[i, 2, 0] * dx + rot[i, 2, 1] * dy + rot[i, 2, 2] * dz
            rho = math.sqrt(x * x + y * y)
            if rho > 0.0:
                calp, salp = x / rho, y / rho
            else:  # arctan2(0, 0) = 0
                calp, salp = 1.0, 0.0
            rp = rpl[i]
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
            ux = rot[i, 0, 0] * uxp + rot[i, 1, 0] * uyp + rot[i, 2, 0] * uzp
            uy = rot[i, 0, 1] * uxp + rot[i, 1, 1] * uyp + rot[i, 2, 1] * uzp
            uz = rot[i, 0, 2] * uxp + rot[i, 1, 2] * uyp + rot[i, 2, 2] * uzp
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
            lr[i] = rpl[i] * beta + lr[i]
            l_robot_o[n, i] = lr[i]
        status = 0
        if given:
            for i in range(m):
                t[i] = tens_in[n, i]
        else:
            # b = W t_ref + w_ext; M = W Wᵀ
            if has_wext:
                for k in range(6):
                    b[k] = w_ext_in[n, k]
            else:  # gravity about the platform origin: F = (0, 0, −m g), M = (R cog) × F
                cgx = r00 * cog[0] + r01 * cog[1] + r02 * cog[2]
                cgy = r10 * cog[0] + r11 * cog[1] + r12 * cog[2]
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
                    status = 1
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
                for i in range(m):
                    s = tref[i]
                    for k in range(6):
                        s -= wmat[k, i] * b[k]
                    t[i] = s
                    if s < lo - _FEAS_TOL_N or s > hi + _FEAS_TOL_N:
                        status = 1
        status_o[n] = status
        if status:
            continue
        marg = np.inf
        for i in range(m):
            marg = min(marg, t[i] - lo, hi - t[i])
        margin_o[n] = marg
        for i in range(m):
            ti = t[i]
            tension_o[n, i] = ti
            sc_e = es / (ti + es) if elastic else 1.0
            outer = const_len[i] + lr[i]
            target = cut_len[i] - outer * sc_e
            k_n = prof_n[i]
            # no array is bound to a new name inside the pose loop: each such binding costs numba an atomic
            # reference count pair (NRT_incref/decref), which took a third of this loop's time
            rp, d, psi, cfg = wrp[i], wd[i], wpsi[i], wcfg[i]
            # the span is remembered with its radius: on a flat piece of r_e(θ) it is not computed again
            r_last = prof[1, i, 0]
            lw = span0[i]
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
            if layered[i]:
                layer_o[n, i] = max(int(math.floor((th - theta_end[i]) / (2.0 * math.pi))) + 1, 0)
            else:
                layer_o[n, i] = 0
        # the limits in _classify's order: −wound > 0, wound − capacity > 0, torque − torque_max > 0
        kind = 0
        worst = -1
        excess = 0.0
        for code in range(2, 5):
            for i in range(m):
                if code == 2:
                    e = -wound_o[n, i]
                elif code == 3:
                    e = wound_o[n, i] - capacity[i]
                else:
                    e = torque_o[n, i] - torque_max
                if worst < 0 or e > excess:
                    worst, excess = i, e
            if excess > 0.0:
                kind = code
                break
            worst = -1
        limit_o[n] = kind
        limit_cable_o[n] = worst
        limit_excess_o[n] = excess if kind else 0.0


