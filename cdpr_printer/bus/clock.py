"""One clock for the streaming loop, the simulated drives and the host.

`RealClock` is wall time on hardware; `VirtualClock` is simulated time that only moves when the cycle loop
says so, so that a run on the simulated bus is deterministic and goes as fast as the CPU allows, through the
same code path: the loop calls `sleep_until(t_next)` and `now()` and never asks which clock it has.

    clock.now() -> float                  seconds, monotonic, arbitrary origin
    clock.sleep_until(t_s) -> None        block until now() >= t_s (a virtual clock jumps there)
    clock.is_virtual -> bool              True when time is simulated (then nothing may wait on wall time)
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    is_virtual: bool

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class RealClock:
    """Monotonic wall time. `sleep_until` sleeps coarsely, then spins the last `spin_s` for accuracy.

    Measured here (tools/bench_bus.py, 4 ms, 60 s): `time.sleep` alone wakes a median 106 µs late (p90
    153 µs); spinning the last 0.2 ms brings that to 0.8 µs (p90 2.4 µs) for about 100 µs of CPU per cycle,
    where spinning 0.5 ms cost 390 µs for no better timing. The spin holds the GIL for at most that long."""

    is_virtual = False

    def __init__(self, spin_s: float = 0.0002):
        self.spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t_s:
            pass


class VirtualClock:
    """Simulated time in seconds, starting at `start_s`; advanced only by `sleep_until` and `advance`."""

    is_virtual = True

    def __init__(self, start_s: float = 0.0):
        self._t = float(start_s)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t_s: float) -> None:
        if t_s > self._t:
            self._t = float(t_s)

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"a virtual clock cannot go back ({dt_s} s)")
        self._t += dt_s
