"""Frame layout search with a modal criterion: which corner each cable's pulley sits at (docs/twin.md).

  python3 tools/layout_search.py [--config machine.cfg] [--all] [--top 10]

A layout is a permutation in the outside check's notation: anchor i's cable runs to cube corner perm[i],
the corners numbered as itertools.product((-, +), repeat=3) over (x, y, z): 0 = (−, −, −),
7 = (+, +, +). That cable takes the pulley (point, swivel axis, x direction) machine.cfg has at that
corner; anchors, winches and lengths stay with their cable. The layout crossed in x is [0, 3, 6, 5, 1, 2,
7, 4]; crossed in y, [6, 5, 0, 3, 7, 4, 1, 2]. Every layout is scored for both platforms:

1. the printing box tension-feasible with margin (`model.workspace.analyse`, 50 mm step, as
   tests/test_config.py checks the shipped file) — a hard screen;
2. the smallest singular value of the wrench matrix over the box corners (the old criterion);
3. the lowest platform mode with the motors locked at the circle's poses (M⁻¹K of the twin);
4. the worst closed-loop mode with Table 3's gains and the rope's loss factor at the circle's four
   quarter points (`twin.closed_loop_modes`), and the loss factor the servo needs there
   (`needed_loss_factor`) against the one the twin assumes: the margin.

Without --all two candidates are scored: machine.cfg's own (identity) and the layout the outside check
proposed (crossed in y, [6, 5, 0, 3, 7, 4, 1, 2]); with --all every one of the 8! = 40 320 permutations is
screened first, cheapest first: `screen_all` checks tension feasibility at the box's corners and centre and
σ_min for all of them at once (the wrench columns of every anchor at every corner computed once, the
feasibility a 2-D polygon test in the null space; ≈ 11 min on the shared machine), then the survivors get
the exact box check (`score(modal=False)`, ≈ 0.6 s each) and the locked modes (`lowest_locked_modes`,
≈ 0.5 s each), and only the best `--modal` (by lowest locked mode) the closed-loop criterion (minutes each).
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import replace

import numpy as np

from cdpr_printer.config.loader import load_machine
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.model.workspace import analyse, tip_to_platform
from cdpr_printer.twin.body import Twin
from cdpr_printer.twin.circle import circle_path
from cdpr_printer.twin.stability import closed_loop_modes, needed_loss_factor

CHECK_CROSSED_Y = (6, 5, 0, 3, 7, 4, 1, 2)
CROSSED_X = (0, 3, 6, 5, 1, 2, 7, 4)


def corner_of(position_m) -> int:
    """The corner number (product order) of a pulley point."""
    x, y, z = (int(v > 0) for v in position_m)
    return 4 * x + 2 * y + z


def layout_of(machine) -> tuple:
    """machine.cfg's layout as a corner permutation (anchor i's cable → corner)."""
    by_anchor = sorted(machine.cables, key=lambda c: c.anchor_index)
    return tuple(corner_of(c.pulley.position_m) for c in by_anchor)


def relayout(machine, perm):
    """The machine with anchor i's cable on the pulley machine.cfg has at corner perm[i]."""
    pulley_at = {corner_of(c.pulley.position_m): c.pulley for c in machine.cables}
    cables = tuple(replace(c, pulley=pulley_at[perm[c.anchor_index]]) for c in machine.cables)
    return replace(machine, cables=cables)


def circle_poses() -> np.ndarray:
    t = np.array([0.0, 0.25, 0.5, 0.75]) * 6.28
    return circle_path(t)[0]


def score(machine, perm, platforms=("optim", "init_x"), modal: bool = True) -> dict | None:
    """The layout's figures per platform, or None if its box is not feasible for one of them."""
    out = {"perm": list(perm)}
    for name in platforms:
        m = relayout(machine.with_platform(name), perm)
        robot = CableRobot(m)
        ws = analyse(robot, step_m=0.05, extent_m=0.05)
        if not ws.box_feasible or ws.box_min_margin_n < m.tension.margin_n - 1e-9:
            return None
        vol = m.volume
        corners = np.array(list(itertools.product(*zip(vol.box_min_m, vol.box_max_m, strict=True))))
        w = robot.wrench_matrix(tip_to_platform(robot, corners, np.zeros(3)))
        sv = float(np.linalg.svd(w, compute_uv=False)[:, -1].min())
        row = {"box_margin_n": round(ws.box_min_margin_n, 2), "min_singular_value": round(sv, 4)}
        if modal:
            locked, worst, need = [], None, 0.0
            for pose in circle_poses():
                tw = Twin(m)
                tw.set_rest(pose, robot.inverse(pose[None, :]).tension_n[0])
                locked.append(float(tw.modal_frequencies()[0]))
                loop = closed_loop_modes(m, pose)
                if worst is None or loop.growth_per_s > worst.growth_per_s:
                    worst, worst_pose = loop, pose
            need = needed_loss_factor(m, worst_pose)
            row.update(lowest_mode_hz=round(min(locked), 2), worst_growth_per_s=round(worst.growth_per_s, 3),
                       worst_mode_hz=round(worst.frequency_hz, 2), needed_loss_factor_pct=round(100 * need, 2),
                       twin_loss_factor_pct=round(100 * worst.loss_factor, 2))
        out[name] = row
    return out


