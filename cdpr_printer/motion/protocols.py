"""The planner's whole view of the machine model: `MotionModel`, and the plain data that crosses it.

The planner samples each queued move at poses along it and asks the model, in one batch, for the
fastest each move may run (`MotionModel.limit_moves`). What limits a move (cables, winches, motor torque)
is the model's business; the planner only applies the caps and turns a `MoveFailure` into a G-code error.

    PathSamples   poses (N, 6) platform poses [x, y, z, a, b, c] m and rad; rates (N, 6) d pose / ds
                  per unit of the move's path parameter s (m of tip travel, rad for pure turns, m of
                  filament for extrude-only moves); move (N,) int, nondecreasing index 0..M-1 of the move
                  each pose lies on; moves = M.
    MoveLimits    speed (M,) the highest path speed ds/dt of each move, accel (M,) the highest ds²/dt²
                  (path units per s and s²; math.inf where the model sets no cap); failure: the first
                  sampled pose the model rejects (None if it rejects none).
    MoveFailure   sample (index into PathSamples), move, limit (the model's name for what is exceeded, e.g.
                  "torque"), joint (0-based index of the limiting joint, -1 if none is singled out),
                  joint_name (for people, "cable 3"), amount in unit (how far past the limit), reason (a
                  sentence).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class PathSamples:
    """Poses along a batch of moves (shapes in the module text)."""

    poses: np.ndarray
    rates: np.ndarray
    move: np.ndarray
    moves: int


@dataclass
class MoveFailure:
    """The first rejected pose of a batch and why (fields in the module text)."""

    sample: int
    move: int
    limit: str
    joint: int
    joint_name: str
    amount: float
    unit: str
    reason: str


@dataclass
class MoveLimits:
    """Per-move caps from the model (shapes in the module text)."""

    speed: np.ndarray
    accel: np.ndarray
    failure: MoveFailure | None = None


class MotionModel(Protocol):
    """The machine model as the planner sees it."""

    def limit_moves(self, samples: PathSamples) -> MoveLimits:
        """Check the sampled poses and cap each move's path speed and acceleration by the joint limits."""
        ...


class ModeSource(Protocol):
    """The platform's modes as the input shaper sees them (motion/input_shaper.py): for platform poses
    (N, 6) [x, y, z, a, b, c] m and rad, the frequency (N, 6) Hz and damping ratio (N, 6) of the mode the
    shaper cancels on each axis x, y, z, a, b, c at that pose. FixedModes is one mode per axis everywhere;
    a pose-following one (the stiffness and mass model) lets the shaper follow the modes along the path."""

    def axis_modes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ...
