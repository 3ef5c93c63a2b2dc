"""`cdpr-printer bus-info [--json]`: the bus budget of machine.cfg, per channel.

    add_parser(subparsers) -> argparse.ArgumentParser
    run(args, machine: Machine | None = None) -> int   0 when every channel is within bus.load_ceiling,
                                                       2 when start-up would refuse (message on stderr)
"""

from __future__ import annotations

import json
import math
import sys

from cdpr_printer.bus.budget import bus_loads, check_budget, cyclic_frames
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import ConfigError


def add_parser(subparsers):
    p = subparsers.add_parser("bus-info", help="CAN bus load per channel (worst-case bit stuffing)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=run)
    return p


def run(args, machine: Machine | None = None) -> int:
    if machine is None:
        from cdpr_printer.config.loader import load_machine  # supplied by the host's config module

        machine = load_machine(getattr(args, "config", "machine.cfg"))
    bus = machine.bus
    loads = bus_loads(bus)
    refusal = None
    try:
        check_budget(loads, bus.load_ceiling)
    except ConfigError as e:
        refusal = str(e)
    if getattr(args, "json", False):
        print(json.dumps({
            "period_ms": bus.period_s * 1e3,
            "load_ceiling_percent": bus.load_ceiling * 100,
            "velocity_feedforward": bus.velocity_feedforward,
            "frames_per_node": [{"frame": label, "bytes": n} for label, n in cyclic_frames(bus)],
            "channels": [ld.as_dict() for ld in loads],
            "refusal": refusal,
        }, indent=2))
    else:
        frames = ", ".join(f"{label} {n} B" for label, n in cyclic_frames(bus))
        print(f"period {bus.period_s * 1e3:g} ms, ceiling {bus.load_ceiling * 100:.0f} %, "
              f"per node: {frames}, one SYNC per channel; heartbeats every {bus.heartbeat_period_s * 1e3:g} ms")
        for ld in loads:
            ch = next(c for c in bus.channels if c.name == ld.channel)
            rate = f"{ch.bitrate / 1e6:g}/{ch.data_bitrate / 1e6:g} Mbit/s FD" if ch.fd else \
                f"{ch.bitrate / 1e6:g} Mbit/s"
            print(f"  {ld.channel} ({ch.interface} {ch.channel}, {rate}): nodes {list(ld.nodes)}, "
                  f"{len(ld.frames)} frames, {ld.bits_per_cycle} bits/cycle, "
                  f"{ld.time_per_cycle_s * 1e6:.1f} us/cycle, load {ld.load * 100:.1f} % "
                  f"(heartbeats {ld.heartbeat_load * 100:.2f} %), fastest period "
                  + (f"{ld.fastest_period_s * 1e3:.3f} ms" if math.isfinite(ld.fastest_period_s) else "none"))
    if refusal:
        print(f"bus-info: start-up would refuse: {refusal}", file=sys.stderr)
        return 2
    return 0
