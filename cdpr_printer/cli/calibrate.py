"""`cdpr-printer calibrate …`: the §3.3 calibration tools on the command line (docs/calibration.md).

    calibrate frame MEASURED.csv NOMINAL.csv            tracker → robot transform of the fixed frame points
    calibrate pulley POINTS.csv [--cable N]             P_i and the swivel axis (Figure 17)
    calibrate winch-axis POINTS.csv [--cable N]         disk centre and axis (Figure 18)
    calibrate winding SAMPLES.csv [--cable N]           θ_start/θ_end of Table 4 from draw-wire samples
    calibrate preload TORQUES.csv --pose …              tensions and the equilibrium of Table 6
    calibrate platform-pose POINTS.csv                  the platform pose from tracker points (§4.1)
    calibrate twin --out FILE [--mismatch SEED …]       the kinematic calibration on the digital twin

Each prints a summary, or JSON with `--json` (to stdout, or to the file named); `--write-config` writes
the new values into machine.cfg (`--config`, comments and layout kept, the old file backed up).
`add_parser(subparsers)` adds the subcommand to the main CLI; `run(args)` runs it; `main(argv)` is for
the thin wrappers under tools/.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cdpr_printer import plots
from cdpr_printer.calibration import frame as cal_frame
from cdpr_printer.calibration import platform_pose as cal_pose
from cdpr_printer.calibration import preload as cal_preload
from cdpr_printer.calibration import pulley as cal_pulley
from cdpr_printer.calibration import tables
from cdpr_printer.calibration import winding as cal_winding
from cdpr_printer.calibration.kinematic import PULLEY_PLAUSIBLE_M
from cdpr_printer.config.discovery import is_shipped_default
from cdpr_printer.config.loader import load_machine
from cdpr_printer.config.writer import write_config
from cdpr_printer.errors import CalibrationError, CdprError, ConfigError
from cdpr_printer.units import DEG, MM

HELP = "Turn laser-tracker and sensor measurements into machine.cfg values (§3.3)"


def _vector(n: int, what: str):
    def conv(s: str):
        try:
            v = [float(x) for x in s.replace(" ", "").split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
        if len(v) != n or not all(np.isfinite(v)):
            raise argparse.ArgumentTypeError(f"expected {what} ({n} comma-separated numbers), got {s!r}")
        return v
    return conv


def _common(p: argparse.ArgumentParser, write: bool = False, transform: bool = False) -> None:
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="print the result as JSON (or write it to FILE)")
    if transform:
        p.add_argument("--transform", metavar="FRAME.json",
                       help="tracker → robot transform from `calibrate frame --json FILE`; without it the "
                            "points are taken as robot-frame coordinates")
    if write:
        p.add_argument("--write-config", action="store_true",
                       help="write the result into machine.cfg (backup kept as machine.cfg.bak[.N])")
    p.add_argument("--config", default=argparse.SUPPRESS, metavar="PATH",
                   help="machine configuration (default: found as for every command, docs/config.md)")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `calibrate` and its sub-subcommands to the main CLI's subparsers."""
    p = subparsers.add_parser("calibrate", help=HELP, description=HELP)
    p.add_argument("--config", default=argparse.SUPPRESS, metavar="PATH",
                   help="machine configuration (default: found as for every command, docs/config.md)")
    p.add_argument("--platform", default=None, metavar="NAME", help="platform mounted (default: machine.cfg's)")
    sub = p.add_subparsers(dest="calibrate_command", metavar="STEP", required=True)

    s = sub.add_parser("frame", help="tracker → robot frame from the six fixed frame points")
    s.add_argument("measured", help="CSV point,x_mm,y_mm,z_mm measured by the tracker")
    s.add_argument("nominal", help="CSV point,x_mm,y_mm,z_mm: the same points in the robot frame")
    _common(s)

    s = sub.add_parser("pulley", help="P_i and swivel axis from points swept by turning the pulley (Figure 17)")
    s.add_argument("points", help="CSV [cable,]x_mm,y_mm,z_mm")
    s.add_argument("--cable", help="cable number or name (when the CSV has no cable column)")
    s.add_argument("--axis-hint", type=_vector(3, "a direction x,y,z"),
                   help="sign of the axis (away from the winch side); default: machine.cfg's axis")
    s.add_argument("--axis-offset", type=float, default=0.0, metavar="MM",
                   help="mm from the circle's plane to P_i along the axis (adapter height)")
    s.add_argument("--force", action="store_true",
                   help="write even if a pulley point moves more than the plausibility limit (20 mm)")
    _common(s, write=True, transform=True)

    s = sub.add_parser("winch-axis", help="disk centre and axis from points on the disk (Figure 18)")
    s.add_argument("points", help="CSV [cable,]x_mm,y_mm,z_mm; the first point at the encoder's 0°")
    s.add_argument("--cable", help="cable number or name (when the CSV has no cable column)")
    s.add_argument("--axis-hint", type=_vector(3, "a direction x,y,z"), help="sign of the disk axis")
    _common(s, transform=True)

    s = sub.add_parser("winding", help="layer transition angles (Table 4) from draw-wire samples (§3.3.2)")
    s.add_argument("samples", help="CSV [cable,][phase,]angle_deg,length_mm")
    s.add_argument("--cable", help="cable number or name (when the CSV has no cable column)")
    s.add_argument("--fit-span", action="store_true", help="fit θ_end freely too (default: keep the span)")
    s.add_argument("--fit-radius", action="store_true", help="fit the layer-0 radius too (writes disk_radius)")
    s.add_argument("--fit-pitch", action="store_true", help="fit the layer pitch too (reported only)")
    s.add_argument("--resolution", type=float, default=cal_winding.DRAW_WIRE_RESOLUTION_M / MM, metavar="MM",
                   help="draw-wire sensor resolution (default 0.2 mm)")
    s.add_argument("--plot", metavar="DIR", help="write Figures 19 and 20 per winch as PNGs into DIR")
    _common(s, write=True)

    s = sub.add_parser("preload", help="cable tensions from motor torques, equilibrium check of Table 6")
    s.add_argument("torques", help="CSV cable,angle_deg,torque_nm")
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--pose", type=_vector(6, "a pose x,y,z (mm),a,b,c (deg)"), help="measured platform pose")
    g.add_argument("--pose-json", metavar="FILE", help="pose from `calibrate platform-pose --json FILE`")
    s.add_argument("--platform", default=argparse.SUPPRESS, help="platform mounted (default: machine.cfg's)")
    _common(s)

    s = sub.add_parser("platform-pose", help="platform pose from tracker points on it (§4.1)")
    s.add_argument("points", help="CSV point,x_mm,y_mm,z_mm; points named after anchors (2, CB2) unless "
                                  "--platform-points")
    s.add_argument("--platform-points", metavar="CSV", help="CSV point,x_mm,y_mm,z_mm in the platform frame")
    s.add_argument("--platform", default=argparse.SUPPRESS, help="platform mounted (default: machine.cfg's)")
    _common(s, write=True, transform=True)

    s = sub.add_parser("twin", help="the §3.3 steps and the kinematic calibration on the digital twin, write "
                                    "machine.cfg",
                       description="Run the §3.3 steps on the (mismatched) twin, each from its own virtual "
                                   "measurement (frame registration, pulley circles, winch axes, winding pattern, "
                                   "platform pose, preload; docs/calibration.md, 'The §3.3 procedure on the "
                                   "twin'), then survey it as a real machine would be surveyed (tracker "
                                   "poses, encoder angles, motor torques), fit anchors, pulley points, cable "
                                   "length offsets, disk radii and E·S by least squares, and write the fitted "
                                   "machine.cfg to FILE (docs/calibration.md, 'Kinematic calibration').")
    s.add_argument("--out", required=True, metavar="FILE", help="where to write the calibrated machine.cfg")
    from cdpr_printer.cli.circle import add_mismatch_args

    add_mismatch_args(s)
    s.add_argument("--tracker-noise", action="store_true", help="the tracker's 21 µm noise on every coordinate")
    s.add_argument("--kinematic-only", action="store_true",
                   help="skip the §3.3 steps (frame, pulleys, winch axes, winding, pose, preload): the kinematic "
                        "fit starts from machine.cfg")
    s.add_argument("--force", action="store_true",
                   help="write even if a pulley point moves more than the plausibility limit (20 mm)")
    s.add_argument("--json", nargs="?", const="-", metavar="FILE", help="print the report as JSON (or to FILE)")
    p.set_defaults(func=run)
    return p


