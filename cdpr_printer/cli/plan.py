"""`cdpr-printer plan FILE`: parse and plan a G-code file against the machine model, without hardware.

Reports lines, moves, the estimated print time (with an input shaper on, machine.cfg's or SET_INPUT_SHAPER's,
the plan is sampled through it and the time counts the tail it plays at each stop, as `print` does), filament,
the highest speed, the moves slowed by the winch limits and the planning wall time. A line the planner
rejects (unknown command, outside the box, infeasible pose) or `print` would refuse (a cold extrusion, the
extrusion limits) ends the run with its GCodeError and exit status 1.
"""

from __future__ import annotations

import json
from dataclasses import asdict

from cdpr_printer.host.plan import PlanReport, plan_file
from cdpr_printer.host.runlog import LOG, add_log_args, start_command_log
from cdpr_printer.paths import input_file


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
                   help="also sample the trajectory at the control period (as printing would; always with a shaper on)")
    p.add_argument("--no-model", action="store_true",
                   help="skip the workspace checks and winch limits (plan the Cartesian path only)")
    add_log_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from cdpr_printer.config.loader import load_machine

    platform = getattr(args, "platform", None)
    machine = load_machine(getattr(args, "config", "machine.cfg"), platform=platform)
    robot = None
    if not getattr(args, "no_model", False):
        from cdpr_printer.model.robot import CableRobot

        robot = CableRobot(machine)
    input_file(args.file)
    start_command_log(args, machine, "plan")
    LOG.info("plan %s", args.file)
    report = plan_file(args.file, machine, robot, sample=getattr(args, "sample", False))
    LOG.info("plan: %s", json.dumps(asdict(report)))
    if getattr(args, "json", False):
        print(json.dumps(asdict(report), indent=2))
    else:
        print(format_report(report))
    return 0