def corner_columns(machine, name: str, tips_m: np.ndarray):
    """For a platform: the wrench matrix column of every anchor at every corner, (P, 6, 8 anchors, 8 corners),
    at the nozzle tips `tips_m` (P, 3), with the exact pulley model (the machine with every cable on that one
    corner's pulley), and the external wrench (P, 6), which does not depend on the layout."""
    m0 = machine.with_platform(name)
    anchor = np.array([c.anchor_index for c in m0.cables])
    robot0 = CableRobot(m0)
    poses = tip_to_platform(robot0, tips_m, np.zeros(3))
    cols = np.empty((len(tips_m), 6, 8, 8))
    for corner in range(8):
        w = CableRobot(relayout(m0, (corner,) * 8)).wrench_matrix(poses)  # (P, 6, cables)
        cols[:, :, anchor, corner] = w
    return cols, robot0.external_wrench(poses), robot0


def feasible_2d(w_mat: np.ndarray, w_ext: np.ndarray, lo: float, hi: float, tol: float = 1e-9):
    """Whether tensions t in [lo, hi]⁸ with W t + w = 0 exist, for K wrench matrices (K, 6, 8) at once; and
    σ_min (K,). Eight cables, six freedoms: t = t_p + N λ over the 2-D null space, so the set is a polygon
    in λ bounded by 16 half-planes; it is non-empty iff one of the 120 pairwise intersections of their
    lines satisfies all 16 (it is bounded: N has full rank and t is boxed)."""
    u, sv, vt = np.linalg.svd(w_mat)
    rank_ok = sv[:, -1] > 1e-9
    null = np.transpose(vt[:, 6:, :], (0, 2, 1))  # (K, 8, 2)
    tp = -np.einsum("kji,kj->ki", vt[:, :6, :], np.einsum("kji,kj->ki", u, w_ext) / sv)  # pinv(W)(−w)
    # constraints g·λ ≤ h: N λ ≤ hi − t_p and −N λ ≤ t_p − lo
    g = np.concatenate([null, -null], axis=1)  # (K, 16, 2)
    h = np.concatenate([hi - tp, tp - lo], axis=1)  # (K, 16)
    i, j = np.triu_indices(16, 1)
    a, b = g[:, i], g[:, j]  # (K, 120, 2)
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    ok_det = np.abs(det) > 1e-12
    det = np.where(ok_det, det, 1.0)
    lam = np.stack([(h[:, i] * b[..., 1] - h[:, j] * a[..., 1]) / det,
                    (a[..., 0] * h[:, j] - b[..., 0] * h[:, i]) / det], axis=-1)  # (K, 120, 2)
    slack = h[:, None, :] - np.einsum("kcd,kpd->kpc", g, lam)  # (K, 120, 16)
    vertex_ok = ok_det & (slack.min(axis=-1) >= -tol * (1.0 + np.abs(h).max(axis=-1, keepdims=True)))
    return rank_ok & vertex_ok.any(axis=-1), sv[:, -1]