# --- running -----------------------------------------------------------------------------------------

def _config_path(args) -> Path:
    return Path(getattr(args, "config", None) or "machine.cfg")


def _emit(args, data: dict, summary: list[str]) -> None:
    text = json.dumps(data, indent=2, ensure_ascii=False)
    if args.json == "-":
        print(text)
        return
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
        summary.append(f"JSON written to {args.json}")
    print("\n".join(summary))


def _check_plausible(args, moves_m: dict) -> None:
    """Refuse (without --force) a calibration that moves a pulley point further than PULLEY_PLAUSIBLE_M:
    it measured another machine, or in another frame (a missing --transform)."""
    far = {k: v for k, v in moves_m.items() if v > PULLEY_PLAUSIBLE_M}
    if far and not getattr(args, "force", False):
        worst = max(far, key=far.get)
        raise CalibrationError(f"{_config_path(args)}: the calibration moves {len(far)} pulley(s) by more than "
                               f"{PULLEY_PLAUSIBLE_M / MM:g} mm ({worst} by {far[worst] / MM:.1f} mm): check the "
                               f"frame (--transform) and the machine; --force writes it anyway")


def _write(args, updates: dict, summary: list[str], pulley_moves_m: dict | None = None) -> None:
    if not getattr(args, "write_config", False):
        return
    _check_plausible(args, pulley_moves_m or {})
    path = _config_path(args)
    if is_shipped_default(path):
        raise ConfigError(f"{path}: the machine.cfg shipped with cdpr-printer is not written to; `cdpr-printer "
                          "init` a copy to edit, then calibrate again with --write-config")
    backup, _ = write_config(path, updates)
    msg = f"{path}: wrote {', '.join(updates)} (old file kept as {backup})"
    (print(msg, file=sys.stderr) if args.json == "-" else summary.append(msg))


