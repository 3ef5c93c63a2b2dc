"""The two execution models of the master: cycles run by the caller (virtual clock), or by a thread (real clock).

    Streamer (Protocol), what DriveBus delegates to; both implementations run CycleCore.cycle_once per row:
        .threaded -> bool
        .prepare() -> None                           before start-up (the process tuning below)
        .begin() -> None                             after the drives are enabled
        .cycle(row_rad (n,)) -> None                 one period with these targets
        .feed(block_rad (K, n)); .run(max_cycles=None) -> StreamResult   the look-ahead buffer and its consumer
        .stream(block_rad (K, n)) -> StreamResult    feed + run
        .submit(block_rad (K, n), tag); .take_completed(keep=None) -> [(tag, StreamResult)]; .drain()
        .quick_stop(reason) -> DriveFault            every axis stopped in one cycle
        .close() -> None
    InlineStreamer(core)    virtual clock: every call runs its cycles now, on the caller's thread; submit runs
                            the block at once and keeps its result for take_completed
    ThreadedStreamer(core, buffer_time_s)   real clock: the cycle loop runs in its own thread from begin() until
                            close(), every period, without pause. It takes the next row of the look-ahead buffer
                            or, when the buffer is empty, repeats the last targets (drives in CSP expect a SYNC
                            every period); a buffer that runs dry while an axis still moves is an underrun, a
                            coordinated stop. submit() waits while more than buffer_time_s is queued.
While a ThreadedStreamer runs, the process's GIL switch interval is at most a tenth of the period and the
objects that existed at begin() are frozen out of the garbage collector; both are shared by every running
streamer in the process (a count) and restored when the last one closes.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np

from cdpr_printer.bus.buffer import BlockRecorder, StreamResult, concat_results
from cdpr_printer.bus.cycle import CycleCore
from cdpr_printer.bus.supervision import Problem, host_stop, underrun
from cdpr_printer.errors import DriveFault

LOG = logging.getLogger(__name__)


class Streamer(Protocol):
    threaded: bool

    def prepare(self) -> None: ...

    def begin(self) -> None: ...

    def cycle(self, row_rad: np.ndarray) -> None: ...

    def feed(self, block_rad: np.ndarray) -> None: ...

    def run(self, max_cycles: int | None = None) -> StreamResult: ...

    def stream(self, block_rad: np.ndarray) -> StreamResult: ...

    def submit(self, block_rad: np.ndarray, tag: object = None) -> None: ...

    def take_completed(self, keep: Callable[[object], bool] | None = None) -> list[tuple[object, StreamResult]]: ...

    def drain(self) -> None: ...

    def quick_stop(self, reason: str) -> DriveFault: ...

    def close(self) -> None: ...


def _take(completed: deque, keep) -> tuple[list, deque]:
    out, left = [], deque()
    while completed:
        item = completed.popleft()
        (left if keep is not None and keep(item[0]) else out).append(item)
    return out, left


class InlineStreamer:
    """Cycles on the caller's thread (virtual clock); see the module docstring."""

    threaded = False

    def __init__(self, core: CycleCore):
        self.core = core
        self._completed: deque[tuple[object, StreamResult]] = deque()

    def prepare(self) -> None:
        """Nothing to tune on a virtual clock."""

    def begin(self) -> None:
        """Nothing runs between calls on a virtual clock."""

    def cycle(self, row_rad: np.ndarray) -> None:
        self.core.cycle_once(row_rad)

    def feed(self, block_rad: np.ndarray) -> None:
        self.core.buffer.push(block_rad)

    def run(self, max_cycles: int | None = None) -> StreamResult:
        core = self.core
        buffer = core.buffer
        k_total = len(buffer) if max_cycles is None else min(max_cycles, len(buffer))
        n = core.n
        # the feedback of each row as lists, made into arrays once at the end
        cycles, times, rows, pos, tq, sw = [], [], [], [], [], []
        cycle_once, pop = core.cycle_once, buffer.pop_tagged
        try:
            for _ in range(k_total):
                row, _tag, index, _size, prepared = pop()
                cycle_once(row, prepared, index)
                cycles.append(core.sync_cycle)
                times.append(core.sync_time)
                rows.append(row)
                pos.append(core.pos[:])
                tq.append(core.torque[:])
                sw.append(core.sw[:])
        finally:
            if not len(buffer):
                core.idle = True
        k = len(cycles)
        return StreamResult(np.array(cycles, dtype=np.int64), np.array(times, dtype=float),
                            np.array(rows, dtype=float).reshape(k, n),
                            np.array(pos, dtype=np.int64).reshape(k, n) / core.counts_per_rad,
                            np.array(tq, dtype=np.int64).reshape(k, n) * core.torque_scale,
                            np.array(sw, dtype=np.int64).reshape(k, n))

    def stream(self, block_rad: np.ndarray) -> StreamResult:
        self.feed(block_rad)
        return self.run()

    def submit(self, block_rad: np.ndarray, tag: object = None) -> None:
        self.core.buffer.push(block_rad)
        self._completed.append((tag, self.run()))

    def take_completed(self, keep=None) -> list[tuple[object, StreamResult]]:
        out, self._completed = _take(self._completed, keep)
        return out

    def drain(self) -> None:
        if self.core.fault is not None:
            raise self.core.fault

    def quick_stop(self, reason: str) -> DriveFault:
        core = self.core
        core.next_slot()
        return core.stop(host_stop(reason, core.cycle))

    def close(self) -> None:
        """Nothing to stop."""


