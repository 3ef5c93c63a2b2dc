"""One control period of the master, shared by both execution models (bus/streaming.py).

    CycleCore(bus_cfg: Bus, clock: Clock, transport: Transport, limits: Limits, counts_per_rad (n,),
              torque_scale (n,), record_lateness=False)
        .buffer: SetpointBuffer          the look-ahead of rows (K, n) rad, emptied by a stop
        .next_slot() -> late_s           wait for the next period on the clock; the master's heartbeat
        .send_cyclic() -> None           every RPDO of every channel, then each channel's SYNC; transport.exchange()
        .send_heartbeat() -> None        the master's heartbeat on every channel
        .snapshot(late_s, targets_rad (n,) | None) -> Snapshot   what supervision judges (bus/supervision.py)
        .cycle_once(targets_rad (n,))    supervise, then write the targets; raises the DriveFault of a stop
        .stop(problem: Problem) -> DriveFault   quick stop on every axis in this cycle, then nothing more
        .feedback -> Feedback            the last SYNC's answer, in rad and N·m
        .answer() -> (pos, torque, sw (n,) raw, answered (n,) bool)   the feedback now, copied
        .where(i) -> "node 3 (cable3)"; .run_time() -> s for reports
        .overruns, .max_lateness_s, .lateness_s   how well the period was kept (lateness > period / 4 overruns)
The raw feedback arrays (`sw`, `pos`, `torque` (n,) int64, `rx_count`) are written by the channels' frame
handlers (TPDO slots), `last_heartbeat` and `emcy` by the master's canopen callbacks.
Supervision runs at the start of every cycle on what has arrived since the previous SYNC, so a fault seen in
cycle k is answered by quick-stop RPDOs to every axis followed by one SYNC per channel in cycle k.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cdpr_printer.bus.buffer import Feedback, SetpointBuffer
from cdpr_printer.bus.cia402 import Controlword
from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.od import HEARTBEAT_COB_BASE, NMT_OPERATIONAL
from cdpr_printer.bus.supervision import Limits, Problem, Snapshot, supervise
from cdpr_printer.config.machine import Bus
from cdpr_printer.errors import DriveFault

if TYPE_CHECKING:
    from cdpr_printer.bus.clock import Clock
    from cdpr_printer.bus.transport import Channel, Transport


class CycleCore:
    """The state of the cyclic exchange and the work of one period; see the module docstring."""

    def __init__(self, bus_cfg: Bus, clock: Clock, transport: Transport, limits: Limits,
                 counts_per_rad: np.ndarray, torque_scale: np.ndarray, record_lateness: bool = False):
        n = len(bus_cfg.axes)
        self.cfg = bus_cfg
        self.n = n
        self.clock = clock
        self.transport = transport
        self.limits = limits
        self.period_s = bus_cfg.period_s
        self.axes = bus_cfg.axes
        self.node_ids = tuple(a.node_id for a in bus_cfg.axes)
        self.counts_per_rad = counts_per_rad
        self.torque_scale = torque_scale
        self.channels: list[Channel] = []
        self.buffer = SetpointBuffer(n)  # the look-ahead of setpoint rows; a stop empties it
        # raw feedback, written by the frame handlers
        self.sw = np.zeros(n, dtype=np.int64)
        self.pos = np.zeros(n, dtype=np.int64)
        self.torque = np.zeros(n, dtype=np.int64)
        self.rx_count = np.zeros(n, dtype=np.int64)
        self.rx_seen = np.zeros(n, dtype=np.int64)
        self.rx_missed = np.zeros(n, dtype=np.int64)  # SYNCs sent minus TPDOs received, per node
        self.syncs_sent = 0  # since NMT start: each synchronous TPDO answers one SYNC
        self.last_heartbeat = np.full(n, -np.inf)
        self.booted = np.zeros(n, dtype=bool)
        self.emcy: list[tuple[int, int, str, float]] = []  # (axis, code, text, time_s)
        # the period grid
        self.cycle = 0
        self.sync_cycle = 0
        self.sync_time = 0.0
        self.sync_pending = False
        self.t0 = clock.now()
        self.t_origin = 0.0 if clock.is_virtual else self.t0
        self.idle = True
        self.streaming = False
        self.fault: DriveFault | None = None
        # what goes out
        self.targets_last = np.zeros(n)
        self.targets_prev = np.zeros(n)
        self.cw = [int(Controlword.SHUTDOWN)] * n
        self.counts_out = [0] * n
        self.vff_out = [0] * n
        self.pdo_feedforward = bus_cfg.velocity_feedforward == "pdo"
        self.heartbeat_frame = Frame(arbitration_id=HEARTBEAT_COB_BASE + bus_cfg.master_node_id,
                                     data=bytes([NMT_OPERATIONAL]), is_extended_id=False)
        self.next_heartbeat_s = -math.inf
        # the threaded streamer records each row with the answer to its SYNC, taken before the next goes out
        self.capture_answer = False
        self.last_answer: tuple | None = None
        # how well the period is kept
        self.overruns = 0
        self.max_lateness_s = 0.0
        self.record_lateness = record_lateness
        self.lateness_s: list[float] = []

    def run_time(self) -> float:
        """Time for reports: the virtual clock's own, or seconds since open() on the real clock."""
        return self.clock.now() - self.t_origin

    def where(self, i: int) -> str:
        return f"node {self.node_ids[i]} ({self.axes[i].axis})"

    def next_slot(self) -> float:
        """Wait for the next period; returns its lateness in s (0 on a virtual clock)."""
        k = self.cycle + 1
        clock = self.clock
        if self.idle:
            # A new stream continues the period grid when it follows on in time (back-to-back blocks), so
            # no SYNC comes early; after a real pause it starts a new grid one period from now.
            self.idle = False
            if clock.now() > self.t0 + (k + 1) * self.period_s:
                self.t0 = clock.now() - (k - 1) * self.period_s
        t_k = self.t0 + k * self.period_s
        clock.sleep_until(t_k)
        now = clock.now()
        late = now - t_k
        self.cycle = k
        if now >= self.next_heartbeat_s:
            self.next_heartbeat_s = max(self.next_heartbeat_s + self.cfg.heartbeat_period_s, now)
            self.send_heartbeat()
        if late > self.max_lateness_s:
            self.max_lateness_s = late
        if late > 0.25 * self.period_s:
            self.overruns += 1
        if self.record_lateness:
            self.lateness_s.append(late)
        return late

    def send_heartbeat(self) -> None:
        for ch in self.channels:
            ch.bus.send(self.heartbeat_frame)

    def send_cyclic(self) -> None:
        """Every RPDO of every channel, then each channel's SYNC; then let the transport bring the answers."""
        cw, counts, vff = self.cw, self.counts_out, self.vff_out
        for ch in self.channels:
            send = ch.bus.send
            for i, msg, st, keys in ch.rpdos:
                if len(keys) == 2:
                    st.pack_into(msg.data, 0, cw[i], counts[i])
                else:
                    values = {0x6040: cw[i], 0x607A: counts[i], 0x60B1: vff[i]}
                    st.pack_into(msg.data, 0, *(values[k] for k in keys))
                send(msg)
            send(ch.sync)
        self.syncs_sent += 1
        self.sync_cycle = self.cycle
        self.sync_time = self.clock.now()
        self.sync_pending = True
        self.transport.exchange()

    def snapshot(self, late_s: float, targets_rad: np.ndarray | None) -> Snapshot:
        """What supervision judges this cycle; takes in the TPDO count of the last SYNC once."""
        new_sync = self.sync_pending
        if new_sync:
            # how many SYNCs each node's answers lag behind (0: the last SYNC is answered)
            self.rx_missed = self.syncs_sent - self.rx_count
            self.rx_seen[:] = self.rx_count
            self.sync_pending = False
        return Snapshot(self.cycle, self.clock.now(), late_s, self.node_ids, self.sw, self.pos / self.counts_per_rad,
                        self.targets_prev, self.rx_missed, new_sync, self.sync_cycle, self.last_heartbeat,
                        self.emcy, self.targets_last, targets_rad)

    def cycle_once(self, targets_rad: np.ndarray) -> None:
        """One period with these targets (n,) rad: wait, supervise, send; raises the DriveFault of a stop."""
        if self.fault is not None:
            raise self.fault
        if not self.streaming:
            raise DriveFault("the drives are not enabled: call start() first")
        late = self.next_slot()
        problem = supervise(self.snapshot(late, targets_rad), self.limits)
        if problem is not None:
            raise self.stop(problem)
        if self.capture_answer:  # the answer to the previous SYNC, before this cycle's TPDOs start coming in
            self.last_answer = (self.pos.copy(), self.torque.copy(), self.sw.copy(), self.rx_missed == 0)
        counts = np.rint(targets_rad * self.counts_per_rad).astype(np.int64)
        self.counts_out = counts.tolist()
        if self.pdo_feedforward:
            v = (targets_rad - self.targets_last) / self.period_s
            self.vff_out = np.rint(v * self.counts_per_rad).astype(np.int64).tolist()
        self.targets_prev = self.targets_last
        self.targets_last = targets_rad
        self.send_cyclic()

    def answer(self) -> tuple:
        """(pos, torque, sw) raw (n,) and answered (n,) bool: the feedback as it stands, for a row cut by a stop."""
        return self.pos.copy(), self.torque.copy(), self.sw.copy(), (self.syncs_sent - self.rx_count) == 0

    def stop(self, problem: Problem) -> DriveFault:
        """Quick stop on every axis in this cycle (RPDOs then SYNC per channel), then send nothing more."""
        k, now = self.cycle, self.run_time()
        self.cw = [int(Controlword.QUICK_STOP)] * self.n
        self.counts_out = np.rint(self.targets_last * self.counts_per_rad).astype(np.int64).tolist()
        self.vff_out = [0] * self.n
        try:
            self.send_cyclic()
        finally:
            self.streaming = False
            self.buffer.clear()
            i = problem.axis
            who = self.where(i) if i is not None else "host"
            self.fault = DriveFault(
                f"{who}: {problem.text} at cycle {k} (t = {now:.4f} s); quick stop sent to all {self.n} axes in "
                f"cycle {k}, no further targets", node=problem.node, cycle=k, time_s=now, code=problem.code)
        return self.fault

    @property
    def feedback(self) -> Feedback:
        return Feedback(self.sync_cycle, self.sync_time, self.pos / self.counts_per_rad,
                        self.torque * self.torque_scale, self.sw.copy())
