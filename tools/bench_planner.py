"""Benchmark of the G-code front end and the planner on a real slicer file (one core).

    python tools/bench_planner.py [--file gcode/cube20.gcode] [--config machine.cfg]

Prints lines/s parsed, moves/s planned (without and with sampling at the control period, with and
without the machine model's checks) and planning time as a fraction of the print time.
Targets: parse ≥ 300 000 lines/s, plan ≥ 20 000 moves/s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cdpr_printer.gcode.interpreter import GCodeInterpreter, RecordingHooks  # noqa: E402
from cdpr_printer.gcode.parser import read_file  # noqa: E402
from cdpr_printer.model.motion_limits import CableRobotLimits  # noqa: E402
from cdpr_printer.motion.planner import Planner  # noqa: E402

PARSE_TARGET = 300_000
PLAN_TARGET = 20_000


def bench_parse(path: Path, repeat: int) -> float:
    best = 0.0
    for _ in range(repeat):
        start = time.perf_counter()
        n = 0
        for _line in read_file(path):
            n += 1
        elapsed = time.perf_counter() - start
        lines = sum(1 for _ in open(path, encoding="latin-1"))
        best = max(best, lines / elapsed)
    return best


def bench_plan(path: Path, machine, robot, sample: bool, repeat: int):
    best = None
    for _ in range(repeat):
        sink = (lambda block: None) if sample else None
        model = CableRobotLimits.of(robot) if robot is not None else None
        planner = Planner.of(machine, model, sink=sink)
        interp = GCodeInterpreter.of(machine, planner, RecordingHooks())
        lines = list(read_file(path))  # parse outside the timing: this measures planning
        start = time.perf_counter()
        interp.run(lines)
        elapsed = time.perf_counter() - start
        if best is None or elapsed < best[0]:
            best = (elapsed, planner.stats)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(ROOT / "gcode" / "cube20.gcode"))
    ap.add_argument("--config", default=str(ROOT / "machine.cfg"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from cdpr_printer.config.loader import load_machine
    from cdpr_printer.model.robot import CableRobot

    path = Path(args.file)
    machine = load_machine(args.config)
    robot = CableRobot(machine)
    rate = bench_parse(path, args.repeat)
    print(f"file: {path.name}")
    print(f"parse:                       {rate:12,.0f} lines/s   (target {PARSE_TARGET:,})")
    for label, rob, sample in [("plan, no model, no sampling", None, False),
                               ("plan, model checks", robot, False),
                               ("plan, model checks + 4 ms samples", robot, True)]:
        elapsed, st = bench_plan(path, machine, rob, sample, args.repeat)
        print(f"{label + ':':<36}{st.moves / elapsed:10,.0f} moves/s   "
              f"({elapsed:.2f} s for {st.print_time_s:.0f} s of print, "
              f"{elapsed / st.print_time_s * 100:.3f} %; {st.samples:,} samples)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
