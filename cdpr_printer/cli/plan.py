"""`cdpr-printer plan FILE`: parse and plan a G-code file against the machine model, without hardware.

Reports lines, moves, the estimated print time, filament, the highest speed, the moves slowed by the
winch limits and the planning wall time. A line the planner rejects (unknown command, outside the box,
infeasible pose) ends the run with its GCodeError and exit status 1.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

from cdpr_printer.gcode.interpreter import GCodeInterpreter, RecordingHooks
from cdpr_printer.gcode.parser import read_file
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.motion.planner import Planner


@dataclass
class PlanReport:
    """What `plan` prints; SI inside, the text output converts to mm and minutes."""

    file: str
    lines: int
    moves: int
    segments: int
    blends: int
    layers: int
    print_time_s: float
    filament_m: float
    max_speed_m_s: float
    slowed_by_joints: int
    samples: int
    planning_wall_s: float


def plan_file(path, machine, robot=None, sample: bool = False) -> PlanReport:
    """Plan a G-code file on machine (machine.py objects) with robot (the machine model, or None)."""
    sink = (lambda block: None) if sample else None
    planner = Planner(machine.motion, machine.extruder, machine.platform, machine.volume,
                      CableRobotLimits.of(robot) if robot is not None else None, sink=sink, source=str(path))
    interp = GCodeInterpreter(planner, machine.volume, machine.platform, machine.extruder, RecordingHooks(),
                              source=str(path))
    start = time.perf_counter()
    interp.run(read_file(path))
    wall = time.perf_counter() - start
    st = planner.stats
    return PlanReport(file=str(path), lines=interp.lines, moves=st.moves, segments=st.segments,
                      blends=st.blends, layers=interp.state.layers, print_time_s=st.print_time_s,
                      filament_m=st.filament_m, max_speed_m_s=st.max_speed_m_s,
                      slowed_by_joints=st.slowed_by_joints, samples=st.samples, planning_wall_s=wall)


def format_report(r: PlanReport) -> str:
    minutes, seconds = divmod(r.print_time_s, 60.0)
    return "\n".join([
        f"file:                {r.file}",
        f"lines:               {r.lines}",
        f"moves:               {r.moves} ({r.segments} segments, {r.blends} blended corners)",
        f"layers:              {r.layers}",
        f"print time:          {r.print_time_s:.1f} s ({int(minutes)} min {seconds:.0f} s)",
        f"filament:            {r.filament_m * 1e3:.1f} mm",
        f"max speed:           {r.max_speed_m_s * 1e3:.1f} mm/s",
        f"slowed by winches:   {r.slowed_by_joints} moves",
        f"samples:             {r.samples}" if r.samples else "samples:             (not sampled; --sample)",
        f"planning wall time:  {r.planning_wall_s:.2f} s "
        f"({r.planning_wall_s / max(r.print_time_s, 1e-9) * 100:.3f} % of the print time)",
    ])


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("plan", help="plan a G-code file against the machine model (no hardware)",
                              description=__doc__.splitlines()[0])
    p.add_argument("file", metavar="FILE", help="G-code file")
    p.add_argument("--json", action="store_true", help="print the report as JSON (SI units)")
    p.add_argument("--sample", action="store_true",
                   help="also sample the trajectory at the control period (as printing would)")
    p.add_argument("--no-model", action="store_true",
                   help="skip the workspace checks and winch limits (plan the Cartesian path only)")
    p.set_defaults(func=run)


def run(args) -> int:
    from cdpr_printer.config.loader import load_machine

    platform = getattr(args, "platform", None)
    machine = load_machine(getattr(args, "config", "machine.cfg"), platform=platform)
    robot = None
    if not getattr(args, "no_model", False):
        from cdpr_printer.model.robot import CableRobot

        robot = CableRobot(machine)
    report = plan_file(args.file, machine, robot, sample=getattr(args, "sample", False))
    if getattr(args, "json", False):
        print(json.dumps(asdict(report), indent=2))
    else:
        print(format_report(report))
    return 0
