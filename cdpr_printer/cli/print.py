"""`cdpr-printer print FILE`: the whole pipeline, with a progress bar, a summary and resume."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cdpr_printer.frontends.options import add_state_args
from cdpr_printer.host.preflight import check_file
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.stream import StopRequested
from cdpr_printer.launch import open_host
from cdpr_printer.paths import input_file


def add_parser(sub) -> None:
    p = sub.add_parser(
        "print", help="print a G-code file (simulated bus by default)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="The summary (--json keys): print_time_s (machine clock, heating included), motion_time_s,\n"
               "heating_wait_s, wall_time_s, speed_vs_real_time, filament_mm, tension_min_n / tension_max_n\n"
               "(model), tension_margin_min_n, torque_max_nm, following_error_max_um (of cable, from the drives'\n"
               "feedback), bus_cycles, bus_overruns (cycles started more than a quarter period late) and\n"
               "bus_max_lateness_ms (0 on the virtual clock), warnings, log, resumed. Exit status 0 when\n"
               "printed, 1 on an error, 130 when stopped (the job is saved for --resume).")
    p.add_argument("file", type=Path)
    p.add_argument("--resume", action="store_true", help="continue the stopped job of this file (after re-homing)")
    p.add_argument("--no-check", action="store_true", help="skip the pre-flight check")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_state_args(p)
    p.set_defaults(func=run)


class ProgressBar:
    def __init__(self, stream, print_time_s: float | None):
        self.stream = stream
        self.total = print_time_s
        self.t0 = time.monotonic()
        self.last = 0.0
        self.tty = stream.isatty()

    def __call__(self, offset, size, line_no, layer, motion_s) -> None:
        now = time.monotonic()
        if now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        pct = 100.0 * offset / max(size, 1)
        remaining = f"{max(self.total - motion_s, 0):6.0f} s left" if self.total else ""
        bar = "#" * int(pct / 4)
        text = (f"[{bar:25}] {pct:5.1f} %  line {line_no}  layer {layer or '-'}  "
                f"print time {motion_s:6.0f} s  {remaining}  (wall {now - self.t0:5.1f} s)")
        self.stream.write(("\r" + text) if self.tty else text + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")


def run(args) -> int:
    messages = []
    input_file(args.file)
    host = open_host(args, "print", respond=lambda m: (messages.append(m), print(m, file=sys.stderr)))
    report = None
    try:
        if not args.no_check:
            report = check_file(host.machine, args.file, host.robot)
            if not report.ok:
                LOG.warning("pre-flight check failed: %s\n%s", report.summary_line(), report.text())
                print(report.text(), file=sys.stderr)
                print("pre-flight check failed: nothing moved (print --no-check to override)", file=sys.stderr)
                return 1
            LOG.info("pre-flight check passed: %s", report.summary_line())
        job = host.load_job() if args.resume else None  # a bad job state is refused before the machine starts
        host.start()
        bar = None if args.quiet else ProgressBar(sys.stderr, report.print_time_s if report else None)
        host.progress_fn = bar
        t0 = time.monotonic()
        try:
            stats = host.run_file(args.file, resume=job)
        except StopRequested as e:
            if bar:
                bar.done()
            LOG.warning("print stopped: %s", e)
            print(f"stopped: {e}; resume with: cdpr-printer print {args.file} --resume", file=sys.stderr)
            return 130
        if bar:
            bar.done()
        wall = time.monotonic() - t0
        summary = stats.summary(args.file, wall, host.bus, host.log_path, resumed=job is not None)
        LOG.info("summary: %s", json.dumps(summary))
        if args.json:
            json.dump(summary, sys.stdout, indent=1)
            print()
        else:
            print(f"printed {args.file}: print time {stats.machine_time_s:.1f} s, of which {stats.wait_time_s:.1f} s "
                  f"heating ({wall:.1f} s wall, {summary['speed_vs_real_time']:.1f}× real time), "
                  f"filament {summary['filament_mm']:.1f} mm")
            print(f"  cable tension {stats.tension_min_n:.2f} .. {stats.tension_max_n:.2f} N, least margin "
                  f"{stats.margin_min_n:.2f} N, max motor torque {stats.torque_max_nm:.2f} N·m")
            print(f"  max following error {summary['following_error_max_um']:.1f} µm of cable")
            if not host.clock.is_virtual:
                print(f"  bus: {host.bus.cycle_count} cycles, {host.bus.overruns} started more than a quarter "
                      f"period late, latest by {summary['bus_max_lateness_ms']:.1f} ms")
            for w in stats.warnings:
                print(f"  warning: {w}")
            print(f"  log: {host.log_path}")
        return 0
    finally:
        host.close()
