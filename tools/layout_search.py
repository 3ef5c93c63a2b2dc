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
screened by feasibility first (slow: tens of minutes on one core), then the feasible ones are scored.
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="machine.cfg")
    ap.add_argument("--all", action="store_true", help="screen all 8! permutations (slow)")
    ap.add_argument("--top", type=int, default=10)
    args = ap.parse_args()
    machine = load_machine(args.config)
    if args.all:
        feasible = [p for p in itertools.permutations(range(8)) if score(machine, p, modal=False)]
        print(f"{len(feasible)} feasible layouts of 40320")
        cands = feasible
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
