"""Benchmark of the drive layer on python-can's virtual bus: 9 simulated CiA-402 drives and the master.

    python tools/bench_bus.py [--cycles 5000] [--nodes 9] [--period 0.004]
        virtual clock, as fast as the CPU allows: cycles/s, and CPU per cycle split into host (master)
        and simulated drives
    python tools/bench_bus.py --realtime 600 --period 0.004 [--sim-process] [--fifo]   (and 0.002)
        real clock, the cycle loop in its own thread as on hardware: overruns (lateness > period / 4),
        lateness percentiles and late TPDOs over that many seconds; --sim-process puts the simulated drives
        in their own process behind the socketcand hub (the hardware path end to end)
    python tools/bench_bus.py --realtime 60 --baseline
        a bare Python loop that only sleeps to the same grid: what the machine allows at all
Budget note: 9 nodes at 2 ms need more than one classic 1 Mbit/s channel; the bench then uses a CAN FD
channel at 1/5 Mbit/s (the virtual bus does not care, the budget does).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from dataclasses import replace

import numpy as np

from cdpr_printer.bus.budget import bus_loads
from cdpr_printer.bus.clock import RealClock, VirtualClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.machine import Bus, BusChannel, DriveAxis, Motor, Servo
from cdpr_printer.errors import DriveFault
from cdpr_printer.sim.drives import SimulatedDrives
from cdpr_printer.sim.process import SimulatedDrivesProcess

MOTOR = Motor(torque_max_nm=6.0, speed_max_rad_s=100 * 2 * np.pi / 60, peak_torque_nm=18.0,
              current_at_torque_max_a=5.6, rotor_inertia_kg_m2=4.4e-4)
SERVO = Servo(kp_per_s=33.33, kv_a_per_rad_s=0.480, tv_s=1e-3, ki_v_per_a=40.6, ti_s=0.8e-3)


def make_bus(n: int, period_s: float) -> Bus:
    ch = BusChannel(name="can0", interface="virtual", channel="bench", bitrate=1_000_000, fd=False,
                    data_bitrate=0)
    names = [f"cable{k}" for k in range(1, 9)] + ["extruder"] + [f"axis{k}" for k in range(10, 64)]
    axes = tuple(DriveAxis(axis=names[k], node_id=k + 1, channel="can0", counts_per_rev=2**20, direction=1)
                 for k in range(n))
    bus = Bus(period_s=period_s, channels=(ch,), axes=axes, load_ceiling=0.8,
              velocity_feedforward="interpolator", following_error_window_rad=0.05, heartbeat_period_s=0.1,
              heartbeat_timeout_s=0.25, sdo_timeout_s=0.5, state_timeout_s=2.0, simulated=True,
              sim_process=False)
    if bus_loads(bus)[0].load > bus.load_ceiling:
        bus = replace(bus, channels=(replace(ch, fd=True, data_bitrate=5_000_000),))
    return bus


class TimedPeer:
    """The simulated drives as the master's in-process peer, with the CPU time of their process() summed."""

    def __init__(self, sim: SimulatedDrives):
        self.sim = sim
        self.time_s = 0.0

    def channel_id(self, name: str) -> str:
        return self.sim.channel_id(name)

    def process(self) -> None:
        t = time.perf_counter()
        self.sim.process()
        self.time_s += time.perf_counter() - t


def block(start: np.ndarray, k0: int, k: int, period_s: float) -> np.ndarray:
    t = (np.arange(k0, k0 + k)[:, None] + 1) * period_s
    return start + 0.5 * (1 - np.cos(2.0 * t))  # 1 rad/s peak


def run_virtual(n: int, period_s: float, cycles: int) -> dict:
    bus = make_bus(n, period_s)
    clock = VirtualClock()
    sim = SimulatedDrives(bus, MOTOR, SERVO, clock)
    peer = TimedPeer(sim)
    master = DriveBus.open(bus, clock, peer, motor=MOTOR)
    try:
        master.start()
        start = master.feedback.position_rad
        master.stream(block(start, 0, 200, period_s))  # warm-up
        sim_before = peer.time_s
        wall, cpu = time.perf_counter(), time.process_time()
        master.stream(block(start, 200, cycles, period_s))
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        sim_s = peer.time_s - sim_before
        return {
            "mode": "virtual clock, host + simulated drives in one process",
            "nodes": n, "period_ms": period_s * 1e3, "cycles": cycles,
            "cycles_per_s": round(cycles / wall, 1),
            "real_time_factor": round(cycles * period_s / wall, 2),
            "cpu_per_cycle_us": round(cpu / cycles * 1e6, 1),
            "host_per_cycle_us": round((wall - sim_s) / cycles * 1e6, 1),
            "sim_drives_per_cycle_us": round(sim_s / cycles * 1e6, 1),
            "host_only_cycles_per_s": round(cycles / (wall - sim_s), 1),
        }
    finally:
        master.close()
        sim.close()


