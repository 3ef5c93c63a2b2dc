"""Regenerate the pulley and preload examples of docs/calibration.md from the shipped machine.cfg.

    python3 tools/examples/make_examples.py [--config machine.cfg]

Synthetic, seeded (the worked example's figures follow from them): the tracker frame is the one that
frame_tracker.csv / frame_nominal.csv define (fitted here, so the files stay consistent); each pulley's
true point is machine.cfg's moved by 1–3 mm and its swivel axis tilted by ≤ 1°; the adapter ball draws 12
points over 275° of a 25 mm circle, each with the tracker's 21 µm noise. The preload file: Init X at the
platform-pose example's pose, with Table 5's level-1 tensions, the motor angles and torques t · r_e of the
model there. The frame, winch-axis, winding and platform-pose files do not depend on the frame layout and
are kept as they are.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cdpr_printer.calibration import tables
from cdpr_printer.calibration.fitting import fit_rigid
from cdpr_printer.config.loader import load_machine
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.twin.circle import TABLE_5_PRELOAD_N

HERE = Path(__file__).resolve().parent
TRACKER_NOISE_MM = 0.021
POSE = np.array([0.4e-3, -0.7e-3, -100.2e-3, *np.radians([0.12, -0.08, 0.25])])  # platform_init_x_tracker.csv


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="machine.cfg")
    args = ap.parse_args()
    m = load_machine(args.config)
    rng = np.random.default_rng(17)
    nominal = tables.read_points(HERE / "frame_nominal.csv", require_names=True, what="nominal")
    tracker = tables.read_points(HERE / "frame_tracker.csv", require_names=True, what="tracker")
    names, robot_pts, tracker_pts = tables.match_points(nominal, tracker)
    to_tracker = fit_rigid(robot_pts, tracker_pts).transform  # robot → tracker
    rows = ["# Figure 17: tracker ball on the pulley adapter, pulley turned by hand; tracker frame",
            "cable,x_mm,y_mm,z_mm"]
    truths = []
    for i, c in enumerate(m.cables):
        rot = c.pulley.rotation
        d = rng.normal(size=3)
        p = c.pulley.position_m * 1e3 + rng.uniform(1.0, 3.0) * d / np.linalg.norm(d)
        tilt = np.radians(rng.uniform(0.0, 1.0))
        axis = np.cos(tilt) * rot[2] + np.sin(tilt) * rot[0]
        e1 = rot[1] - np.dot(rot[1], axis) * axis
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        ang = np.radians(np.linspace(0.0, 275.0, 12))
        pts = p + 25.0 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
        pts = to_tracker.apply(pts * 1e-3) * 1e3 + rng.normal(0.0, TRACKER_NOISE_MM, pts.shape)
        rows += [f"{i + 1},{x:.4f},{y:.4f},{z:.4f}" for x, y, z in pts]
        truths.append(p)
    (HERE / "pulley_tracker.csv").write_text("\n".join(rows) + "\n")
    mx = m.with_platform("init_x")
    t = np.array(TABLE_5_PRELOAD_N["init_x"][1])
    inv = CableRobot(mx).inverse(POSE[None, :], elastic=True, tensions_n=t[None, :])
    rows = ["# motor angle and torque of each winch at rest (tensions of Table 5, Init X level 1)",
            "cable,angle_deg,torque_nm"]
    rows += [f"{c.name},{np.degrees(a):.3f},{tq:.4f}"
             for c, a, tq in zip(mx.cables, inv.motor_angle_rad[0], t * inv.radius_m[0], strict=True)]
    (HERE / "preload_init_x_level1.csv").write_text("\n".join(rows) + "\n")
    for i, p in enumerate(truths):
        print(f"pulley {i + 1} true point [{', '.join(f'{v:.3f}' for v in p)}] mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
