"""One control period of the master, shared by both execution models (bus/streaming.py).

    CycleCore(bus_cfg: Bus, clock: Clock, transport: Transport, limits: Limits, counts_per_rad (n,),
              torque_scale (n,), record_lateness=False)
        .buffer: SetpointBuffer          the look-ahead of rows (K, n) rad, emptied by a stop; each block is
                                         prepared once as it is pushed (`prepare`: a `PreparedBlock`)
        .next_slot() -> late_s           wait for the next period on the clock; the master's heartbeat
        .send_cyclic() -> None           every RPDO of every channel, then each channel's SYNC; transport.exchange()
        .send_heartbeat() -> None        the master's heartbeat on every channel
        .snapshot(late_s, targets_rad (n,) | None) -> Snapshot   what supervision judges (bus/supervision.py)
        .cycle_once(targets_rad (n,), prepared=None, index=0)   supervise, then write the targets (row `index`
                                         of a prepared block, or any row); raises the DriveFault of a stop
        .hold_targets(targets_rad (n,))  the targets last sent and the ones before (after the enable)
        .stop(problem: Problem) -> DriveFault   quick stop on every axis in this cycle, then nothing more
        .feedback -> Feedback            the last SYNC's answer, in rad and N·m
        .answer() -> (pos, torque, sw (n,) raw, answered (n,) bool)   the feedback now, copied
        .where(i) -> "node 3 (cable3)"; .run_time() -> s for reports
        .overruns, .max_lateness_s, .lateness_s   how well the period was kept (lateness > period / 4 overruns)
The raw feedback (`sw`, `pos`, `torque`, `rx_count`: lists of n ints, changed in place, never rebound) is
written by the channels' frame handlers (TPDO slots), `last_heartbeat` (list of n s) and `emcy` by the
master's canopen callbacks: plain lists, since a numpy item write costs three times a list's and the frame
handlers write 27 a cycle.
Supervision runs at the start of every cycle on what has arrived since the previous SYNC, so a fault seen in
cycle k is answered by quick-stop RPDOs to every axis followed by one SYNC per channel in cycle k. It runs
as `Screen.clear` on the raw lists first; only a cycle the screen does not pass is judged by `supervise` on
a `Snapshot` (bus/supervision.py). Per block, once, as it is pushed: the targets in counts, the same
scaled without rounding (for the screen's following error), and which rows step from the row before within
the target-jump limit (a row after its own block's previous row needs no jump test).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cdpr_printer.bus.buffer import Feedback, SetpointBuffer
from cdpr_printer.bus.cia402 import Controlword
from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.od import HEARTBEAT_COB_BASE, NMT_OPERATIONAL
from cdpr_printer.bus.supervision import Limits, Problem, Screen, Snapshot, supervise
from cdpr_printer.config.machine import Bus
from cdpr_printer.errors import DriveFault

if TYPE_CHECKING:
    from cdpr_printer.bus.clock import Clock
    from cdpr_printer.bus.transport import Channel, Transport


class PreparedBlock:
    """A setpoint block (K, n) rad as the cycle path uses it, made once per block (see the module docstring).

    counts: K lists of n int, rint(target · counts_per_rad); scaled: K lists of n float, target · counts_per_rad;
    smooth: K bools, row k steps from row k − 1 within max_step_rad on every axis (row 0: False)."""

    __slots__ = ("counts", "scaled", "smooth")

    def __init__(self, block_rad: np.ndarray, counts_per_rad: np.ndarray, max_step_rad: np.ndarray):
        scaled = block_rad * counts_per_rad
        self.counts = np.rint(scaled).astype(np.int64).tolist()
        self.scaled = scaled.tolist()
        steps_ok = (np.abs(np.diff(block_rad, axis=0)) <= max_step_rad).all(axis=1)
        self.smooth = [False] + steps_ok.tolist()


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
        self.buffer = SetpointBuffer(n, self.prepare)  # the look-ahead of setpoint rows; a stop empties it
        self.screen = Screen(limits, counts_per_rad)
        # raw feedback, written by the frame handlers (lists, changed in place)
        self.sw = [0] * n
        self.pos = [0] * n
        self.torque = [0] * n
        self.rx_count = [0] * n
        self.rx_seen = [0] * n  # rx_count when the last SYNC's answers were taken in
        self.syncs_seen = 0  # syncs_sent then
        self.syncs_sent = 0  # since NMT start: each synchronous TPDO answers one SYNC
        self.last_heartbeat = [-math.inf] * n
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
        self._scaled_last = [0.0] * n  # the same · counts_per_rad, lists (the screen's following error)
        self._scaled_prev = [0.0] * n
        self._sent = (None, -1)  # (prepared block, row index) of targets_last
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

    @property
    def rx_missed(self) -> np.ndarray:
        """(n,) int: how many SYNCs each node's answers lagged behind when they were last taken in."""
        return np.array([self.syncs_seen - c for c in self.rx_seen], dtype=np.int64)

    def _take_sync(self) -> bool:
        """Take in the TPDO count of the last SYNC once; True if there was a new SYNC."""
        if not self.sync_pending:
            return False
        self.rx_seen = self.rx_count[:]
        self.syncs_seen = self.syncs_sent
        self.sync_pending = False
        return True

    def prepare(self, block_rad: np.ndarray) -> PreparedBlock:
        """What the cycle path wants of a block, once (the buffer calls it at push)."""
        return PreparedBlock(block_rad, self.counts_per_rad, self.limits.max_step_rad)

    def snapshot(self, late_s: float, targets_rad: np.ndarray | None, new_sync: bool | None = None) -> Snapshot:
        """What supervision judges this cycle; takes in the TPDO count of the last SYNC once (new_sync: it
        was taken in already, and whether it was new)."""
        if new_sync is None:
            new_sync = self._take_sync()
        return Snapshot(self.cycle, self.clock.now(), late_s, self.node_ids, np.array(self.sw, dtype=np.int64),
                        np.array(self.pos, dtype=np.int64) / self.counts_per_rad, self.targets_prev,
                        self.rx_missed, new_sync, self.sync_cycle, np.array(self.last_heartbeat), self.emcy,
                        self.targets_last, targets_rad)

    def hold_targets(self, targets_rad: np.ndarray) -> None:
        """The targets sent last and the ones before them are these (n,) rad (the drives hold there)."""
        self.targets_last = np.array(targets_rad, dtype=float)
        self.targets_prev = self.targets_last.copy()
        self._scaled_last = (self.targets_last * self.counts_per_rad).tolist()
        self._scaled_prev = self._scaled_last
        self._sent = (None, -1)

    def cycle_once(self, targets_rad: np.ndarray, prepared: PreparedBlock | None = None, index: int = 0) -> None:
        """One period with these targets (n,) rad: wait, supervise, send; raises the DriveFault of a stop.
        prepared, index: targets_rad is row `index` of that block (its counts are made already)."""
        if self.fault is not None:
            raise self.fault
        if not self.streaming:
            raise DriveFault("the drives are not enabled: call start() first")
        late = self.next_slot()
        new_sync = self._take_sync()
        syncs, rx_seen = self.syncs_seen, self.rx_seen
        answered = rx_seen.count(syncs) == self.n
        smooth = prepared is not None and prepared.smooth[index] and self._sent[0] is prepared \
            and self._sent[1] == index - 1
        if not (self.screen.clear(late, self.emcy, answered, self.sw, self.pos, self._scaled_prev,
                                  self.clock.now(), self.last_heartbeat)
                and (smooth or self.screen.steps_ok(targets_rad, self.targets_last))):
            problem = supervise(self.snapshot(late, targets_rad, new_sync), self.limits)
            if problem is not None:
                raise self.stop(problem)
        if self.capture_answer:  # the answer to the previous SYNC, before this cycle's TPDOs start coming in
            self.last_answer = (self.pos[:], self.torque[:], self.sw[:], [c == syncs for c in rx_seen])
        if prepared is not None:
            self.counts_out, scaled = prepared.counts[index], prepared.scaled[index]
        else:
            scaled_a = targets_rad * self.counts_per_rad
            self.counts_out, scaled = np.rint(scaled_a).astype(np.int64).tolist(), scaled_a.tolist()
        if self.pdo_feedforward:
            v = (targets_rad - self.targets_last) / self.period_s
            self.vff_out = np.rint(v * self.counts_per_rad).astype(np.int64).tolist()
        self.targets_prev = self.targets_last
        self.targets_last = targets_rad
        self._scaled_prev = self._scaled_last
        self._scaled_last = scaled
        self._sent = (prepared, index)
        self.send_cyclic()

    def answer(self) -> tuple:
        """(pos, torque, sw) raw (n,) and answered (n,) bool: the feedback as it stands, for a row cut by a stop."""
        return (np.array(self.pos, dtype=np.int64), np.array(self.torque, dtype=np.int64),
                np.array(self.sw, dtype=np.int64), np.array([self.syncs_sent == c for c in self.rx_count]))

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
        return Feedback(self.sync_cycle, self.sync_time, np.array(self.pos, dtype=np.int64) / self.counts_per_rad,
                        np.array(self.torque, dtype=np.int64) * self.torque_scale, np.array(self.sw, dtype=np.int64))