def screen_all(machine, platforms=("optim", "init_x"), chunk: int = 2016):
    """Every one of the 8! layouts, vectorised: tension feasibility (with the margin) at the printing box's
    eight corners and its centre and σ_min of the wrench matrix over the corners, for each platform.
    Necessary conditions of `score` (the box contains its corners), so no feasible layout is lost.
    Returns (perms (L, 8), feasible (L,), σ_min (L,) the smaller of the platforms)."""
    perms = np.array(list(itertools.permutations(range(8))))
    vol = machine.volume
    corners = np.array(list(itertools.product(*zip(vol.box_min_m, vol.box_max_m, strict=True))))
    tips = np.vstack([corners, 0.5 * (np.asarray(vol.box_min_m) + np.asarray(vol.box_max_m))])
    feasible = np.ones(len(perms), dtype=bool)
    sigma = np.full(len(perms), np.inf)
    for name in platforms:
        cols, w_ext, robot = corner_columns(machine, name, tips)
        margin = robot.machine.tension.margin_n
        lo, hi = float(robot.t_min_n) + margin, float(robot.t_max_n) - margin
        for k0 in range(0, len(perms), chunk):
            pk = perms[k0:k0 + chunk]
            w = cols[:, :, np.arange(8)[None, :], pk]  # (P, 6, K, 8)
            w = np.transpose(w, (2, 0, 1, 3)).reshape(-1, 6, 8)  # (K·P, 6, 8)
            ok, sv = feasible_2d(w, np.tile(w_ext, (len(pk), 1)), lo, hi)
            ok, sv = ok.reshape(len(pk), -1), sv.reshape(len(pk), -1)
            feasible[k0:k0 + chunk] &= ok.all(axis=1)
            sigma[k0:k0 + chunk] = np.minimum(sigma[k0:k0 + chunk], sv[:, :len(corners)].min(axis=1))
    return perms, feasible, sigma


def lowest_locked_modes(machine, perm, platforms=("optim", "init_x")) -> dict:
    """The lowest platform mode with the motors locked (Hz, 0: statically unstable) over the circle's poses,
    per platform: the cheap modal criterion (milliseconds per pose)."""
    out = {}
    for name in platforms:
        m = relayout(machine.with_platform(name), perm)
        robot = CableRobot(m)
        locked = []
        for pose in circle_poses():
            tw = Twin(m)
            tw.set_rest(pose, robot.inverse(pose[None, :]).tension_n[0])
            locked.append(float(tw.modal_frequencies()[0]))
        out[name] = min(locked)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="machine.cfg")
    ap.add_argument("--all", action="store_true", help="screen all 8! permutations (slow)")
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--modal", type=int, default=3, help="with --all: how many of the feasible layouts (highest "
                    "locked mode first) get the closed-loop criterion (minutes each)")
    args = ap.parse_args()
    machine = load_machine(args.config)
    if args.all:
        perms, ok, sigma = screen_all(machine)
        order = np.flatnonzero(ok)[np.argsort(-sigma[ok])]
        print(f"{ok.sum()} of 40320 layouts pass the vectorised screen (box corners and centre)")
        exact = [tuple(int(v) for v in perms[k]) for k in order]
        exact = [p for p in exact if score(machine, p, modal=False)]
        print(f"{len(exact)} feasible over the whole box (model.workspace.analyse); lowest locked mode (Hz), σ_min:")
        locked = {p: lowest_locked_modes(machine, p) for p in exact}
        exact.sort(key=lambda p: -min(locked[p].values()))
        for p in exact:
            print(f"  {list(p)}  optim {locked[p]['optim']:5.2f}  init_x {locked[p]['init_x']:5.2f}  "
                  f"σ_min {float(sigma[np.flatnonzero((perms == p).all(1))[0]]):.4f}")
        shipped = layout_of(machine)
        print(f"machine.cfg's layout {list(shipped)} is "
              f"{'feasible, rank ' + str(exact.index(shipped) + 1) if shipped in exact else 'NOT feasible'}")
        cands = exact[: args.modal]
    else:
        cands = list(dict.fromkeys([layout_of(machine), CROSSED_X, CHECK_CROSSED_Y]))
    rows = [r for r in (score(machine, p) for p in cands) if r]
    rows.sort(key=lambda r: -min(r["optim"]["lowest_mode_hz"], r["init_x"]["lowest_mode_hz"]))
    for r in rows[: args.top]:
        print(r["perm"])
        for name in ("optim", "init_x"):
            d = r[name]
            print(f"  {name:7} box margin {d['box_margin_n']:6.2f} N, σ_min {d['min_singular_value']:.4f}, lowest "
                  f"mode {d['lowest_mode_hz']:5.2f} Hz, worst closed-loop {d['worst_growth_per_s']:+.3f} /s at "
                  f"{d['worst_mode_hz']:.2f} Hz, needs η {d['needed_loss_factor_pct']:.2f} % "
                  f"(twin {d['twin_loss_factor_pct']:.2f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