def _points(args, table: tables.Table) -> np.ndarray:
    pts = table.numbers["points_m"]
    if getattr(args, "transform", None):
        pts = tables.load_transform(args.transform).apply(pts)
    return pts


def _frame(args) -> int:
    measured = tables.read_points(args.measured, require_names=True, what="measured frame points")
    nominal = tables.read_points(args.nominal, require_names=True, what="nominal frame points")
    names, a, b = tables.match_points(measured, nominal)
    reg = cal_frame.register_frame(names, a, b)
    d = reg.to_json()
    lines = [f"frame registration from {len(names)} points: rms {d['rms_mm']:.4f} mm, max {d['max_mm']:.4f} mm "
             f"(tracker accuracy {d['tracker_accuracy_mm']} mm)",
             "tracker → robot: translation [{}] mm, rotation A B C [{}] deg".format(
                 ", ".join(f"{v:.4f}" for v in d["translation_mm"]), ", ".join(f"{v:.5f}" for v in d["pose"][3:]))]
    lines += [f"  {p['point']}: {p['distance_mm']:.4f} mm" for p in d["points"]]
    _emit(args, d, lines)
    return 0


def _pulley(args, winch_axis: bool = False) -> int:
    m = load_machine(_config_path(args))
    names = [c.name for c in m.cables]
    table = tables.read_points(args.points, what="winch points" if winch_axis else "pulley points")
    results, lines, updates, moves = [], [], {}, {}
    for k, t in tables.group_by_cable(table, args.cable, names).items():
        pts = _points(args, t)
        hint = args.axis_hint
        if winch_axis:
            r = cal_pulley.calibrate_winch_axis(k, pts, hint)
            lines.append(f"{names[k]} winch: centre [{', '.join(f'{v:.3f}' for v in r.centre_m / MM)}] mm, "
                         f"axis [{', '.join(f'{v:.5f}' for v in r.axis)}], radius {r.circle.radius_m / MM:.3f} mm, "
                         f"rms {r.circle.rms_m / MM:.4f} mm")
        else:
            rot = m.cables[k].pulley.rotation
            r = cal_pulley.calibrate_pulley(k, pts, hint if hint is not None else rot[2], rot[0],
                                            args.axis_offset * MM)
            updates.update(r.config_updates())
            old = m.cables[k].pulley.position_m
            moves[names[k]] = float(np.linalg.norm(r.position_m - old))
            lines.append(f"{names[k]} pulley: P [{', '.join(f'{v:.3f}' for v in r.position_m / MM)}] mm "
                         f"(moved {np.linalg.norm(r.position_m - old) / MM:.3f} mm), axis "
                         f"[{', '.join(f'{v:.5f}' for v in r.axis)}], circle radius "
                         f"{r.circle.radius_m / MM:.3f} mm over {r.circle.arc_deg:.0f}°, rms "
                         f"{r.circle.rms_m / MM:.4f} mm, centre σ "
                         f"{np.linalg.norm(r.circle.centre_sigma_m) / MM:.4f} mm")
        results.append(r.to_json())
    _write(args, updates, lines, moves)
    _emit(args, {"kind": "winch_axis" if winch_axis else "pulley", "cables": results}, lines)
    return 0


