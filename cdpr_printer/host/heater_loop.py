"""The heaters' control loop: one fixed-rate step, from the host's start-up to its close, whatever the motion does.

    heater_loop(heaters, clock, realtime, *, on_fault, stopped, on_stop) -> HeaterLoop   the one this host needs
    HeaterLoop (the interface)
        .start() ; .close()          begin stepping / stop stepping with every heater off
        .sync()                      in the host's thread, where its clock moves and before it reads or sets a
                                     heater: catch up with a virtual clock; raise (once) a fault the loop found
        .now() -> float              the loop's time of its last step, s (what set_target's runaway watch uses)
        .steps -> int                steps taken so far
        .wait_until(pred, timeout_s) -> bool    pred() after each step until it holds (wall time; an event wait)
    WallHeaterLoop(heaters, period_s, *, on_fault, stopped, on_stop)    a daemon thread on time.monotonic()
    VirtualHeaterLoop(heaters, clock, period_s, *, stopped, on_stop)    steps at t0 + k·period_s, by sync()

The step (`HeaterLoop._step`, shared by both) holds the heaters' lock: every heater is read, protected,
controlled and given its power (`Heaters.step`), and a stop of the drives (`stopped()`) that it had not
seen before switches every heater off first (`on_stop`, default `Heaters.all_off`), so a drive fault turns
the power to 0 within one period even when the host is idle. On wall time a fault found by the thread has
switched every heater off before `on_fault` (the host's `request_stop`) is called; it is raised in the
host's thread at its next `sync` as well, so a wait or a stream ends in the coordinated stop. On the
virtual clock (print --fast, tests) there is no thread: the heaters advance exactly with virtual time, the
same whenever `sync` is called, and a fault is raised by the `sync` that steps into it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from cdpr_printer.bus.clock import Clock
from cdpr_printer.host.heaters import HeaterFault, Heaters
from cdpr_printer.host.runlog import LOG

# 10 Hz: the thermal time constants are tens of seconds (hotend 64 s, bed 190 s with machine.cfg), and a
# target of 0 or a stop switches the power off at once, not at the next step
HEATER_PERIOD_S = 0.1


class HeaterLoop:
    """The shared part: the step, its count and its condition. See the module docstring."""

    def __init__(self, heaters: Heaters, period_s: float, stopped: Callable[[], bool] | None,
                 on_stop: Callable[[], None] | None):
        if not period_s > 0:
            raise ValueError(f"heater loop period {period_s!r} s must be positive")
        self.heaters = heaters
        self.period_s = float(period_s)
        self._stopped = stopped or (lambda: False)
        self._on_stop = on_stop or heaters.all_off
        self._was_stopped = False
        self._stepped = threading.Condition(heaters.lock)
        self._t = 0.0
        self.steps = 0

    def now(self) -> float:
        return self._t

    def _step(self, dt_s: float, now_s: float) -> None:
        """One control step at now_s, dt_s after the previous one (raises HeaterFault, every heater off)."""
        with self._stepped:
            self._t = now_s
            stopped = bool(self._stopped())
            if stopped and not self._was_stopped:
                self._on_stop()  # a drive fault or a quick stop the host has not handled yet
            self._was_stopped = stopped
            try:
                self.heaters.step(dt_s, now_s)
            finally:
                self.steps += 1
                self._stepped.notify_all()

    def start(self) -> None:
        pass

    def close(self) -> None:
        with self.heaters.lock:
            self.heaters.all_off()

    def sync(self) -> None:
        raise NotImplementedError

    def wait_until(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        raise NotImplementedError


class WallHeaterLoop(HeaterLoop):
    """The loop in a daemon thread, every period_s of wall time (a real clock, or a virtual one paced to
    the wall clock: console, serve)."""

    def __init__(self, heaters: Heaters, period_s: float = HEATER_PERIOD_S, *,
                 on_fault: Callable[[str], None] | None = None, stopped: Callable[[], bool] | None = None,
                 on_stop: Callable[[], None] | None = None):
        super().__init__(heaters, period_s, stopped, on_stop)
        self._on_fault = on_fault or (lambda message: None)
        self._pending: HeaterFault | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._t = time.monotonic()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._closing.clear()
        self._thread = threading.Thread(target=self._run, name="heater loop", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        self._thread = None
        super().close()

    def _run(self) -> None:
        last = time.monotonic()
        t_next = last + self.period_s
        while not self._closing.wait(max(0.0, t_next - time.monotonic())):
            now = time.monotonic()
            try:
                self._step(now - last, now)
            except HeaterFault as e:
                self._pending = e
                LOG.error("heater fault: %s", e)
                self._on_fault(str(e))
            except Exception:  # a bug must not leave the heaters without control
                LOG.exception("heater loop")
                with self.heaters.lock:
                    self.heaters.all_off()
                self._on_fault("heater loop failed (see the run log); heaters off")
            last = now
            t_next += self.period_s
            if t_next < now:  # stalled for more than a period: go on from now, no burst of catch-up steps
                t_next = now + self.period_s

    def sync(self) -> None:
        e, self._pending = self._pending, None
        if e is not None:
            raise e

    def wait_until(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        with self._stepped:
            return self._stepped.wait_for(pred, timeout_s)


class VirtualHeaterLoop(HeaterLoop):
    """The loop on a virtual clock: a step at every clock.now() = t0 + k·period_s, taken by `sync`."""

    def __init__(self, heaters: Heaters, clock: Clock, period_s: float = HEATER_PERIOD_S, *,
                 stopped: Callable[[], bool] | None = None, on_stop: Callable[[], None] | None = None):
        super().__init__(heaters, period_s, stopped, on_stop)
        self.clock = clock
        self._t0 = clock.now()
        self._t = self._t0
        self._k = 0

    def sync(self) -> None:
        with self._stepped:
            now = self.clock.now()
            while True:
                t = self._t0 + (self._k + 1) * self.period_s
                if t > now + 1e-9:
                    return
                self._k += 1
                self._step(self.period_s, t)

    def wait_until(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Nothing else steps a virtual loop: pred() as of the host's clock now."""
        self.sync()
        with self._stepped:
            return bool(pred())


def heater_loop(heaters: Heaters, clock: Clock, realtime: bool, *, on_fault: Callable[[str], None],
                stopped: Callable[[], bool], on_stop: Callable[[], None] | None = None,
                period_s: float = HEATER_PERIOD_S) -> HeaterLoop:
    """The loop a host needs: on wall time (a real clock, or a virtual one paced by `realtime`) a thread,
    else one that follows the virtual clock."""
    if realtime or not clock.is_virtual:
        return WallHeaterLoop(heaters, period_s, on_fault=on_fault, stopped=stopped, on_stop=on_stop)
    return VirtualHeaterLoop(heaters, clock, period_s, stopped=stopped, on_stop=on_stop)
