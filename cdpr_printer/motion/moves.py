"""The planner's queued move (`Move`) and the queue gathered into arrays once per plan (`QueueArrays`).

A move is a straight line of the nozzle tip from start to end (6-lists, m and rad) with the filament from
e0 to e1 (m). Its path parameter s runs over length in the units of its kind: TRAVEL (m of tip travel,
whatever the turn), TURN (rad, a pure turn) or EXTRUDE (m of filament, the tip still). unit = d tip / ds;
u_xyz, u_ang the parts of d tip / d(path) in xyz and angle; e_ratio = d e / ds. v_cap, accel, jerk are the
move's limits in path units (/s, /s², /s³), lowered by the machine model once it is checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRAVEL, TURN, EXTRUDE = 0, 1, 2
_NO_XYZ = (0.0, 0.0, 0.0)


class Move:
    """One queued move (fields in the module text). trim_in / trim_out: path taken off its ends by blends;
    blend_in: (previous move, d, turning angle rad) when the corner into it is blended."""

    __slots__ = ("start", "end", "e0", "e1", "kind", "length", "unit", "u_xyz", "u_ang", "e_ratio",
                 "v_cap", "accel", "jerk", "line_no", "offset", "trim_in", "trim_out", "blend_in",
                 "checked", "blend_geometry")

    def __init__(self, start, end, e0, e1, kind, length, unit, u_xyz, u_ang, e_ratio, v_cap, accel, jerk,
                 line_no, offset):
        self.start, self.end, self.e0, self.e1 = start, end, e0, e1
        self.kind, self.length, self.unit = kind, length, unit
        self.u_xyz, self.u_ang, self.e_ratio = u_xyz, u_ang, e_ratio
        self.v_cap, self.accel, self.jerk = v_cap, accel, jerk
        self.line_no, self.offset = line_no, offset
        self.trim_in = 0.0
        self.trim_out = 0.0
        self.blend_in = None
        self.checked = False
        self.blend_geometry = None  # (control points (6, 3), arc-length table (K,)) once computed


@dataclass
class QueueArrays:
    """The queue's M moves as arrays: kind, length, e0, e1, e_ratio, v_cap, accel, jerk, trim_in, trim_out,
    line_no, offset (M,); start, end, unit (M, 6); u_xyz (M, 3) (zeros unless TRAVEL), u_ang (M, 3)."""

    kind: np.ndarray
    length: np.ndarray
    start: np.ndarray
    end: np.ndarray
    unit: np.ndarray
    u_xyz: np.ndarray
    u_ang: np.ndarray
    e0: np.ndarray
    e1: np.ndarray
    e_ratio: np.ndarray
    v_cap: np.ndarray
    accel: np.ndarray
    jerk: np.ndarray
    trim_in: np.ndarray
    trim_out: np.ndarray
    line_no: np.ndarray
    offset: np.ndarray

    @staticmethod
    def gather(moves: list[Move]) -> QueueArrays:
        return QueueArrays(
            kind=np.array([m.kind for m in moves]),
            length=np.array([m.length for m in moves]),
            start=np.array([m.start for m in moves]),
            end=np.array([m.end for m in moves]),
            unit=np.array([m.unit for m in moves]),
            u_xyz=np.array([m.u_xyz or _NO_XYZ for m in moves]),
            u_ang=np.array([m.u_ang for m in moves]),
            e0=np.array([m.e0 for m in moves]),
            e1=np.array([m.e1 for m in moves]),
            e_ratio=np.array([m.e_ratio for m in moves]),
            v_cap=np.array([m.v_cap for m in moves]),
            accel=np.array([m.accel for m in moves]),
            jerk=np.array([m.jerk for m in moves]),
            trim_in=np.array([m.trim_in for m in moves]),
            trim_out=np.array([m.trim_out for m in moves]),
            line_no=np.array([m.line_no for m in moves]),
            offset=np.array([m.offset for m in moves]),
        )
