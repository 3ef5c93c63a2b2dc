"""The compiled inverse chain (`kernel.py`) bound to one `CableRobot`: its constants packed once, its calls.

`CompiledChain(robot)` packs the machine's per-cable constants into the five arrays `kernel.inverse_chain`
takes (numba checks and unboxes every argument on every call, about 0.1 µs an array). Then:
  run(poses (N, 6), tensions (N, 8) | None, w_ext (N, 6) | None, elastic, lo, hi, t_ref, given, want_geo) -> dict
      of the kernel's outputs: (N, 8) fields, margin, amount, status, kind, cable (N,), u and r (N, 8, 3).
  chain(poses, w_ext, elastic, margin_n, want_geo) -> dict: the exact tension distribution (bounds shrunk by
      margin_n) and the whole chain, every pose classified (kind, cable, amount), as CableRobot._classify does.
  given(poses, tensions (N, 8), elastic) -> dict: the chain at given tensions, classified against the bounds.
The rare pose whose W Wᵀ is not safely positive definite (kernel status 2) goes to `tension.exact`'s QR and
projection, then through the kernel again with those tensions. A large call's output arrays serve the next
call of the same size once nothing holds them (`_outputs`). The constants are the robot's at construction:
whoever changes its geometry, cut lengths or capacities builds a new CompiledChain (t_ref, the tension bounds
and the torque limit are read on every call).
"""

from __future__ import annotations

import sys
import threading

import numpy as np

from cdpr_printer.config.machine import GRAVITY_M_S2
from cdpr_printer.model import kernel
from cdpr_printer.model import tension as tension_mod
from cdpr_printer.model.winch import winch_span
from cdpr_printer.units import MM

# smaller calls' arrays come from malloc's free lists without page faults
_RECYCLE_MIN_POSES = 2048
_FIELDS = ("l_robot", "l_winch", "length", "free", "tension", "theta", "radius", "layer", "torque", "wound")


def pack_constants(robot) -> tuple:
    """The per-cable constants of the compiled chain as kernel.inverse_chain's (cab, cabi, prof, span_tab, scal).

    cab (24, 8) float: anchors a_i (rows 0–2), pulley points P_i (3–5), pulley rotations row-major (6–14),
    r_p, l_const, cut length, winch pulley r_p, |E − M|, ψ, span at the clamp radius, θ_end, capacity (15–23);
    cabi (3, 8) int: breakpoints per profile, winch configuration, layered; prof (4, 8, K): per cable the
    breakpoints θ, r_e, wound length and each piece's slope dr_e/dθ (padded to one length K); span_tab (8, K):
    the winch span at each breakpoint radius; scal (6,): ES (N), weight (N), cog (m, 3), the mm (m)."""
    n = robot.n
    profiles = robot.profiles
    k_max = max(len(p.theta) for p in profiles)
    prof = np.zeros((4, n, k_max))
    for i, pr in enumerate(profiles):
        for row, a in zip(prof, (pr.theta, pr.radius, pr.wound), strict=False):
            row[i, :len(a)] = a
            row[i, len(a):] = a[-1]
        # each piece's slope, by the expression np.interp and RadiusProfile use (the same values)
        prof[3, i, :len(pr.theta) - 1] = (pr.radius[1:] - pr.radius[:-1]) / (pr.theta[1:] - pr.theta[:-1])
    mx = robot.disk_centre[:, 0] - robot.winch_r_p
    winches = list(zip(robot.winch_r_p, robot.disk_centre, robot.configuration, strict=True))
    span0 = [winch_span(p.radius[0], rp, e[0], e[1], cfg)[0] for p, (rp, e, cfg) in zip(profiles, winches, strict=True)]
    span_tab = [winch_span(row, rp, e[0], e[1], cfg)[0] for row, (rp, e, cfg) in zip(prof[1], winches, strict=True)]
    cables = robot.machine.cables
    cab = np.vstack([
        np.asarray(robot.anchors, dtype=float).T, robot.pulley_points_m.T,
        np.asarray(robot.rot, dtype=float).reshape(n, 9).T, robot.r_p[:, 0], robot.const_length_m,
        robot.cut_length_m, robot.winch_r_p, np.hypot(mx, robot.disk_centre[:, 1]),
        np.arctan2(robot.disk_centre[:, 1], mx), span0, [c.winch.theta_end_rad for c in cables], robot.capacity_m,
    ]).astype(float)
    cabi = np.array([[len(p.theta) for p in profiles], robot.configuration,
                     [c.winch.kind == "layered" for c in cables]], dtype=np.int64)
    plat = robot.machine.platform
    scal = np.array([robot.es_n, plat.mass_kg * GRAVITY_M_S2, *plat.cog_m, MM], dtype=float)
    c = np.ascontiguousarray
    return c(cab), c(cabi), c(prof), c(np.array(span_tab, dtype=float)), scal


