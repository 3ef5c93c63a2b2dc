"""What goes into the drives and what comes back: setpoint blocks, their queue and their feedback.

    Feedback(cycle, time_s, position_rad (n,), torque_nm (n,), statusword (n,) int)   one SYNC's answer
    StreamResult(cycle (K,), time_s (K,), target_rad (K, n), position_rad (K, n), torque_nm (K, n),
                 statusword (K, n), answered (K, n) bool | None) ; .fresh() -> (K, n) bool
    SetpointBuffer(n_axes, prepare=None): .push(block_rad (K, n), tag); .pop() -> (n,) | None;
                            .pop_tagged() -> (row (n,), tag, row index, block length, prepared) | None;
                            .clear(); len()   prepare(block) -> what the cycle path wants of a block, made
                            once at push (bus/cycle.py: counts, ...); None without prepare
    BlockRecorder(tag, size, n): .add(cycle, time_s, target, pos, torque, sw, answered); .k; .size
                            .result(counts_per_rad (n,), torque_scale (n,)) -> StreamResult
    concat_results([StreamResult], n) -> StreamResult
Positions in rad of the winch (or extruder) shaft after the encoder direction, torques in N·m; the recorder
holds raw counts and per-mille torque until `result` scales them.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Feedback:
    """The drives' answer to one SYNC. position_rad, torque_nm (n,) float; statusword (n,) int."""

    cycle: int  # the cycle whose SYNC sampled it
    time_s: float
    position_rad: np.ndarray
    torque_nm: np.ndarray
    statusword: np.ndarray


@dataclass
class StreamResult:
    """One row per cycle run: the targets sent and the feedback sampled at that cycle's SYNC."""

    cycle: np.ndarray  # (K,)
    time_s: np.ndarray  # (K,)
    target_rad: np.ndarray  # (K, n)
    position_rad: np.ndarray  # (K, n)
    torque_nm: np.ndarray  # (K, n)
    statusword: np.ndarray  # (K, n)
    answered: np.ndarray | None = None  # (K, n) bool: the feedback answers that row's SYNC (None: all do)

    def fresh(self) -> np.ndarray:
        """(K, n) bool: rows whose feedback is the answer to their own SYNC, not an earlier one (late TPDO)."""
        return np.ones(self.position_rad.shape, dtype=bool) if self.answered is None else self.answered


class SetpointBuffer:
    """Look-ahead buffer of setpoint blocks (K, n) rad, consumed one row per cycle; each block has a tag and
    what `prepare` made of it."""

    def __init__(self, n_axes: int, prepare=None):
        self.n_axes = n_axes
        self.prepare = prepare
        self._blocks: deque[tuple[np.ndarray, object, object]] = deque()
        self._row = 0
        self._pending = 0

    def push(self, block_rad: np.ndarray, tag: object = None) -> None:
        block = np.asarray(block_rad, dtype=float)
        if block.ndim != 2 or block.shape[1] != self.n_axes:
            raise ValueError(f"setpoint block of shape {block.shape}: expected (K, {self.n_axes})")
        if not np.all(np.isfinite(block)):
            raise ValueError("setpoint block holds NaN or infinite targets")
        if block.shape[0]:
            self._blocks.append((block, tag, None if self.prepare is None else self.prepare(block)))
            self._pending += block.shape[0]

    def pop(self) -> np.ndarray | None:
        item = self.pop_tagged()
        return None if item is None else item[0]

    def pop_tagged(self) -> tuple[np.ndarray, object, int, int, object] | None:
        """(row, tag of its block, row index in the block, block length, the block's prepared), or None."""
        if not self._blocks:
            return None
        block, tag, prepared = self._blocks[0]
        index = self._row
        row = block[index]
        self._row += 1
        self._pending -= 1
        if self._row == block.shape[0]:
            self._blocks.popleft()
            self._row = 0
        return row, tag, index, block.shape[0], prepared

    def clear(self) -> None:
        self._blocks.clear()
        self._row = 0
        self._pending = 0

    def __len__(self) -> int:
        return self._pending


class BlockRecorder:
    """The feedback of one block's rows, as the cycle thread runs them (raw counts until `result`)."""

    def __init__(self, tag: object, size: int, n: int):
        self.tag = tag
        self.size = size
        self.k = 0
        self.cycle = np.zeros(size, dtype=np.int64)
        self.time_s = np.zeros(size)
        self.target = np.zeros((size, n))
        self.pos = np.zeros((size, n), dtype=np.int64)
        self.torque = np.zeros((size, n), dtype=np.int64)
        self.sw = np.zeros((size, n), dtype=np.int64)
        self.answered = np.zeros((size, n), dtype=bool)

    def add(self, cycle, time_s, target, pos, torque, sw, answered) -> None:
        k = self.k
        self.cycle[k], self.time_s[k], self.target[k] = cycle, time_s, target
        self.pos[k], self.torque[k], self.sw[k], self.answered[k] = pos, torque, sw, answered
        self.k = k + 1

    def result(self, counts_per_rad, torque_scale) -> StreamResult:
        k = self.k
        return StreamResult(self.cycle[:k], self.time_s[:k], self.target[:k], self.pos[:k] / counts_per_rad,
                            self.torque[:k] * torque_scale, self.sw[:k], self.answered[:k])


def concat_results(results: list[StreamResult], n: int) -> StreamResult:
    """The rows of several results in order (an empty result with n axes for none)."""
    if not results:
        return StreamResult(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, n)), np.zeros((0, n)),
                            np.zeros((0, n)), np.zeros((0, n), dtype=np.int64))
    if len(results) == 1:
        return results[0]
    return StreamResult(*(np.concatenate([getattr(r, f) for r in results]) for f in
                          ("cycle", "time_s", "target_rad", "position_rad", "torque_nm", "statusword")),
                        np.concatenate([r.fresh() for r in results]))
