"""The job state of a stopped print (`job.json`): what `print --resume` needs to finish the job.

    Snapshot(line, offset, state: GCodeState, retraction: Retraction, e_before_m)   before a move line
    JobState(reason, file, line, offset, pose (6,), e_m, e_before_m, temperatures_c, fan, gcode_state,
             retraction)
        .to_json() -> dict ; JobState.from_json(data, path) -> JobState (ConfigError naming the key)
    save_job(path, job) ; load_job(path) -> JobState
    restore_gcode_state(job, state: GCodeState, retraction: Retraction)

The G-code state is the one before the stopped line (its snapshot), the filament where the drives stopped
(`e_m`, the last accounted sample) and the platform pose there; lengths in m, the G-code state's own fields
in their G-code units (mm, mm/s).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_printer.errors import ConfigError
from cdpr_printer.gcode.interpreter import GCodeState, Retraction
from cdpr_printer.host.state_files import read_checked, write_atomic

JOB_KIND = "cdpr-printer job state"
JOB_VERSION = 1
_SCALAR_STATE = ("absolute_coord", "absolute_extrude", "unit_mm", "feed_mm_s", "speed_factor", "extrude_factor",
                 "plane", "layer", "layers", "feature")
_VECTOR_STATE = {"position_mm": 4, "offset_mm": 4, "orientation_deg": 3}
_RETRACTION = ("length_m", "speed_m_s", "unretract_extra_m", "unretract_speed_m_s", "retracted")


@dataclass(frozen=True)
class Snapshot:
    """The G-code state before a move line, so that a stop inside that move can resume it exactly."""

    line: int
    offset: int
    state: GCodeState
    retraction: Retraction
    e_before_m: float

    @classmethod
    def take(cls, line: int, offset: int, state: GCodeState, retraction: Retraction, e_m: float) -> Snapshot:
        return cls(line, offset, copy.deepcopy(state), copy.copy(retraction), e_m)


@dataclass(frozen=True)
class JobState:
    reason: str
    file: str
    line: int
    offset: int
    pose: np.ndarray  # (6,) m, rad
    e_m: float
    e_before_m: float
    temperatures_c: dict  # heater name -> target °C when it stopped
    fan: float
    gcode_state: dict  # GCodeState's fields, vectors as lists
    retraction: dict  # Retraction's fields

    @classmethod
    def stopped_at(cls, reason: str, file: str, snap: Snapshot, pose, e_m: float, temperatures_c: dict,
                   fan: float) -> JobState:
        st = snap.state
        gstate = {k: getattr(st, k) for k in _SCALAR_STATE}
        gstate.update({k: getattr(st, k).tolist() for k in _VECTOR_STATE})
        retr = {k: getattr(snap.retraction, k) for k in _RETRACTION}
        return cls(reason, file, snap.line, snap.offset, np.asarray(pose, dtype=float).copy(), float(e_m),
                   float(snap.e_before_m), dict(temperatures_c), float(fan), gstate, retr)

    def to_json(self) -> dict:
        return {"reason": self.reason, "file": self.file, "line": self.line, "offset": self.offset,
                "pose": self.pose.tolist(), "e_m": self.e_m, "e_before_m": self.e_before_m,
                "temperatures_c": self.temperatures_c, "fan": self.fan, "gcode_state": self.gcode_state,
                "retraction": self.retraction}

    @classmethod
    def from_json(cls, data: dict, path: str | Path = "job.json") -> JobState:
        """The job state of a `job.json` payload; ConfigError naming the file and the key if one is missing
        or of the wrong type or shape."""

        def need(d: dict, key: str, where: str, kind=(int, float)):
            if not isinstance(d, dict) or key not in d:
                raise ConfigError(f"{path}: {where}{key} is missing: the job state is incomplete")
            v = d[key]
            # a bool is an int to isinstance, but never a line, an offset or a length
            if kind is not None and (not isinstance(v, kind) or isinstance(v, bool)):
                raise ConfigError(f"{path}: {where}{key} = {v!r} is not {_kind_name(kind)}")
            return v

        pose = np.asarray(need(data, "pose", "", list), dtype=float)
        if pose.shape != (6,):
            raise ConfigError(f"{path}: pose has {pose.size} values, a pose has 6")
        st = need(data, "gcode_state", "", dict)
        for k in _SCALAR_STATE:
            need(st, k, "gcode_state.", None)
        for k, n in _VECTOR_STATE.items():
            if len(need(st, k, "gcode_state.", list)) != n:
                raise ConfigError(f"{path}: gcode_state.{k} needs {n} values")
        retr = need(data, "retraction", "", dict)
        for k in _RETRACTION:
            need(retr, k, "retraction.", None)
        temps = need(data, "temperatures_c", "", dict)
        return cls(reason=str(data.get("reason", "")), file=need(data, "file", "", str),
                   line=int(need(data, "line", "", int)), offset=int(need(data, "offset", "", int)), pose=pose,
                   e_m=float(need(data, "e_m", "")), e_before_m=float(need(data, "e_before_m", "")),
                   temperatures_c={str(k): float(v) for k, v in temps.items()}, fan=float(data.get("fan", 0.0)),
                   gcode_state=dict(st), retraction={k: retr[k] for k in _RETRACTION})


def _kind_name(kind) -> str:
    names = {list: "a list", dict: "a mapping", str: "a string", int: "an integer"}
    return names.get(kind, "a number")


def save_job(path: str | Path, job: JobState) -> None:
    write_atomic(path, JOB_KIND, JOB_VERSION, job.to_json())


def load_job(path: str | Path) -> JobState:
    return JobState.from_json(read_checked(path, JOB_KIND, JOB_VERSION), path)


def restore_gcode_state(job: JobState, state: GCodeState, retraction: Retraction) -> None:
    """Put the interpreter's modal state and retraction back as they were before the stopped line."""
    st = job.gcode_state
    for key in _SCALAR_STATE:
        setattr(state, key, st[key])
    for key in _VECTOR_STATE:
        getattr(state, key)[:] = st[key]
    for key, value in job.retraction.items():
        setattr(retraction, key, value)