class CompiledChain:
    """The compiled chain for one robot; see the module text."""

    def __init__(self, robot):
        self.robot = robot
        self.consts = pack_constants(robot)
        self._no_tensions = np.empty((0, robot.n))
        self._no_wrench = np.empty((0, 6))
        self._no_geo = np.empty((0, robot.n, 3))
        self._spare = None  # ((n, want_geo), the output arrays of the last large call)
        self._spare_lock = threading.Lock()
        self._tref = None  # (t_ref, as (8,)) of the last call with one t_ref for all cables

    def run(self, p, tensions, w_ext, elastic, lo, hi, t_ref, given=0, want_geo=False) -> dict:
        """kernel.inverse_chain over (N, 6) poses p (given: 0 the exact distribution, 1 tensions classified
        against [lo, hi], 2 tensions not classified); see the module text for what comes back."""
        n = p.shape[0]
        arrays = self._outputs(n, want_geo)
        out = dict(zip(_FIELDS, arrays, strict=False))
        pose_f, pose_i = arrays[len(_FIELDS):len(_FIELDS) + 2]
        out["margin"], out["amount"] = pose_f
        out["status"], out["kind"], out["cable"] = pose_i
        out["u"], out["r"] = arrays[-2:] if want_geo else (self._no_geo, self._no_geo)
        tens = self._no_tensions if tensions is None else np.ascontiguousarray(tensions, dtype=float)
        wext = self._no_wrench if w_ext is None else np.ascontiguousarray(w_ext, dtype=float)
        tref = self._per_cable(t_ref)
        cab, cabi, prof, span_tab, scal = self.consts
        out["unsolved"] = kernel.inverse_chain(
            np.ascontiguousarray(p, dtype=float), tens, wext, given, w_ext is not None, bool(elastic),
            float(lo), float(hi), float(self.robot.torque_max_nm), tref, cab, cabi, prof, span_tab, scal,
            out["l_robot"], out["l_winch"], out["length"], out["free"], out["tension"], out["theta"],
            out["radius"], out["layer"], out["torque"], out["wound"], pose_f, pose_i, out["u"], out["r"])
        return out

    def _per_cable(self, t_ref) -> np.ndarray:
        """t_ref (N, one or (8,) per cable) as the kernel's (8,) array; a scalar's array made once per value."""
        if np.ndim(t_ref) == 0:
            last = self._tref
            if last is None or last[0] != t_ref:
                last = self._tref = (t_ref, np.full(self.robot.n, float(t_ref)))
            return last[1]
        return np.ascontiguousarray(np.broadcast_to(np.asarray(t_ref, dtype=float), (self.robot.n,)))

    def _outputs(self, n, want_geo) -> tuple:
        """The kernel's output arrays for n poses: those of the last large call again where nobody holds any of
        them (nor a view of one: a view holds its base), else new ones. New memory costs the kernel's page
        faults, about 13 % of a 100 000-pose call (the freed arrays go back to the system between calls)."""
        key = (n, want_geo)
        with self._spare_lock:  # taken by one thread only: two calls never fill the same arrays
            spare, self._spare = self._spare, None
        if spare is not None and spare[0] == key and max(_ref_counts(spare[1])) == _HELD_ONLY_HERE:
            arrays = spare[1]
        else:
            m = self.robot.n
            arrays = tuple(np.empty((n, m), dtype=np.int64 if k == "layer" else float) for k in _FIELDS) + (
                np.empty((2, n)), np.empty((3, n), dtype=np.int64))
            if want_geo:
                arrays += (np.empty((n, m, 3)), np.empty((n, m, 3)))
        if n >= _RECYCLE_MIN_POSES:
            with self._spare_lock:
                self._spare = (key, arrays)
        return arrays

    def chain(self, p, w_ext, elastic, margin_n, want_geo=False) -> dict:
        """The exact tension distribution within [t_min + margin_n, t_max − margin_n] and the chain."""
        r = self.robot
        lo, hi = r.t_min_n + margin_n, r.t_max_n - margin_n
        t_ref = r.t_ref_n
        t_ref = min(max(t_ref, lo), hi) if np.ndim(t_ref) == 0 else np.clip(t_ref, lo, hi)
        out = self.run(p, None, w_ext, elastic, lo, hi, t_ref, 0, want_geo)
        if out["unsolved"]:
            bad = np.flatnonzero(out["status"])
            self._solve_by_qr(out, p[bad], bad, w_ext, elastic, lo, hi, t_ref, want_geo)
        return out

    def given(self, p, tensions, elastic) -> dict:
        """The chain at given tensions (N, 8), classified against [t_min, t_max] as inverse_numpy does."""
        r = self.robot
        t = np.broadcast_to(np.asarray(tensions, dtype=float), (len(p), r.n))
        return self.run(p, t, None, elastic, r.t_min_n, r.t_max_n, r.t_ref_n, 1)

    def _solve_by_qr(self, out, pb, bad, w_ext, elastic, lo, hi, t_ref, want_geo) -> None:
        """The poses `bad` whose W Wᵀ the kernel could not factor: tension.exact, then the kernel at those
        tensions; their tension verdict is exact's (tension.mark_tension_failures), their winch limits the kernel's."""
        r = self.robot
        g, (rx, ry, rz) = r.geometry(pb)
        w = tension_mod.wrench_matrix(g.ux, g.uy, g.uz, rx, ry, rz)
        wb = w_ext[bad] if w_ext is not None else r.external_wrench(pb)
        tr = tension_mod.exact(w, wb, lo, hi, t_ref)
        again = self.run(pb, tr.tension_n, None, elastic, lo, hi, t_ref, 2, want_geo)
        for k, v in again.items():
            if isinstance(v, np.ndarray) and v.shape[0] and k != "margin":
                out[k][bad] = v
        out["margin"][bad] = tr.margin_n
        kind, cable, amount = again["kind"], again["cable"], again["amount"]
        tension_mod.mark_tension_failures(kind, cable, amount, tr.feasible, tr.limiting, tr.margin_n)
        out["kind"][bad], out["cable"][bad], out["amount"][bad] = kind, cable, amount


def _ref_counts(arrays: tuple) -> list:
    return [sys.getrefcount(a) for a in arrays]


# what _ref_counts reports for an array that only its tuple holds (measured: interpreters count differently)
_HELD_ONLY_HERE = max(_ref_counts((np.empty(1),)))
