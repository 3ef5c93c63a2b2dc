"""The host's stream: planner blocks through the machine model to the drives, in chunks, and accounted.

    StreamChunk(block: SetpointBlock, start, stop, inverse: InverseResult, targets (K, n_axes) rad)
        the tag of one submitted chunk (rows start..stop of block), handed back with its StreamResult
    Streaming    the Host's part that streams (a mixin: it works on the Host's fields, see `Host`)
        ._on_block(block)        the planner's sink: chunks of at most `chunk` rows (cold extrusion is refused
                                 earlier, when the move is queued: gcode/extrusion.py)
        .hold(seconds, until=None) -> bool   every drive at its last target (heating waits)
        .chunk_observer          optional callable(chunk, result: StreamResult) after each accounted chunk
    Accelerations(period_s).of(block, start, stop) -> (stop − start, 6)   planned platform accelerations
                                                                           (for the inertial wrench)

Per chunk: robot.inverse(poses) (elastic, the exact tension distribution; with `inertial` also the
platform's inertial wrench; evaluated for up to MODEL_CHUNKS chunks of a block at once, since the model
costs 34 µs a pose in batches of 50 and 8 µs in batches of 500) − home offsets for the cables,
e_motor_offset + (E + pressure advance) / rotation distance for the extruder, the model's load torque to
the simulated world, `DriveBus.submit`, then the heater loop's sync (host/heating.py: on the virtual
clock the heaters catch up with it). On the real clock the chunks run behind the planner (up to
`bus.buffer_time`) and are accounted in `_collect` when their feedback is back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np

from cdpr_printer.errors import CdprError, DriveFault
from cdpr_printer.model.robot import InverseResult
from cdpr_printer.motion.trajectory import SetpointBlock
from cdpr_printer.pose import angular_velocity

MODEL_CHUNKS = 20  # chunks of a block whose poses go through the model in one call (4 s at 0.2 s a chunk)


def rows_of(inv: InverseResult, start: int, stop: int) -> InverseResult:
    """Rows start..stop of every array of an InverseResult (views, no copy)."""
    return InverseResult(*(getattr(inv, f.name)[start:stop] for f in fields(inv)))


class StopRequested(CdprError):
    """The print was stopped on request (Ctrl-C, ESTOP, M112); the job state has been saved."""


@dataclass(frozen=True)
class StreamChunk:
    """One chunk submitted to the drives: rows start..stop of block, the model's answer and the targets."""

    block: SetpointBlock
    start: int
    stop: int
    inverse: InverseResult
    targets: np.ndarray  # (stop − start, n_axes) rad

    def __len__(self) -> int:
        return self.stop - self.start


