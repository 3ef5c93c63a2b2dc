"""Input shaping: path error and vibration against print time on the twin (issue 17 items 3–4).

  python tools/bench_shaping.py [--platform init_x optim] [--cases a b c d] [--targets circle disc]
                                [--layers N] [--shaper mzv] [--fixed-hz HZ] [--damping ZETA]
                                [--compensate] [--max-rounding UM] [--quick] [--config machine.cfg]
                                [--json FILE]

Each run goes through the real print host on the digital twin (`twin.simulate.simulate_file`, what
`cdpr-printer simulate` runs: planner, stream, DriveBus, simulated CAN, the twin), elastic + dynamic targets,
the nominal twin, for each platform, target and case. The cases are machine.cfg edited in memory
(`config.writer.update_text`, so the loader checks them as it checks the file):

  a  the jerk limit of 50 000 mm/s³ (machine.cfg's motion.max_jerk before the shaper became its default), no
     shaper (input_shaper.type none)
  b  no jerk limit (motion.max_jerk: none), no shaper
  c  no jerk limit, a fixed-frequency shaper: input_shaper {type: SHAPER, frequency: F, damping_ratio: ZETA,
     max_rounding: none}, F = the platform's lowest mode at the box centre (the twin's `modal_frequencies` at
     rest there with the model's tensions) unless --fixed-hz names one
  d  no jerk limit, the pose-following shaper: input_shaper {type: SHAPER, frequency: follow,
     damping_ratio: follow, max_rounding: none}

Every case sets each of these keys itself, so a case is the same whatever machine.cfg's own shaper and jerk
limit are (machine.cfg's default is case d with --compensate --max-rounding 0.5).
--compensate: cases c and d with `input_shaper.compensate: true` (the smoothing-compensated shaper; without it
false).
--max-rounding UM: case d with `input_shaper.max_rounding: UM` (the shaper's rounding limit, µm); the strength α
it chose (its mean and the share of samples below 1, from the planner and the shaper alone on the same cut) is
listed after the run.
A case whose configuration the loader refuses (before the shaper is merged: c and d) is reported as
"not available: <the loader's message>" and the others go on. Where `max_jerk: none` is refused, b–d run with
max_jerk 1e9 mm/s³ (no limit in practice: a 2000 mm/s² ramp in 2 µs) and say so.

Targets:
  circle  the paper's §4 circle as G-code through the planner: radius 100 mm about the box axis, the nozzle tip
          at G-code Z100 (robot z −0.2 m), at 0.1 m/s (F6000), one G2 from X100 Y0 after a 1 s hold, and a 1 s
          hold after it; path error over the circle (its `;LAYER:circle` row), vibration over the circle and
          the hold after it (the stop's ringing), print time = the circle's.
  disc    gcode/disc_short.gcode up to the end of layer --layers (default 3, 0 the whole file: 25 layers,
          278 s of print and ≈ 5–12 min of wall time per run on the shared machine); measured over the
          extruding samples; print time = what was streamed up to the cut. The planner's time for the whole
          file (`host.plan.plan_file`, no twin) is listed beside it.

Per run: print time, the distance to the commanded path (contour error, RMS / max µm), and the vibration error
(RMS of that distance above 5 Hz, 3-D, `twin.metrics.vibration_stats`). The targets of item 4, per platform
and target: (d)'s print time within 2 % of (b)'s; (d)'s vibration ≤ (a)'s and < (c)'s; printed PASS / FAIL
(or "n/a" while a case is not available). Exit status 0 when every checked target passes.
--quick: the circle and the first layer of the disc. Not a timed test; wall time per run is listed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this tree's package, not an installed one

import numpy as np  # noqa: E402

from cdpr_printer.config.loader import parse_machine  # noqa: E402
from cdpr_printer.config.writer import update_text  # noqa: E402
from cdpr_printer.errors import ConfigError  # noqa: E402
from cdpr_printer.gcode.interpreter import FollowedHeaters, GCodeInterpreter  # noqa: E402
from cdpr_printer.gcode.parser import read_file  # noqa: E402
from cdpr_printer.host.input_shaping import ShaperSettings  # noqa: E402
from cdpr_printer.host.plan import plan_file  # noqa: E402
from cdpr_printer.model.motion_limits import CableRobotLimits  # noqa: E402
from cdpr_printer.model.preload import preload_distribution  # noqa: E402
from cdpr_printer.model.robot import CableRobot  # noqa: E402
from cdpr_printer.motion.input_shaper import InputShaper  # noqa: E402
from cdpr_printer.motion.planner import Planner  # noqa: E402
from cdpr_printer.twin.body import Twin, TwinParams  # noqa: E402
from cdpr_printer.twin.simulate import SimulateSpec, simulate_file  # noqa: E402

DISC = ROOT / "gcode" / "disc_short.gcode"
CASES = {"a": "jerk limit, no shaper", "b": "no jerk limit, no shaper", "c": "fixed-frequency shaper",
         "d": "pose-following shaper"}
NO_JERK_FALLBACK_MM_S3 = 1e9
JERK_LIMIT_MM_S3 = 50000  # case a: issue 17's "today's jerk limit"
CIRCLE_RADIUS_MM, CIRCLE_Z_MM, CIRCLE_F_MM_MIN = 100.0, 100.0, 6000.0
SETTLE_S = 1.0  # circle: the hold before (the approach's ringing dies out) and after (the stop's is measured)
TIME_TOLERANCE = 0.02  # item 4: (d)'s print time within 2 % of (b)'s


def circle_gcode() -> str:
    """The circle target: home, to the start at travel speed, hold SETTLE_S, one full G2 at 0.1 m/s, hold SETTLE_S
    (the ringing after the stop is part of the circle's vibration)."""
    r, z = CIRCLE_RADIUS_MM, CIRCLE_Z_MM
    return "\n".join(["G28", "G90", f"G1 Z{z:g} F3000", f"G1 X{r:g} Y0 F6000", f"G4 P{SETTLE_S * 1e3:g}",
                      ";LAYER:circle", f"G2 X{r:g} Y0 I{-r:g} J0 F{CIRCLE_F_MM_MIN:g}", ";LAYER:settle",
                      f"G4 P{SETTLE_S * 1e3:g}"]) + "\n"


def lowest_mode_hz(machine) -> float:
    """The platform's lowest natural frequency (Hz) at rest with the nozzle tip at the box centre, orientation
    0, the model's tension distribution there (the twin's `modal_frequencies`, motors held)."""
    v = machine.volume
    tip = 0.5 * (np.asarray(v.box_min_m, dtype=float) + np.asarray(v.box_max_m, dtype=float))
    pose = np.zeros(6)
    pose[:3] = tip - np.asarray(machine.platform.tool_offset_m, dtype=float)
    robot = CableRobot(machine)
    twin = Twin(machine, TwinParams())
    tensions = preload_distribution(twin.robot, pose, robot.inverse(pose[None, :]).tension_n[0])
    twin.set_rest(pose, tensions)
    return float(twin.modal_frequencies().min())


def case_attempts(case: str, shaper: str, fixed_hz: float, damping: float,
                  compensate: bool = False, max_rounding_um: float | None = None) -> list[tuple[dict, str]]:
    """The machine.cfg edits for a case (`config.writer` key path → value), in the order tried, each with the
    note a run on it carries: the intended one first, then (a, b) without the input_shaper section the loader may
    not know yet, and (b–d) with a finite jerk where `max_jerk: none` is refused."""
    if case == "a":
        shaping = [{"input_shaper.type": "none"}, {}]
    elif case == "b":
        shaping = [{"input_shaper.type": "none"}, {}]
    elif case == "c":
        shaping = [{"input_shaper.type": shaper, "input_shaper.frequency": round(fixed_hz, 3),
                    "input_shaper.damping_ratio": damping}]
    else:
        shaping = [{"input_shaper.type": shaper, "input_shaper.frequency": "follow",
                    "input_shaper.damping_ratio": "follow"}]
    if case in "cd":
        rounding = max_rounding_um if max_rounding_um is not None and case == "d" else "none"
        shaping = [{**sh, "input_shaper.compensate": bool(compensate), "input_shaper.max_rounding": rounding}
                   for sh in shaping]
    jerks = [({"motion.max_jerk": JERK_LIMIT_MM_S3}, "")] if case == "a" else [
        ({"motion.max_jerk": "none"}, ""),
        ({"motion.max_jerk": NO_JERK_FALLBACK_MM_S3}, f"max_jerk {NO_JERK_FALLBACK_MM_S3:g} mm/s³ for none")]
    out = []
    for jerk, jnote in jerks:
        for sh in shaping:
            note = [jnote] if jnote else []
            if not sh:
                note.append("without the input_shaper section")
            out.append(({**jerk, **sh}, ", ".join(note)))
    return out


def case_machine(text: str, src: str, platform: str, case: str, shaper: str, fixed_hz: float, damping: float,
                 compensate: bool = False, max_rounding_um: float | None = None):
    """(machine, note) for the first of a case's edits the loader accepts; a ConfigError with each refusal
    when it accepts none (cases c and d until the shaper is merged)."""
    refused: list[str] = []
    for upd, note in case_attempts(case, shaper, fixed_hz, damping, compensate, max_rounding_um):
        try:
            return parse_machine(update_text(text, upd, src), src, platform), note
        except ConfigError as e:
            if str(e) not in refused:
                refused.append(str(e))
    raise ConfigError(" / ".join(refused))


def measure(run, target: str) -> dict:
    """The figures of one run: over the circle's row, or over the disc's extruding samples."""
    s = run.summary()
    if target == "circle":
        rows = [r for r in s["layers"] if r["layer"] == "circle"]
        if not rows:
            raise RuntimeError("the circle's ;LAYER:circle row has no samples")
        t0, t1 = rows[0]["time_s"]
        stats, print_time = {**rows[0], **run.vibration(run.time_s >= t0)}, t1 - t0 + run.period_s
    else:
        stats, print_time = (s["extruding"] or s["overall"]), s["print_time_s"]
    return {"print_time_s": print_time, "contour_rms_um": stats["contour_3d_rms_um"],
            "contour_max_um": stats["contour_3d_max_um"], "vibration_rms_um": stats["contour_vibration_3d_rms_um"],
            "vibration_max_um": stats["contour_vibration_3d_max_um"],
            "same_time_vibration_rms_um": stats["error_vibration_3d_rms_um"],
            "ringing_rms_um": stats["tracking_vibration_3d_rms_um"],
            "tension_min_n": s["tension_min_n"], "tension_max_n": s["tension_max_n"],
            "slack_events": s["slack_events"], "stopped_by": s["stopped_by"]}


def strength(machine, path: Path, layers: int | None) -> dict | None:
    """What the rounding limit's strength α did (motion/input_shaper.py, "The rounding limit"), from the planner
    and the shaper alone on the same file and cut (no twin: α depends on the plan only): its mean over the
    moving samples and the share of them below 1; None without a limit."""
    cfg = machine.input_shaper
    if cfg.kind == "none" or cfg.max_rounding_m is None:
        return None
    settings = ShaperSettings.of(cfg)
    shaper = InputShaper(lambda block: None, machine.bus.period_s, cfg.kind, settings.modes(machine, {}),
                         compensate=cfg.compensate, max_rounding_m=cfg.max_rounding_m)
    planner = Planner.of(machine, CableRobotLimits.of(CableRobot(machine)), sink=shaper, source=str(path))
    interp = GCodeInterpreter.of(machine, planner, FollowedHeaters.of(machine), source=str(path))
    lines, seen = [], 0
    for line in read_file(path):
        if line.marker == "LAYER":
            seen += 1
            if layers and seen > layers:
                break
        lines.append(line)
    interp.run(lines)
    lim = shaper._limit
    return {"alpha_mean": lim.alpha_sum / max(lim.samples, 1), "alpha_below_1": lim.limited / max(lim.samples, 1)}


def one(text, src, platform, target, case, args, fixed_hz, files) -> dict:
    row = {"platform": platform, "target": target, "case": case, "label": CASES[case]}
    try:
        machine, note = case_machine(text, src, platform, case, args.shaper, fixed_hz, args.damping, args.compensate,
                                     args.max_rounding)
    except ConfigError as e:
        return {**row, "status": f"not available: {e}"}
    row["note"] = note or None
    if case == "c":
        row["fixed_hz"] = round(fixed_hz, 3)
    spec = SimulateSpec(dynamic=True, layers=None if target == "circle" or args.layers == 0 else args.layers)
    wall0 = time.perf_counter()
    try:
        run = simulate_file(machine, files[target], spec)
        row.update(measure(run, target))
        if target == "disc":
            row["planned_whole_file_s"] = plan_file(files[target], machine, CableRobot(machine)).print_time_s
        alpha = strength(machine, files[target], spec.layers)
        if alpha is not None:
            row.update(alpha)
    except Exception as e:  # a run that fails (a limit, a fault) is a result of the case, not of the bench
        return {**row, "status": f"failed: {type(e).__name__}: {e}", "wall_s": time.perf_counter() - wall0}
    return {**row, "status": "ok", "wall_s": time.perf_counter() - wall0}


CHECKS = (  # item 4: (name, the two cases, quantity, (d) against the other: passes when)
    ("print time (d) within 2 % of (b)", "b", "print_time_s", lambda d, o: d <= (1 + TIME_TOLERANCE) * o),
    ("vibration (d) <= (a)", "a", "vibration_rms_um", lambda d, o: d <= o),
    ("vibration (d) < (c)", "c", "vibration_rms_um", lambda d, o: d < o),
)


def check_targets(rows: list[dict]) -> list[dict]:
    """Item 4's targets per platform and target: [{platform, target, check, result: PASS/FAIL/n/a, detail}]."""
    out = []
    for platform, target in dict.fromkeys((r["platform"], r["target"]) for r in rows):
        here = {r["case"]: r for r in rows if r["platform"] == platform and r["target"] == target}
        got = {c: r for c, r in here.items() if r["status"] == "ok"}
        for name, other, key, passes in CHECKS:
            row = {"platform": platform, "target": target, "check": name, "detail": None}
            missing = sorted(c for c in ("d", other) if c not in got)
            if missing:
                why = [f"{c} {'not available' if c in here else 'not run'}" for c in missing]
                out.append({**row, "result": f"n/a (case {', '.join(why)})"})
                continue
            d, o = got["d"][key], got[other][key]
            unit = "s" if key == "print_time_s" else "µm RMS"
            out.append({**row, "result": "PASS" if passes(d, o) else "FAIL",
                        "detail": f"{d:.2f} against {o:.2f} {unit} ({100 * (d / o - 1):+.2f} %)"})
    return out


def format_row(r: dict) -> str:
    head = f"{r['platform']:7} {r['target']:6} ({r['case']}) {r['label']:24}"
    if r["status"] != "ok":
        return f"{head} {r['status']}"
    whole = f"{r['planned_whole_file_s']:8.1f}" if "planned_whole_file_s" in r else f"{'-':>8}"
    fixed = f", shaper at {r['fixed_hz']:g} Hz" if "fixed_hz" in r else ""
    if "alpha_mean" in r:
        fixed += f", strength α mean {r['alpha_mean']:.3f}, below 1 on {100 * r['alpha_below_1']:.1f} %"
    note = f"  [{r['note']}]" if r.get("note") else ""
    return (f"{head} {r['print_time_s']:8.2f} {whole}  {r['contour_rms_um']:7.1f} {r['contour_max_um']:7.1f}  "
            f"{r['vibration_rms_um']:7.2f} {r['vibration_max_um']:7.1f}  {r['ringing_rms_um']:7.2f}  "
            f"{r['slack_events']:5d} {r['wall_s']:7.0f}"
            f"{fixed}{note}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--platform", nargs="+", default=["init_x", "optim"])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--targets", nargs="+", default=["circle", "disc"], choices=["circle", "disc"])
    ap.add_argument("--layers", type=int, default=3,
                    help="disc: stop at the end of this layer (default 3; 0: the whole file)")
    ap.add_argument("--shaper", default="mzv", help="shaper family of cases c and d (zv, mzv, ei)")
    ap.add_argument("--fixed-hz", type=float, default=None,
                    help="case c's frequency (default: the lowest mode at the box centre, per platform)")
    ap.add_argument("--damping", type=float, default=0.1, help="case c's damping ratio (default 0.1)")
    ap.add_argument("--compensate", action="store_true", help="cases c and d smoothing-compensated")
    ap.add_argument("--max-rounding", type=float, default=None, metavar="UM",
                    help="case d with input_shaper.max_rounding UM (µm; default: none)")
    ap.add_argument("--quick", action="store_true", help="the circle and the disc's first layer")
    ap.add_argument("--config", default=str(ROOT / "machine.cfg"))
    ap.add_argument("--json", metavar="FILE", help="write the rows and the checks as JSON")
    args = ap.parse_args(argv)
    if args.quick:
        args.layers = 1
    src = args.config
    text = Path(src).read_text()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-shaping-") as tmp:
        circle = Path(tmp) / "circle_0.1m_s.gcode"
        circle.write_text(circle_gcode())
        files = {"circle": circle, "disc": DISC}
        print(f"{'platform':7} {'target':6} case {'':24} {'print s':>8} {'plan s':>8}  {'path µm':>7} {'max':>7}  "
              f"{'vib µm':>7} {'max':>7}  {'ring µm':>7}  {'slack':>5} {'wall s':>7}")
        for platform in args.platform:
            base = parse_machine(text, src, platform)
            fixed_hz = args.fixed_hz if args.fixed_hz is not None else lowest_mode_hz(base)
            print(f"{platform}: case c's shaper at {fixed_hz:.2f} Hz "
                  f"({'--fixed-hz' if args.fixed_hz is not None else 'the lowest mode at the box centre'})")
            for target in args.targets:
                for case in args.cases:
                    r = one(text, src, platform, target, case, args, fixed_hz, files)
                    rows.append(r)
                    print(format_row(r), flush=True)
    print("print s: the circle's (circle) or what was streamed up to the cut (disc); plan s: the planner's time "
          "for the whole file; path: distance to the planned path (before the shaper), 3-D; vib: its RMS above "
          "5 Hz; ring: RMS above 5 Hz of the distance to the streamed (shaped) path, the platform's own ringing")
    checks = check_targets(rows)
    for c in checks:
        detail = f": {c['detail']}" if c["detail"] else ""
        print(f"{c['result']:4}  {c['platform']:7} {c['target']:6} {c['check']}{detail}")
    if args.json:
        doc = {"layers": args.layers, "shaper": args.shaper, "damping": args.damping, "compensate": args.compensate,
               "max_rounding_um": args.max_rounding,
               "rows": rows,
               "checks": checks}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=_plain) + "\n")
    failed = [c for c in checks if c["result"] == "FAIL"]
    return 1 if failed else 0


def _plain(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON: {type(x).__name__}")


if __name__ == "__main__":
    sys.exit(main())
