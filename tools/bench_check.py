"""Benchmark of the pre-flight check (`cdpr-printer check`) on a real slicer file, one core.

    python tools/bench_check.py [--file gcode/cube20.gcode] [--config machine.cfg] [--repeat 3] [--copies 4]

Prints the check's wall time against the file's print time (target ≥ 500× real time) and the peak
memory of a check of the file and of the file printed --copies times over in one file (target: flat in
file length), each in a fresh process.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the figures claim
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SPEED_TARGET = 500.0

_PEAK_SCRIPT = """
import resource, sys
sys.path.insert(0, {root!r})
from cdpr_printer.config.loader import load_machine
from cdpr_printer.host.preflight import check_file
r = check_file(load_machine(sys.argv[1]), sys.argv[2])
print(r.lines, r.print_time_s, len(r.violations), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def peak_memory(config: str, path: Path):
    """(lines, print time s, violations, peak RSS KiB) of a check in a fresh process."""
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT.format(root=str(ROOT)), config, str(path)],
                         capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines, print_time, violations, rss = out.stdout.split()
    return int(lines), float(print_time), int(violations), int(rss)


def repeated(path: Path, copies: int, into: Path) -> Path:
    """The file printed copies times in a row (E reset between), as one file."""
    text = path.read_text(encoding="latin-1")
    out = into / f"{path.stem}_x{copies}.gcode"
    out.write_text("\nG92 E0\n".join([text] * copies), encoding="latin-1")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(ROOT / "gcode" / "cube20.gcode"))
    ap.add_argument("--config", default=str(ROOT / "machine.cfg"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--copies", type=int, default=4)
    args = ap.parse_args()
    from cdpr_printer.config.loader import load_machine
    from cdpr_printer.host.preflight import check_file
    from cdpr_printer.model.robot import CableRobot

    path = Path(args.file)
    machine = load_machine(args.config)
    robot = CableRobot(machine)
    best = None
    for _ in range(args.repeat):
        start = time.perf_counter()
        report = check_file(machine, path, robot)
        elapsed = time.perf_counter() - start
        best = elapsed if best is None else min(best, elapsed)
    ratio = report.print_time_s / best
    print(f"file: {path.name}: {report.lines} lines, {report.moves} moves, {report.print_time_s:.0f} s of print, "
          f"{report.samples:,} samples ({report.checked_poses:,} checked), {len(report.violations)} violations")
    print(f"check:   {best:.2f} s, {ratio:,.0f}× real time   (target ≥ {SPEED_TARGET:.0f}×)")
    with tempfile.TemporaryDirectory() as tmp:
        big = repeated(path, args.copies, Path(tmp))
        for label, p in (("1×", path), (f"{args.copies}×", big)):
            lines, print_time, violations, rss = peak_memory(args.config, p)
            print(f"memory, {label:>3} the file: {rss / 1024:7.1f} MiB peak   ({lines:,} lines, {print_time:.0f} s of "
                  f"print, {violations} violations)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