def _winding(args) -> int:
    m = load_machine(_config_path(args))
    names = [c.name for c in m.cables]
    table = tables.read_winding(args.samples)
    results, lines, updates = [], [], {}
    for k, t in tables.group_by_cable(table, args.cable, names).items():
        fit = cal_winding.fit_winding(k, m.cables[k].winch, t.numbers["angle_deg"] * DEG,
                                      t.numbers["length_mm"] * MM, t.texts.get("phase"), fit_span=args.fit_span,
                                      fit_radius=args.fit_radius, fit_pitch=args.fit_pitch,
                                      resolution_m=args.resolution * MM)
        d = fit.to_json()
        if args.plot:
            d["plots"] = [str(p) for p in plots.winding_figures(fit, args.plot)]
        updates.update(fit.config_updates())
        results.append(d)
        sig = d["sigma"].get("theta_start_deg")
        lines.append(f"{names[k]}: θ_start {d['theta_start_deg']:.2f}°"
                     + (f" ± {sig:.2f}°" if sig is not None else "")
                     + f", θ_end {d['theta_end_deg']:.2f}°, r_init {d['r_init_mm']:.4f} mm; length error rms "
                       f"{d['before']['rms_mm']:.3f} mm (eq. 33) → {d['after']['rms_mm']:.3f} mm (layers), "
                       f"resolution {d['resolution_mm']} mm")
    _write(args, updates, lines)
    _emit(args, {"kind": "winding", "cables": results}, lines)
    return 0


def _read_pose_json(path) -> list:
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        pose = [float(v) for v in d["pose"]]
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the pose: {e.strerror}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{path}: not a pose from `calibrate platform-pose` (need 'pose'): {e}") from None
    if len(pose) != 6:
        raise ConfigError(f"{path}: 'pose' must be [x, y, z, a, b, c] in mm and degrees")
    return pose


def _si_pose(pose_mm_deg) -> np.ndarray:
    p = np.asarray(pose_mm_deg, dtype=float)
    return np.concatenate([p[:3] * MM, p[3:] * DEG])


def _preload(args) -> int:
    m = load_machine(_config_path(args), getattr(args, "platform", None))
    pose = _si_pose(args.pose if args.pose is not None else _read_pose_json(args.pose_json))
    rep = cal_preload.preload_from_table(m, tables.read_preload(args.torques), pose)
    d = cal_preload.preload_json(rep)
    t6 = d["table_6"]
    head = "            " + " ".join(f"{k:>8}" for k in t6["cables"])
    row = lambda name, w: f"{name:<12}" + " ".join(f"{v:8.2f}" for v in w.values())  # noqa: E731
    lines = [f"platform {m.platform.name} at {d['pose']} (mm, deg)",
             "tensions (N): " + ", ".join(f"{c['cable']} {c['tension_n']:.2f}" for c in d["cables"])
             + f"; mean {d['mean_tension_n']:.2f}",
             head, row("cables", t6["cables"]), row("theoretical", t6["theoretical"]),
             row("discrepancy", t6["discrepancy"])]
    _emit(args, d, lines)
    return 0


def _platform_pose(args) -> int:
    m = load_machine(_config_path(args), getattr(args, "platform", None))
    measured = tables.read_points(args.points, require_names=True, what="platform points")
    if args.platform_points:
        ref = tables.read_points(args.platform_points, require_names=True, what="platform-frame points")
        names, _meas, plat = tables.match_points(measured, ref)
    else:
        names, plat = cal_pose.platform_points_from_anchors(m, measured)
    meas = measured.numbers["points_m"]
    if args.transform:
        meas = tables.load_transform(args.transform).apply(meas)
    res = cal_pose.fit_platform_pose(names, plat, meas)
    d = res.to_json()
    lines = [f"platform {m.platform.name} pose from {len(names)} points: X Y Z {d['pose'][:3]} mm, "
             f"A B C {d['pose'][3:]} deg; rms {d['rms_mm']:.4f} mm, max {d['max_mm']:.4f} mm"]
    _write(args, res.config_updates(), lines)
    _emit(args, d, lines)
    return 0