# -- process-wide tuning, shared by every running ThreadedStreamer -------------------------------------------
_tuning_lock = threading.Lock()
_tuning_users = 0
_saved_switch_interval: float | None = None


def _acquire_tuning(period_s: float) -> None:
    global _tuning_users, _saved_switch_interval
    with _tuning_lock:
        if _tuning_users == 0:
            _saved_switch_interval = sys.getswitchinterval()
        # the GIL is handed over every 5 ms by default: far too coarse next to a 4 ms period
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.1 * period_s))
        # a full garbage collection of what the host has loaded (numpy, scipy, canopen's dictionaries, the
        # machine model) takes 10-20 ms, several periods, in whichever thread triggers it: what exists now
        # is moved out of the collector's sight, so later collections only scan what the run creates
        gc.collect()
        gc.freeze()
        _tuning_users += 1


def _release_tuning() -> None:
    global _tuning_users, _saved_switch_interval
    with _tuning_lock:
        _tuning_users -= 1
        if _tuning_users == 0:
            sys.setswitchinterval(_saved_switch_interval)
            _saved_switch_interval = None
            gc.unfreeze()


class ThreadedStreamer:
    """The cycle loop in its own thread (real clock); see the module docstring."""

    threaded = True

    def __init__(self, core: CycleCore, buffer_time_s: float):
        self.core = core
        self.queue_rows = max(1, int(round(buffer_time_s / core.period_s)))
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._tuned = False
        self._closing = False
        self._stop_request: str | None = None
        self._open: list[BlockRecorder] = []  # blocks whose rows are not all answered yet
        self._completed: deque[tuple[object, StreamResult]] = deque()

    def prepare(self) -> None:
        # before start-up, not between the enable and the first cycle of the loop: the collection takes
        # 10-100 ms, and drives answered by an in-process peer are only heard while frames are exchanged
        if not self._tuned:
            _acquire_tuning(self.core.period_s)
            self._tuned = True

    def begin(self) -> None:
        self.core.capture_answer = True
        self.prepare()
        self._thread = threading.Thread(target=self._loop, name="cdpr-cycle-loop", daemon=True)
        self._thread.start()

    # -- the caller's side -----------------------------------------------------------------------------------
    def cycle(self, row_rad: np.ndarray) -> None:
        self.stream(row_rad[None, :])

    def feed(self, block_rad: np.ndarray) -> None:
        self.submit(block_rad, None)

    def run(self, max_cycles: int | None = None) -> StreamResult:
        """Wait until what feed() queued has run."""
        if max_cycles is not None:
            raise ValueError("run(max_cycles) needs the virtual clock")
        self.drain()
        return concat_results([r for tag, r in self.take_completed() if tag is None], self.core.n)

    def stream(self, block_rad: np.ndarray) -> StreamResult:
        tag = object()
        self.submit(block_rad, tag)
        self.drain()
        mine = [r for t, r in self.take_completed(keep=lambda t: t is not tag)]
        return concat_results(mine, self.core.n)

    def submit(self, block_rad: np.ndarray, tag: object = None) -> None:
        core = self.core
        with self._cond:
            while len(core.buffer) >= self.queue_rows and self._alive():
                self._cond.wait(0.05)
            if core.fault is not None:
                raise core.fault
            if not self._alive():
                raise DriveFault("the cycle loop is not running: call start() first")
            core.buffer.push(block_rad, tag)
            self._cond.notify_all()

    def take_completed(self, keep=None) -> list[tuple[object, StreamResult]]:
        with self._cond:
            out, self._completed = _take(self._completed, keep)
        return out

    def drain(self) -> None:
        core = self.core
        with self._cond:
            while (len(core.buffer) or self._open) and self._alive():
                self._cond.wait(0.05)
            if core.fault is not None:
                raise core.fault

    def quick_stop(self, reason: str) -> DriveFault:
        core = self.core
        thread = self._thread
        if thread is not None and thread.is_alive():
            wait_s = max(1.0, 10 * core.period_s)
            with self._cond:
                self._stop_request = reason
                self._cond.notify_all()
                self._cond.wait_for(lambda: core.fault is not None or not thread.is_alive(), wait_s)
            if core.fault is not None:
                return core.fault
            if thread.is_alive():
                raise DriveFault(f"host: the cycle loop did not stop within {wait_s} s ({reason})")
        core.next_slot()
        return core.stop(host_stop(reason, core.cycle))

    def close(self) -> None:
        if self._thread is not None:
            with self._cond:
                self._closing = True
                self._cond.notify_all()
            self._thread.join(2.0)
        if self._tuned:
            self._tuned = False
            _release_tuning()

    # -- the cycle thread ------------------------------------------------------------------------------------
    def _alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self.core.fault is None

    def _loop(self) -> None:
        """Cycles until a stop or close(), then the heartbeat alone until close()."""
        self._cycles()
        self._heartbeat_until_closed()

    def _finish(self, rec: BlockRecorder) -> None:
        self._completed.append((rec.tag, rec.result(self.core.counts_per_rad, self.core.torque_scale)))

    def _record(self, rec: BlockRecorder, row, cycle: int, time_s: float) -> None:
        """A row sent last cycle got its answer (the feedback at this cycle's supervision): record it."""
        rec.add(cycle, time_s, row, *self.core.last_answer)
        if rec.k == rec.size:
            with self._cond:
                self._open.remove(rec)
                self._finish(rec)
                self._cond.notify_all()

    def _stop_now(self, sent, problem: Problem) -> None:
        """Stop in the next slot: the row sent last gets the feedback that has come in for it, then the stop."""
        core = self.core
        core.next_slot()
        with self._cond:  # (a re-entrant lock) nobody sees the last row done before the stop
            if sent is not None:
                core.last_answer = core.answer()
                self._record(*sent)
            core.stop(problem)

    def _cycles(self) -> None:
        """Every period: the next queued row (or the last targets again), RPDOs, SYNC. The TPDOs answering
        SYNC k arrive on the receive thread during period k; they are recorded for row k at cycle k + 1."""
        core, cond = self.core, self._cond
        sent = None  # (recorder, row, cycle, time) sent in the previous cycle
        rec = None
        try:
            while True:
                with cond:
                    if self._closing:
                        return
                    reason = self._stop_request
                    item = core.buffer.pop_tagged() if reason is None else None
                    cond.notify_all()
                # a stop goes out in the next slot, cycle + 1
                if reason is not None:
                    self._stop_now(sent, host_stop(reason, core.cycle + 1))
                    return
                if item is None:
                    problem = underrun(core.targets_last, core.targets_prev, core.limits, core.cycle + 1,
                                       core.node_ids)
                    if problem is not None:
                        self._stop_now(sent, problem)
                        return
                    row, prepared, index = core.targets_last, None, 0
                else:
                    row, tag, index, size, prepared = item
                    if index == 0:
                        rec = BlockRecorder(tag, size, core.n)
                        with cond:
                            self._open.append(rec)
                    else:
                        rec = self._open[-1]
                core.cycle_once(row, prepared, index)
                if sent is not None:
                    self._record(*sent)
                sent = None if item is None else (rec, row, core.sync_cycle, core.sync_time)
        except DriveFault:
            pass  # core.fault holds it
        except Exception as e:  # a CAN error, a closed socket: stop what can still be stopped
            if core.fault is None:
                try:
                    core.stop(host_stop(f"cycle loop failed: {type(e).__name__}: {e}", core.cycle))
                except Exception:
                    core.fault = DriveFault(f"host: cycle loop failed at cycle {core.cycle}: {e}; the quick "
                                            f"stop could not be sent", cycle=core.cycle, time_s=core.run_time())
        finally:
            with cond:
                for r in self._open:  # cut short by a stop: what ran, with its feedback
                    self._finish(r)
                self._open.clear()
                cond.notify_all()

    def _heartbeat_until_closed(self) -> None:
        """After a stop the master is still there: its heartbeat goes on until close(), so the drives keep
        holding in QUICK STOP ACTIVE instead of faulting on a lost master after heartbeat_timeout."""
        period = self.core.cfg.heartbeat_period_s
        while True:
            with self._cond:
                if self._closing:
                    return
                self._cond.wait(period)
                if self._closing:
                    return
            try:
                self.core.send_heartbeat()
            except Exception as e:
                # the bus is gone: nothing left to tell the drives, which fault after heartbeat_timeout
                LOG.warning("master heartbeat stopped: %s: %s", type(e).__name__, e)
                return
