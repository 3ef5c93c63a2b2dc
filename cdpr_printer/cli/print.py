"""`cdpr-printer print FILE`: the whole pipeline, with a progress bar, a summary and resume."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cdpr_printer.cli.progress import Progress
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
               "bus_max_lateness_ms (0 on the virtual clock), warnings, log, resumed, resumed_at_line (the\n"
               "figures are of the resumed run only). Exit status 0 when\n"
               "printed, 1 on an error, 130 when stopped (the job is saved for --resume).")
    p.add_argument("file", type=Path)
    p.add_argument("--resume", action="store_true", help="continue the stopped job of this file (after re-homing)")
    p.add_argument("--no-check", action="store_true", help="skip the pre-flight check")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line (on a terminal an 80-column bar with heating waits; else a line every 5 s)")
    add_state_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    messages = []
    bar: Progress | None = None

    def respond(message: str) -> None:
        # on their own lines: above the progress bar while there is one
        messages.append(message)
        if bar is not None:
            bar.write(message)
        else:
            print(message, file=sys.stderr)

    input_file(args.file)
    host = open_host(args, "print", respond=respond)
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
        if not args.quiet:
            bar = Progress(sys.stderr, report.print_time_s if report else None, host.heaters)
            host.progress_fn, host.wait_fn = bar, bar.waiting
        t0 = time.monotonic()
        try:
            stats = host.run_file(args.file, resume=job)
        except StopRequested as e:
            if bar:
                bar.done()
                bar = None
            LOG.warning("print stopped: %s", e)
            print(f"stopped: {e}; resume with: cdpr-printer print {args.file} --resume", file=sys.stderr)
            return 130
        if bar:
            bar.done()
            bar = None
        wall = time.monotonic() - t0
        summary = stats.summary(args.file, wall, host.bus, host.log_path, resumed=job is not None,
                                resumed_at_line=job.line if job is not None else None)
        LOG.info("summary: %s", json.dumps(summary))
        if args.json:
            json.dump(summary, sys.stdout, indent=1)
            print()
        else:
            what = (f"printed {args.file} (resumed at line {job.line}; the figures are of this run)" if job
                    else f"printed {args.file}")
            print(what)
            print(f"  print time {stats.machine_time_s:.1f} s, of which {stats.wait_time_s:.1f} s heating; "
                  f"{wall:.1f} s wall ({summary['speed_vs_real_time']:.1f}× real time)")
            print(f"  filament {summary['filament_mm']:.1f} mm")
            if stats.samples:
                print(f"  cable tension {stats.tension_min_n:.2f} .. {stats.tension_max_n:.2f} N, least margin "
                      f"{stats.margin_min_n:.2f} N")
            else:
                print("  nothing streamed: no cable tension to report")
            print(f"  max motor torque {stats.torque_max_nm:.2f} N·m, max following error "
                  f"{summary['following_error_max_um']:.1f} µm of cable")
            if not host.clock.is_virtual:
                print(f"  bus: {host.bus.cycle_count} cycles, {host.bus.overruns} started more than a quarter "
                      f"period late, latest by {summary['bus_max_lateness_ms']:.1f} ms")
            for w in stats.warnings:
                print(f"  warning: {w}")
            print(f"  log: {host.log_path}")
        return 0
    finally:
        if bar:
            bar.done()
        host.close()
