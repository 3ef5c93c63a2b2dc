"""Virtual-bus print speed, peak memory, and `check` speed on a real slicer file (README, Performance).

  python tools/bench_print.py [--file gcode/disc_short.gcode] [--config machine.cfg]

Every setpoint of the print goes through the real CAN stack (canopen + a python-can bus, `bus/local.py`) to the
simulated drives. Reports print time / wall time (target ≥ 30× real time), the host CPU per control cycle
(target ≤ 120 µs), the part of it spent heating, peak memory (tracemalloc, and the process's peak RSS) and
the pre-flight check as a multiple of real time (target ≥ 500×).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc

from cdpr_printer.config.loader import load_machine
from cdpr_printer.launch import make_host


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default="gcode/disc_short.gcode")
    ap.add_argument("--config", default="machine.cfg")
    ap.add_argument("--no-memory", action="store_true", help="skip tracemalloc (it slows the run)")
    args = ap.parse_args()
    machine = load_machine(args.config)
    try:
        from cdpr_printer.host.preflight import check_file

        t0 = time.perf_counter()
        report = check_file(machine, args.file)
        check_wall = time.perf_counter() - t0
        print(f"check: {report.print_time_s:.1f} s of print checked in {check_wall:.2f} s = "
              f"{report.print_time_s / check_wall:.0f}× real time (target ≥ 500×), ok={report.ok}")
    except ImportError:
        print("check: preflight module not available")
    with tempfile.TemporaryDirectory() as state:
        host = make_host(machine, state)
        host.start()
        heat = {"t": 0.0}
        hold = host.hold

        def timed_hold(seconds, until=None):
            t = time.perf_counter()
            s0 = host.clock.now()
            try:
                return hold(seconds, until)
            finally:
                heat["t"] += time.perf_counter() - t
                heat.setdefault("sim", 0.0)
                heat["sim"] += host.clock.now() - s0
        host.hold = timed_hold
        if not args.no_memory:
            tracemalloc.start()
        t0, cpu0 = time.perf_counter(), time.process_time()
        stats = host.run_file(args.file)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        peak = tracemalloc.get_traced_memory()[1] if not args.no_memory else None
        host.close()
    sim = stats.machine_time_s
    heat_sim = heat.get("sim", 0.0)
    print(f"print: {sim:.1f} s of machine time in {wall:.1f} s = {sim / wall:.1f}× real time (target ≥ 30×)")
    cycles = sim / machine.bus.period_s
    print(f"  host CPU {cpu:.1f} s = {cpu / cycles * 1e6:.0f} µs per {machine.bus.period_s * 1e3:g} ms cycle "
          f"(target ≤ 120 µs; heating waits included: the cycles run then too)")
    print(f"  heating waits {heat_sim:.1f} s in {heat['t']:.1f} s; motion {stats.motion_time_s:.1f} s in "
          f"{wall - heat['t']:.1f} s = {stats.motion_time_s / max(wall - heat['t'], 1e-9):.1f}× real time")
    if peak is not None:
        print(f"  peak traced memory {peak / 2**20:.1f} MiB (tracemalloc slows the run; --no-memory for speed)")
    # ru_maxrss is in KiB on Linux: the whole process, numba's LLVM included once the compiled model loads
    print(f"  peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
