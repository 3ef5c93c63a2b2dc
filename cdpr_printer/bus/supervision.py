"""Supervision of the drives: pure functions from what the master knows at the start of a cycle to a problem.

    Limits.from_bus(bus_cfg: Bus, max_step_rad (n,), lateness_limit_s=None) -> Limits
    Snapshot(cycle, now_s, late_s, node_ids, statusword (n,) int, position_rad (n,), target_prev_rad (n,),
             missed (n,) int, new_sync, sync_cycle, last_heartbeat_s (n,), emcy [(axis, code, text, time_s)],
             target_last_rad (n,), target_rad (n,) | None)
    supervise(snapshot, limits) -> Problem | None     the first problem, in the order below
    underrun(target_last_rad (n,), target_prev_rad (n,), limits, cycle, node_ids) -> Problem | None
    host_stop(text, cycle) -> Problem                 a stop the host asked for (operator, cycle-loop error)
    Screen(limits, counts_per_rad (n,))               supervise's plain-Python pre-check for the cycle path:
        .clear(late_s, emcy, answered, statusword [n], position_counts [n], target_prev_counts [n], now_s,
               last_heartbeat_s [n]) -> bool          True only where supervise would find no problem
        .steps_ok(target_rad (n,), target_last_rad (n,)) -> bool   no target jump (NaN is one)
    Problem(kind: ProblemKind, axis: int | None, node: int | None, value, limit, cycle, code, text)
Angles in rad, times in s. `axis` indexes Bus.axes; axis and node are None when the host is the problem.

The order is the order of urgency and of evidence: a late host first (nothing else was sampled in time), a
drive's own EMCY (it says why), a TPDO that did not answer its SYNC (the rest of that node's feedback is
stale), the statusword, the following error (only judged on nodes whose answer is fresh), a lost
heartbeat, and last the targets about to be sent (a jump above what the motor can do in one period, or
NaN). An underrun, the look-ahead buffer run dry while an axis still moves, is judged by the cycle thread
when it finds the buffer empty.

`Screen` is what the cycle path runs first, every cycle: a dozen numpy calls on 9 values cost more than the
same tests in plain Python on the raw feedback (counts, lists), so the cycle path asks the screen, and only
when it does not pass builds the `Snapshot` and lets `supervise` decide and word the problem. The screen
never passes what supervise would stop on: it compares the following error in counts with a margin of
1e-9 of the window (a case that close goes to supervise), and it wants every node to have answered.
"""

from __future__ import annotations

import enum
import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cdpr_printer.bus import cia402
from cdpr_printer.config.machine import Bus

_SW_STATE_MASK = 0x6F  # statusword bits 0-3, 5, 6: the CiA-402 state coding
_SW_OPERATION_ENABLED = 0x27


class ProblemKind(enum.Enum):
    LATE_HOST = "late host"
    EMCY = "EMCY"
    MISSED_TPDO = "missed TPDO"
    STATUSWORD = "statusword"
    FOLLOWING_ERROR = "following error"
    HEARTBEAT_LOST = "heartbeat lost"
    TARGET_JUMP = "target jump"
    UNDERRUN = "setpoint underrun"
    HOST_STOP = "host stop"


@dataclass(frozen=True)
class Problem:
    """Why the master stops every axis, with the measured value and the limit it broke."""

    kind: ProblemKind
    axis: int | None  # index into Bus.axes; None: the host
    node: int | None  # CANopen node id of that axis
    value: float  # lateness s, EMCY code, statusword, missed SYNCs, error rad, silence s, step rad, speed rad/s
    limit: float | None
    cycle: int
    text: str  # for a person: what happened, with value and limit
    code: int | None = None  # the EMCY code, for DriveFault.code


