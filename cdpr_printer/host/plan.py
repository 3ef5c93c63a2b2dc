"""Plan a G-code file offline: the interpreter and the planner on the machine model, no drives.

  plan_file(path, machine, robot=None, sample=False) -> PlanReport

`cdpr-printer plan` prints the report; a line the planner rejects (unknown command, outside the box,
infeasible pose) or the extruder's rules refuse (cold extrusion with the heater commands followed as
`check` follows them, the cross-section and extrude-only limits: gcode/extrusion.py) raises its GCodeError.
With an input shaper on (machine.cfg's, or SET_INPUT_SHAPER in the file) the plan is sampled through it, so the
print time counts the tail the shaper plays at each stop, as `print` and `check` count it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from cdpr_printer.gcode.interpreter import FollowedHeaters, GCodeInterpreter
from cdpr_printer.gcode.parser import read_file
from cdpr_printer.host.input_shaping import HELP as SHAPER_HELP
from cdpr_printer.host.input_shaping import ShaperControl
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
    """Plan a G-code file on machine (machine.py objects) with robot (the machine model, or None); sample: at
    the control period even without a shaper (to time it)."""
    model = CableRobotLimits.of(robot) if robot is not None else None
    planner = Planner.of(machine, model, source=str(path))
    shaping = ShaperControl(machine, lambda block: None, planner.flush, lambda message: None)

    def sampled() -> None:  # samples are needed only to shape them (or to time the sampling)
        planner.set_sink(shaping.shaper if sample or shaping.shaper.kind != "none" else None)

    def set_input_shaper(line) -> None:
        shaping.set_input_shaper(interp, line)
        sampled()

    sampled()
    interp = GCodeInterpreter.of(machine, planner, FollowedHeaters.of(machine), source=str(path))
    interp.register("SET_INPUT_SHAPER", set_input_shaper, SHAPER_HELP)
    start = time.perf_counter()
    interp.run(read_file(path))
    wall = time.perf_counter() - start
    st = planner.stats
    return PlanReport(file=str(path), lines=interp.lines, moves=st.moves, segments=st.segments,
                      blends=st.blends, layers=interp.state.layers,
                      print_time_s=st.print_time_s + shaping.shaper.tail_s, filament_m=st.filament_m,
                      max_speed_m_s=st.max_speed_m_s, slowed_by_joints=st.slowed_by_joints, samples=st.samples,
                      planning_wall_s=wall)