def rest_to_rest(start: np.ndarray, cycles: int, period_s: float) -> np.ndarray:
    """0.5 (1 − cos ωt) rad on every axis over `cycles`, ω chosen so that it ends at rest (peak ≈ 1 rad/s)."""
    seconds = cycles * period_s
    omega = 2 * np.pi * max(1, round(seconds / np.pi)) / seconds
    t = (np.arange(cycles)[:, None] + 1) * period_s
    return start + 0.5 * (1 - np.cos(omega * t))


def lateness_stats(late_s: np.ndarray, period_s: float) -> dict:
    late = np.asarray(late_s) * 1e6
    over = int(np.count_nonzero(late > period_s * 1e6 / 4))
    return {"cycles": int(late.size), "overruns": over, "overrun_rate": over / max(late.size, 1),
            "lateness_us": {f"p{p}": round(float(np.percentile(late, p)), 1)
                            for p in (50, 90, 99, 99.9, 99.99)} | {"max": round(float(late.max()), 1)}}


def run_realtime(n: int, period_s: float, seconds: float, process: bool) -> dict:
    """The hardware path: the cycle loop in its own thread on the real clock, blocks queued ahead as the
    host does. Lateness, late TPDOs and heartbeat gaps are measured, not stopped on (limits of 10 s); if
    the run stops anyway (a drive fault), the figures so far are reported with the reason."""
    bus = replace(make_bus(n, period_s), max_lateness_s=10.0, missed_tpdo_limit=1000, heartbeat_timeout_s=10.0)
    clock = RealClock()
    if process:
        sim = SimulatedDrivesProcess(bus, MOTOR, SERVO)
        master = DriveBus.open(bus, clock, None, motor=MOTOR, record_lateness=True, bus_factory=sim.bus_factory)
    else:
        sim = SimulatedDrives(bus, MOTOR, SERVO, clock)
        master = DriveBus.open(bus, clock, sim, motor=MOTOR, record_lateness=True)
    try:
        master.start()
        start = master.feedback.position_rad
        cycles = int(seconds / period_s)
        motion = rest_to_rest(start, cycles, period_s)
        master.lateness_s.clear()
        master.overruns = 0
        cpu = time.process_time()
        stopped = None
        try:
            for k in range(0, cycles, 250):
                master.submit(motion[k:k + 250], k)
            master.drain()
        except DriveFault as e:
            stopped = str(e)
        cpu = time.process_time() - cpu
        done = master.take_completed()
        stale = sum(int((~res.fresh()).any(axis=1).sum()) for _, res in done)
        rows = sum(len(res.cycle) for _, res in done)
        where = "simulated drives in a separate process over socketcand" if process else \
            "simulated drives in the same process"
        return {"mode": f"real clock, cycle loop in its own thread, {where}", "nodes": n,
                "period_ms": period_s * 1e3} | lateness_stats(master.lateness_s, period_s) | {
                "rows_with_a_late_tpdo": stale, "rows": rows,
                "process_cpu_per_cycle_us": round(cpu / max(rows, 1) * 1e6, 1), "stopped": stopped}
    finally:
        master.close()
        sim.close()


def run_baseline(period_s: float, seconds: float) -> dict:
    """What the machine itself allows: a bare loop that only sleeps to the same grid (no CAN, no numpy)."""
    clock = RealClock()
    cycles = int(seconds / period_s)
    late = np.zeros(cycles)
    t0 = clock.now() + period_s
    for k in range(cycles):
        t_k = t0 + k * period_s
        clock.sleep_until(t_k)
        late[k] = clock.now() - t_k
    return {"mode": "baseline: a bare Python loop sleeping to the period grid", "period_ms": period_s * 1e3} | \
        lateness_stats(late, period_s)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=9)
    ap.add_argument("--period", type=float, default=0.004, help="control period in s")
    ap.add_argument("--cycles", type=int, default=5000, help="cycles for the virtual-clock run")
    ap.add_argument("--realtime", type=float, metavar="SECONDS", help="real-time run of this length instead")
    ap.add_argument("--sim-process", action="store_true",
                    help="real-time run with the simulated drives in their own process (over socketcand)")
    ap.add_argument("--baseline", action="store_true",
                    help="real-time run of a bare sleep loop instead: what this machine allows at all")
    ap.add_argument("--fifo", action="store_true",
                    help="real-time run under SCHED_FIFO priority 50 with the garbage collector frozen")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.realtime and args.fifo:
        gc.collect()
        gc.freeze()
        gc.disable()
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    if args.realtime and args.baseline:
        result = run_baseline(args.period, args.realtime)
    elif args.realtime:
        result = run_realtime(args.nodes, args.period, args.realtime, args.sim_process)
    else:
        result = run_virtual(args.nodes, args.period, args.cycles)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>26}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