class Accelerations:
    """Platform acceleration and angular acceleration (k, 6) of streamed samples: central differences of the
    planned velocities, across chunk boundaries (the previous chunk's last sample on the left, the block's
    next one on the right), one-sided only at the very start and at the end of a block."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self._last: np.ndarray | None = None

    def of(self, block: SetpointBlock, start: int, stop: int) -> np.ndarray:
        k = stop - start
        hi = min(len(block), stop + 1)
        v = np.empty((hi - start, 6))
        v[:, :3] = block.velocities[start:hi, :3]
        v[:, 3:] = angular_velocity(block.poses[start:hi], block.velocities[start:hi])
        prev = self._last if self._last is not None else v[:1]
        padded = np.concatenate([prev, v])
        acc = np.gradient(padded, self.period_s, axis=0)[1:1 + k] if len(padded) > 1 else np.zeros((k, 6))
        self._last = v[k - 1:k].copy()
        return acc


class Streaming:
    """The stream, as part of `Host` (see the module docstring). Reads the Host's machine, robot, bus, clock,
    heaters, pa, inertial, _accelerations, chunk, period_s, offsets, e_motor_offset, gcode, stats, realtime
    and _abort, and hands the model's loads to its world (`_world_load`); keeps _last_targets, _last_sample
    and pose up to date as the drives run."""

    chunk_observer = None
    progress_fn = None  # the Host's progress hooks (see Host.__init__)
    wait_fn = None

    def _on_block(self, block: SetpointBlock) -> None:
        """Stream one planner block through the model and the drives."""
        self._require_bus()
        n, chunk = len(block), self.chunk
        for first in range(0, n, chunk * MODEL_CHUNKS):
            last = min(n, first + chunk * MODEL_CHUNKS)
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            inv = self._inverse(block, first, last)
            for start in range(first, last, chunk):
                stop = min(last, start + chunk)
                if self._abort.is_set():
                    raise StopRequested(self._abort_reason)
                self._stream(block, start, stop, rows_of(inv, start - first, stop - first))

    def _inverse(self, block: SetpointBlock, start: int, stop: int) -> InverseResult:
        """The model's answer for rows start..stop of a block (with the inertial wrench if `inertial`)."""
        accel = self._accelerations.of(block, start, stop) if self.inertial else None
        return self.robot.inverse(block.poses[start:stop], accel=accel)

    def _last_e(self) -> float:
        """The filament position of the last streamed sample (the interpreter's `e_m` reads ahead of it)."""
        return self._last_sample["e_m"] if self._last_sample else self._e_at_rest

    def _stream(self, block: SetpointBlock, start: int, stop: int, inv: InverseResult) -> None:
        """Rows start..stop of a block to the drives; inv: the model's answer for them."""
        if stop <= start:
            return
        targets = np.empty((stop - start, len(self.machine.bus.axes)))
        targets[:, : self.n_cables] = inv.motor_angle_rad - self.offsets
        moving = np.abs(block.velocities[start:stop, :3]).sum(axis=1) > 1e-9
        e = self.pa.apply(block.e_m[start:stop], block.e_velocity_m_s[start:stop], moving)
        targets[:, self.n_cables] = self.e_motor_offset + e * self.machine.extruder.motor_rad_per_m
        self._world_load(inv.torque_nm)
        wall0, t0 = time.monotonic(), self.clock.now()
        try:
            self.bus.submit(targets, StreamChunk(block, start, stop, inv, targets))
        except DriveFault:
            self._collect()  # what ran, and the stop as the reason it was asked for
            raise
        self._collect()
        self._heater_sync()
        self._pace(wall0, t0)

    def _collect(self) -> None:
        """Account the chunks the drives have run (on the real clock they run behind the planner)."""
        if self.bus is None:
            return
        for chunk, res in self.bus.take_completed():
            if not isinstance(chunk, StreamChunk):
                continue  # a hold's rows
            if len(res.cycle) != len(chunk):
                continue  # cut short by a stop: the job state keeps the last whole chunk
            self._account(chunk, res)
            if self._deferred:
                self._run_deferred(self._last_sample["line_no"])
            if self.chunk_observer is not None:
                self.chunk_observer(chunk, res)
        if self.bus.stopped:
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            raise DriveFault(str(self.bus.fault))

    def _finish_stream(self) -> None:
        """Wait until the drives have run everything queued, and account it."""
        if self.bus is None:
            return
        try:
            self.bus.drain()
        except DriveFault:
            self._collect()
            raise
        self._collect()

    def _pace(self, wall0: float, t0: float) -> None:
        """With `realtime` on the virtual clock, let the wall clock catch up with it."""
        if self.realtime and self.clock.is_virtual:
            lag = (self.clock.now() - t0) - (time.monotonic() - wall0)
            if lag > 0:
                time.sleep(lag)

    def _account(self, chunk: StreamChunk, res) -> None:
        st = self.stats
        block, stop, inv = chunk.block, chunk.stop, chunk.inverse
        k = len(chunk)
        st.samples += k
        st.motion_time_s += k * self.period_s
        st.filament_m += float(block.e_m[stop - 1] - self._last_e())  # net: retracts and their recovery cancel
        st.tension_min_n = min(st.tension_min_n, float(inv.tension_n.min()))
        st.tension_max_n = max(st.tension_max_n, float(inv.tension_n.max()))
        st.margin_min_n = min(st.margin_min_n, float(inv.margin_n.min()))
        st.torque_max_nm = max(st.torque_max_nm, float(inv.torque_nm.max()))
        if len(res.position_rad) > 1:
            # the drives interpolate towards each target over one period: compare with the previous one
            fe = np.abs(res.position_rad[1:, : self.n_cables] - res.target_rad[:-1, : self.n_cables])
            fe *= res.fresh()[1:, : self.n_cables]  # a late TPDO's position is an earlier cycle's
            st.following_error_max_m = max(st.following_error_max_m, float((fe * inv.radius_m[1:]).max()))
        self._last_targets = chunk.targets[-1].copy()
        self.pose = block.poses[stop - 1].copy()
        self._last_sample = {"line_no": int(block.line_no[stop - 1]), "offset": int(block.offset[stop - 1]),
                             "e_m": float(block.e_m[stop - 1]), "t_s": float(block.t_s[stop - 1])}
        if self.progress_fn is not None and self._job:
            self.progress_fn(self._last_sample["offset"], self._job["size"], self._last_sample["line_no"],
                             self.gcode.state.layer, self.stats.motion_time_s)

    def hold(self, seconds: float, until=None) -> bool:
        """Keep every drive at its last target for a while (heating waits); True if `until()` came true."""
        self._require_bus()
        self._finish_stream()
        cycles = max(1, int(round(seconds / self.period_s)))
        done = 0
        while done < cycles:
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            k = min(self.chunk, cycles - done)
            wall0, t0 = time.monotonic(), self.clock.now()
            self.bus.stream(np.repeat(self._last_targets[None, :], k, axis=0))
            self.stats.wait_time_s += k * self.period_s
            self._pace(wall0, t0)
            if self.bus.stopped:
                raise DriveFault(str(self.bus.fault))
            done += k
            self._heater_sync()
            if until is not None and until():
                return True
            if until is not None and self.wait_fn is not None:
                self.wait_fn(done * self.period_s)  # a wait the progress line shows (heating)
        return until() if until is not None else True