@dataclass(frozen=True)
class Limits:
    """What supervision allows, from the bus configuration and the motors."""

    lateness_limit_s: float
    missed_tpdo_limit: int
    following_error_window_rad: float
    heartbeat_period_s: float  # 0: the drives send no heartbeat, none is watched
    heartbeat_timeout_s: float
    max_step_rad: np.ndarray  # (n,) one period at the motor's top speed, with 5 % margin
    underrun_speed_rad_s: np.ndarray  # (n,) an empty buffer above this speed is an underrun
    period_s: float

    @classmethod
    def from_bus(cls, bus_cfg: Bus, max_speed_rad_s: np.ndarray, lateness_limit_s: float | None = None) -> Limits:
        """max_speed_rad_s (n,): each axis's top speed (np.inf: no jump check)."""
        max_speed = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=float), (len(bus_cfg.axes),))
        return cls(lateness_limit_s=bus_cfg.lateness_limit_s if lateness_limit_s is None else lateness_limit_s,
                   missed_tpdo_limit=bus_cfg.missed_tpdo_limit,
                   following_error_window_rad=bus_cfg.following_error_window_rad,
                   heartbeat_period_s=bus_cfg.heartbeat_period_s, heartbeat_timeout_s=bus_cfg.heartbeat_timeout_s,
                   max_step_rad=max_speed * bus_cfg.period_s * 1.05, underrun_speed_rad_s=0.02 * max_speed,
                   period_s=bus_cfg.period_s)


@dataclass(slots=True)  # not frozen: built every cycle, and a frozen __init__ costs ~2 µs more
class Snapshot:
    """What the master knows at the start of cycle `cycle`: the feedback that came in since the last SYNC."""

    cycle: int
    now_s: float
    late_s: float  # how late this cycle's slot was
    node_ids: Sequence[int]
    statusword: np.ndarray  # (n,) int
    position_rad: np.ndarray  # (n,)
    target_prev_rad: np.ndarray  # (n,) the targets whose SYNC this position answers
    missed: np.ndarray  # (n,) int: SYNCs sent minus TPDOs received
    new_sync: bool  # a SYNC went out since the last supervision: `missed` is fresh
    sync_cycle: int  # the cycle of that SYNC
    last_heartbeat_s: np.ndarray  # (n,) clock time of each node's last heartbeat
    emcy: Sequence[tuple[int, int, str, float]]  # (axis, code, text, time_s) since the last SYNC
    target_last_rad: np.ndarray  # (n,) the targets sent last cycle
    target_rad: np.ndarray | None = None  # (n,) the targets about to be sent (None: not judged)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def supervise(s: Snapshot, limits: Limits) -> Problem | None:
    """The first problem in `s` (see the module docstring for the order), or None."""
    if s.late_s > limits.lateness_limit_s:
        return Problem(ProblemKind.LATE_HOST, None, None, s.late_s, limits.lateness_limit_s, s.cycle,
                       f"host late by {s.late_s * 1e3:.3f} ms (limit {limits.lateness_limit_s * 1e3:.3f} ms)")
    if s.emcy:
        i, code, desc, _ = s.emcy[0]
        return Problem(ProblemKind.EMCY, i, s.node_ids[i], code, None, s.cycle,
                       f"EMCY 0x{code:04X} ({desc}), statusword 0x{int(s.statusword[i]):04X}", code)
    if s.new_sync:
        over = s.missed > limits.missed_tpdo_limit
        if over.any():
            i = _first(over)
            m = int(s.missed[i])
            text = f"no TPDO answered the SYNC of cycle {s.sync_cycle}" + (
                f" nor the {m - 1} before it (missed_tpdo_limit {limits.missed_tpdo_limit})" if m > 1
                else " (late or missing)")
            return Problem(ProblemKind.MISSED_TPDO, i, s.node_ids[i], m, limits.missed_tpdo_limit, s.cycle, text)
    bad = (s.statusword & _SW_STATE_MASK) != _SW_OPERATION_ENABLED
    if bad.any():
        i = _first(bad)
        sw = int(s.statusword[i])
        state = cia402.state_from_statusword(sw)
        name = state.value if state else "a reserved state"
        return Problem(ProblemKind.STATUSWORD, i, s.node_ids[i], sw, None, s.cycle,
                       f"statusword 0x{sw:04X}: left OPERATION ENABLED for {name}")
    error = s.target_prev_rad - s.position_rad
    window = limits.following_error_window_rad
    # a node whose TPDO is late (within missed_tpdo_limit) has a stale position: not judged this cycle
    over = (np.abs(error) > window) & (s.missed == 0)
    if over.any():
        i = _first(over)
        return Problem(ProblemKind.FOLLOWING_ERROR, i, s.node_ids[i], float(error[i]), window, s.cycle,
                       f"following error {error[i]:+.5f} rad beyond the window {window} rad")
    if limits.heartbeat_period_s > 0:
        silence = s.now_s - s.last_heartbeat_s
        silent = silence > limits.heartbeat_timeout_s
        if silent.any():
            i = _first(silent)
            return Problem(ProblemKind.HEARTBEAT_LOST, i, s.node_ids[i], float(silence[i]),
                           limits.heartbeat_timeout_s, s.cycle,
                           f"heartbeat lost: none for {silence[i]:.3f} s "
                           f"(consumer time {limits.heartbeat_timeout_s} s)")
    if s.target_rad is not None:
        step = np.abs(s.target_rad - s.target_last_rad)
        jump = ~(step <= limits.max_step_rad)  # NaN counts as a jump
        if jump.any():
            i = _first(jump)
            return Problem(ProblemKind.TARGET_JUMP, i, s.node_ids[i], float(step[i]), float(limits.max_step_rad[i]),
                           s.cycle, f"target jump of {step[i]:.5f} rad in one period, above the physical limit "
                                    f"{limits.max_step_rad[i]:.5f} rad")
    return None


