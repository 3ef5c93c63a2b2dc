"""Subcommands on the machine model: `config`, `ik`, `fk`, `workspace` (mm and degrees at this edge)."""

from __future__ import annotations

import csv
import json
import sys

import numpy as np

from cdpr_printer.config.export import machine_to_dict
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import CdprError, ConfigError
from cdpr_printer.model.robot import CableRobot, format_pose
from cdpr_printer.model.workspace import analyse
from cdpr_printer.units import GPA, MM, UM

FK_TOLERANCE_MM = 0.1  # the pose from the encoders at start-up (host/homing.py) refuses a larger residual


def add_parsers(sub) -> None:
    p = sub.add_parser("config", help="print the resolved machine model (SI units)")
    p.add_argument("--json", action="store_true", help="machine-readable output (a contract for other tools)")
    p.set_defaults(func=run_config)

    p = sub.add_parser("ik", help="inverse model: cable lengths, tensions and motor angles for poses")
    p.add_argument("pose", nargs="*", type=float, metavar="X Y Z [A B C]",
                   help="platform pose: position in mm, orientation in degrees")
    p.add_argument("--poses", metavar="FILE.csv", help="CSV with columns x,y,z,a,b,c (mm, degrees)")
    p.add_argument("--rigid", action="store_true", help="ignore cable elasticity (free length = length)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_ik)

    p = sub.add_parser("fk", help="forward model: platform pose from the 8 motor angles")
    p.add_argument("angles", nargs=8, type=float, metavar="θ", help="motor angles in degrees, cables 1..8")
    p.add_argument("--guess", nargs=6, type=float, metavar="V", help="start pose, mm and degrees")
    p.add_argument("--rigid", action="store_true")
    p.add_argument("--tolerance", type=float, default=FK_TOLERANCE_MM, metavar="MM",
                   help=f"largest rms cable residual of an answer, mm (default {FK_TOLERANCE_MM:g}, as homing's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_fk)

    p = sub.add_parser("workspace", help="tension-feasible workspace and the largest feasible printing box")
    p.add_argument("--step", type=float, default=25.0, metavar="MM", help="grid step in mm (default 25)")
    p.add_argument("--extent", type=float, default=450.0, metavar="MM",
                   help="half-size of the cube analysed, mm (default 450)")
    p.add_argument("--orientation", nargs=3, type=float, default=(0, 0, 0), metavar=("A", "B", "C"),
                   help="platform orientation in degrees (default 0 0 0)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_workspace)


def robot_from_args(args) -> CableRobot:
    return CableRobot(load_machine(args.config, getattr(args, "platform", None)))


def _v(a, digits: int | None = None) -> list:
    a = np.asarray(a, dtype=float)
    return (np.round(a, digits) if digits is not None else a).tolist()


def run_config(args) -> int:
    m = load_machine(args.config, getattr(args, "platform", None))
    data = machine_to_dict(m)
    choice = getattr(args, "config_choice", None)
    used = choice.describe() if choice is not None else m.source
    if args.json:
        print(f"configuration: {used}", file=sys.stderr)  # stdout stays the JSON contract
        json.dump(data, sys.stdout, indent=1)
        print()
        return 0
    p = m.platform
    print(f"configuration: {used}")
    print(f"machine: {m.source}   platform: {p.name} ({p.mass_kg:.4f} kg, weight {p.weight_n:.2f} N)")
    print(f"cable: E = {m.material.youngs_modulus_pa / GPA:.2f} GPa, Ø {m.material.diameter_m / MM:.2f} mm, "
          f"ES = {m.material.axial_stiffness_n:.0f} N; tensions [{m.tension.min_n}, {m.tension.max_n}] N, "
          f"margin {m.tension.margin_n} N, method {m.tension.method}")
    print(f"{'cable':8} {'anchor mm':>24} {'pulley P mm':>24} {'r_p mm':>7} {'winch':>8} {'cfg':>3} "
          f"{'θs°':>7} {'θe°':>7} {'capacity mm':>11}")
    for c in m.cables:
        a = p.anchors_m[c.anchor_index] / MM
        pp = c.pulley.position_m / MM
        w = c.winch
        print(f"{c.name:8} {a[0]:8.1f}{a[1]:8.1f}{a[2]:8.1f} {pp[0]:8.1f}{pp[1]:8.1f}{pp[2]:8.1f} "
              f"{c.pulley.radius_m / MM:7.2f} {w.kind:>8} {w.configuration:3d} {np.degrees(w.theta_start_rad):7.2f} "
              f"{np.degrees(w.theta_end_rad):7.2f} {w.capacity_m / MM:11.0f}")
    return 0


def _read_poses_csv(path: str) -> np.ndarray:
    rows = []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            need = ["x", "y", "z", "a", "b", "c"]
            header = [h.strip().lower() for h in (reader.fieldnames or [])]
            missing = [k for k in need if k not in header]
            if missing:
                raise ConfigError(f"{path}:1: missing column(s) {', '.join(missing)} (need x,y,z,a,b,c in mm, deg)")
            reader.fieldnames = header
            for row in reader:
                try:
                    rows.append([float(row[k]) for k in need])
                except (TypeError, ValueError):
                    raise ConfigError(f"{path}:{reader.line_num}: expected numbers in x,y,z,a,b,c, "
                                      f"got {[row.get(k) for k in need]}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    return _poses_si(np.array(rows).reshape(-1, 6))


def _poses_si(poses_mm_deg: np.ndarray) -> np.ndarray:
    p = np.array(poses_mm_deg, dtype=float)
    p[:, :3] *= MM
    p[:, 3:] = np.radians(p[:, 3:])
    return p


def run_ik(args) -> int:
    robot = robot_from_args(args)
    if args.poses:
        poses = _read_poses_csv(args.poses)
    else:
        if len(args.pose) not in (3, 6):
            raise ConfigError(f"ik: expected X Y Z [A B C] (3 or 6 numbers), got {len(args.pose)}")
        poses = _poses_si(np.array(list(args.pose) + [0.0] * (6 - len(args.pose)))[None, :])
    r = robot.inverse(poses, elastic=not args.rigid)
    out = []
    for k in range(len(poses)):
        out.append({
            "pose": {"x_mm": poses[k, 0] / MM, "y_mm": poses[k, 1] / MM, "z_mm": poses[k, 2] / MM,
                     "a_deg": np.degrees(poses[k, 3]), "b_deg": np.degrees(poses[k, 4]),
                     "c_deg": np.degrees(poses[k, 5])},
            "feasible": bool(r.feasible[k]), "reason": r.reason[k], "tension_margin_n": float(r.margin_n[k]),
            "cables": [{"name": c.name, "l_robot_m": float(r.l_robot_m[k, i]), "l_winch_m": float(r.l_winch_m[k, i]),
                        "length_m": float(r.length_m[k, i]), "free_length_m": float(r.free_length_m[k, i]),
                        "tension_n": float(r.tension_n[k, i]), "motor_angle_rad": float(r.motor_angle_rad[k, i]),
                        "radius_m": float(r.radius_m[k, i]), "layer": int(r.layer[k, i]),
                        "torque_nm": float(r.torque_nm[k, i])}
                       for i, c in enumerate(robot.machine.cables)],
        })
    if args.json:
        json.dump(out if args.poses else out[0], sys.stdout, indent=1)
        print()
        return 0 if all(o["feasible"] for o in out) else 1
    for k, o in enumerate(out):
        state = "feasible" if o["feasible"] else f"NOT feasible: {o['reason']}"
        print(f"pose {format_pose(poses[k])}: {state}, tension margin {o['tension_margin_n']:.2f} N")
        print(f"  {'cable':8} {'l_robot mm':>11} {'l_winch mm':>11} {'length mm':>11} {'free mm':>11} "
              f"{'tension N':>10} {'motor °':>10} {'layer':>5}")
        for c in o["cables"]:
            print(f"  {c['name']:8} {c['l_robot_m'] / MM:11.3f} {c['l_winch_m'] / MM:11.3f} {c['length_m'] / MM:11.3f} "
                  f"{c['free_length_m'] / MM:11.3f} {c['tension_n']:10.2f} {np.degrees(c['motor_angle_rad']):10.3f} "
                  f"{c['layer']:5d}")
    return 0 if all(o["feasible"] for o in out) else 1


def run_fk(args) -> int:
    robot = robot_from_args(args)
    guess = _poses_si(np.array(args.guess)[None, :])[0] if args.guess else None
    if not args.tolerance > 0:
        raise ConfigError(f"fk: --tolerance must be positive (mm), got {args.tolerance:g}")
    pose, rms = robot.forward(np.radians(args.angles), guess=guess, elastic=not args.rigid)
    if not rms <= args.tolerance * MM:  # NaN too
        raise CdprError(f"fk: no pose matches these motor angles: the best fit leaves an rms cable residual of "
                        f"{rms / MM:.3f} mm (tolerance {args.tolerance:g} mm) at {format_pose(pose)}; check the "
                        "angles, or start nearer with --guess")
    data = {"x_mm": pose[0] / MM, "y_mm": pose[1] / MM, "z_mm": pose[2] / MM, "a_deg": np.degrees(pose[3]),
            "b_deg": np.degrees(pose[4]), "c_deg": np.degrees(pose[5]), "residual_rms_m": rms}
    if args.json:
        json.dump(data, sys.stdout, indent=1)
        print()
    else:
        print(f"pose {format_pose(pose)}  (rms cable residual {rms / UM:.3g} µm)")
    return 0


def run_workspace(args) -> int:
    robot = robot_from_args(args)
    if args.step <= 0 or args.extent <= 0:
        raise ConfigError("workspace: --step and --extent must be positive (mm)")
    rep = analyse(robot, args.step * MM, args.extent * MM, np.radians(args.orientation))
    total = rep.feasible.size
    n_ok = int(rep.feasible.sum())
    data = {
        "platform": robot.machine.platform.name, "step_mm": args.step, "extent_mm": args.extent,
        "orientation_deg": list(args.orientation), "margin_n": robot.margin_n,
        "grid_points": total, "feasible_points": n_ok, "feasible_fraction": n_ok / total,
        "reasons": dict(rep.reasons),
        "printing_box": {"min_mm": _v(rep.box_min_m / MM, 3), "max_mm": _v(rep.box_max_m / MM, 3),
                         "feasible": rep.box_feasible, "min_tension_margin_n": rep.box_min_margin_n},
        "largest_box": None if rep.largest_box_m is None else
        {"min_mm": _v(rep.largest_box_m[0] / MM, 3), "max_mm": _v(rep.largest_box_m[1] / MM, 3)},
    }
    if args.json:
        json.dump(data, sys.stdout, indent=1)
        print()
    else:
        print(f"platform {data['platform']}, nozzle grid {2 * args.extent:.0f} mm cube at {args.step:g} mm, "
              f"orientation {args.orientation} deg, tension margin {robot.margin_n} N")
        print(f"  feasible: {n_ok}/{total} = {100 * n_ok / total:.1f} %")
        for why, count in rep.reasons.most_common():
            print(f"  not feasible, {why}: {count}")
        pb = data["printing_box"]
        print(f"  printing box {pb['min_mm']} .. {pb['max_mm']} mm: "
              f"{'fully feasible' if pb['feasible'] else 'NOT fully feasible'}, "
              f"least tension margin {pb['min_tension_margin_n']:.2f} N")
        if data["largest_box"]:
            lb = data["largest_box"]
            print(f"  largest feasible box centred in x, y: {lb['min_mm']} .. {lb['max_mm']} mm")
    return 0 if rep.box_feasible else 1