def _twin(args) -> int:
    from cdpr_printer.cli.circle import mismatch_from_args
    from cdpr_printer.config.writer import check_update, update_text
    from cdpr_printer.twin.laser_tracker import TRACKER_ACCURACY_M
    from cdpr_printer.twin.mismatch import perturb
    from cdpr_printer.twin.survey import calibrate_on_twin, parameter_errors

    path = _config_path(args)
    m = load_machine(path)
    if args.platform:
        m = m.with_platform(args.platform)
    mismatch = mismatch_from_args(args) if args.mismatch is not None else None
    truth = perturb(m, mismatch)
    noise = TRACKER_ACCURACY_M if args.tracker_noise else 0.0
    steps = None
    if args.kinematic_only:
        fit, _survey = calibrate_on_twin(m, truth, tracker_noise_m=noise, seed=(args.mismatch or 0) + 1000)
        updates = fit.config_updates()
    else:
        from cdpr_printer.twin.procedure import calibrate_chained, config_updates

        fit, steps, proc = calibrate_chained(m, truth, tracker_noise_m=noise, seed=args.mismatch or 0)
        updates = config_updates(proc, fit)
    moves = np.linalg.norm([c.pulley.position_m - c0.pulley.position_m
                            for c, c0 in zip(fit.machine.cables, m.cables, strict=True)], axis=1)
    _check_plausible(args, {c.name: float(d) for c, d in zip(m.cables, moves, strict=True)})
    old = path.read_text(encoding="utf-8")
    new = update_text(old, updates, str(path))
    check_update(old, new, updates, str(path))
    out = Path(args.out)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(new, encoding="utf-8")
        tmp.replace(out)
    except OSError as e:
        raise CalibrationError(f"{out}: cannot write the calibrated machine.cfg: {e.strerror}") from None
    errors = parameter_errors(fit, truth)
    d = {"kind": "kinematic", "platform": m.platform.name, "poses": fit.n_poses,
         "mismatch": mismatch.describe() if mismatch else None, "tracker_noise_um": noise * 1e6,
         "residual_before_rms_um": round(fit.rms_before_m * 1e6, 3), "residual_rms_um": round(fit.rms_m * 1e6, 3),
         "pulley_moves_mm": [round(float(v) / MM, 4) for v in moves], "errors_vs_twin": errors, "out": str(out),
         "procedure": "kinematic only" if steps is None else "§3.3 steps, then kinematic"}
    if steps is not None:
        d["steps"] = steps
    lines = [f"kinematic calibration of {m.platform.name} on the twin ({d['mismatch'] or 'no mismatch'}): "
             f"{fit.n_poses} poses, residual {d['residual_before_rms_um']:.1f} → {d['residual_rms_um']:.2f} µm RMS",
             f"  E·S {errors['es_percent']['before']:+.2f} → {errors['es_percent']['after']:+.3f} % of the twin's, "
             f"mass {errors['mass_percent']['before']:+.2f} → {errors['mass_percent']['after']:+.3f} %, "
             f"disk radii {errors['disk_radius_um']['before_max']:.1f} → "
             f"{errors['disk_radius_um']['after_max']:.2f} µm",
             f"  pulleys moved up to {max(d['pulley_moves_mm']):.3f} mm; wrote {out}"]
    if steps is not None:
        pu, wa = steps["pulleys"]["position_um"], steps["winch_axes"]["disk_radius_um"]
        lines.insert(1, f"  §3.3 steps: frame {steps['frame']['rms_um']:.1f} µm RMS, pulley points "
                        f"{pu['before_max']:.0f} → {pu['after_max']:.1f} µm (→ {pu['after_kinematic_max']:.1f} after "
                        f"the fit), disk radii {wa['before_max']:.1f} → {wa['after_max']:.2f} µm, mass "
                        f"{steps['preload']['mass_percent']['before']:+.2f} → "
                        f"{steps['preload']['mass_percent']['after']:+.2f} %")
    _emit(args, d, lines)
    return 0


_STEPS = {"twin": _twin, "frame": _frame, "pulley": _pulley, "winch-axis": lambda a: _pulley(a, winch_axis=True),
          "winding": _winding, "preload": _preload, "platform-pose": _platform_pose}


def run(args) -> int:
    """Run the calibrate step in args; 0 on success, 1 with a message on stderr for a CdprError."""
    try:
        return _STEPS[args.calibrate_command](args)
    except CdprError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def main(argv=None) -> int:
    """Stand-alone entry point: `main(["pulley", "points.csv", "--cable", "3"])`."""
    parser = argparse.ArgumentParser(prog="cdpr-printer", description=HELP)
    parser.add_argument("--config", default="machine.cfg", metavar="PATH", help="machine.cfg")
    subs = parser.add_subparsers(dest="command", required=True)
    add_parser(subs)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["calibrate", *argv])
    return run(args)