def underrun(target_last_rad: np.ndarray, target_prev_rad: np.ndarray, limits: Limits, cycle: int,
             node_ids: Sequence[int]) -> Problem | None:
    """The look-ahead buffer is empty: a problem when an axis still moves faster than limits.underrun_speed_rad_s
    (speed from the last two targets sent); the axis named is the one furthest above its limit."""
    speed = np.abs(target_last_rad - target_prev_rad) / limits.period_s
    if not np.any(speed > limits.underrun_speed_rad_s):
        return None
    i = int(np.argmax(speed - limits.underrun_speed_rad_s))
    return Problem(ProblemKind.UNDERRUN, i, node_ids[i], float(speed[i]), float(limits.underrun_speed_rad_s[i]),
                   cycle, f"setpoint underrun: the look-ahead buffer ran dry while moving at {speed[i]:.3f} rad/s "
                          f"(the host did not keep up)")


class Screen:
    """supervise's plain-Python pre-check on the raw feedback; see the module docstring."""

    def __init__(self, limits: Limits, counts_per_rad: np.ndarray):
        cpr = np.abs(np.asarray(counts_per_rad, dtype=float))
        self.limits = limits
        self.n = len(cpr)
        # |target − counts / cpr| > window  <=>  |target · cpr − counts| > window · |cpr|, less a margin for
        # the rounding of either side: what is within 1e-9 of the window goes to supervise
        self.window_counts = (limits.following_error_window_rad * cpr * (1.0 - 1e-9)).tolist()
        self.window_min = min(self.window_counts)
        self.heartbeat_timeout_s = limits.heartbeat_timeout_s if limits.heartbeat_period_s > 0 else None

    def clear(self, late_s: float, emcy: Sequence, answered: bool, statusword: list[int],
              position_counts: list[int], target_prev_counts: list[float], now_s: float,
              last_heartbeat_s: list[float]) -> bool:
        """True when supervise would find nothing in this cycle's feedback (targets apart: `steps_ok`).

        answered: every node's TPDO answered the last SYNC; target_prev_counts: target_prev_rad · counts_per_rad."""
        if late_s > self.limits.lateness_limit_s or emcy or not answered:
            return False
        sw0 = statusword[0]
        if (sw0 & _SW_STATE_MASK) != _SW_OPERATION_ENABLED:
            return False
        if statusword.count(sw0) != self.n:  # (mostly every drive reports the same statusword)
            for sw in statusword:
                if (sw & _SW_STATE_MASK) != _SW_OPERATION_ENABLED:
                    return False
        # the largest error within the smallest window: every axis is within its own
        if not max(map(abs, map(operator.sub, target_prev_counts, position_counts))) <= self.window_min:
            for t, p, w in zip(target_prev_counts, position_counts, self.window_counts, strict=True):
                if not abs(t - p) <= w:
                    return False
        timeout = self.heartbeat_timeout_s
        return timeout is None or now_s - min(last_heartbeat_s) <= timeout

    def steps_ok(self, target_rad: np.ndarray, target_last_rad: np.ndarray) -> bool:
        """No target jump: every axis's step within limits.max_step_rad (NaN is a jump)."""
        return bool(np.all(np.abs(target_rad - target_last_rad) <= self.limits.max_step_rad))


def host_stop(text: str, cycle: int) -> Problem:
    """A stop the host itself asks for: an operator's stop, a cycle loop that failed."""
    return Problem(ProblemKind.HOST_STOP, None, None, float("nan"), None, cycle, text)
