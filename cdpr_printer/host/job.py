"""The job state of a stopped print (`job.json`): what `print --resume` needs to finish the job.

    Snapshot(line, offset, state: GCodeState, retraction: Retraction, e_before_m)   before a move line
    JobState(reason, file, line, offset, pose (6,), e_m, e_before_m, temperatures_c, fan, gcode_state,
             retraction)
        .to_json() -> dict ; JobState.from_json(data, path) -> JobState (ConfigError naming the key)
    save_job(path, job, machine=None) ; load_job(path, machine=None) -> JobState   (machine: its fingerprint
        stamped and checked, StateMismatch for a job stopped on another machine)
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

from cdpr_printer.gcode.interpreter import GCodeState, Retraction
from cdpr_printer.host.state_files import (
    MACHINE_KEY,
    Fields,
    check_machine,
    machine_fingerprint,
    read_checked,
    write_atomic,
)

JOB_KIND = "cdpr-printer job state"
JOB_VERSION = 2  # 2: machine_id, every field required and typed
# how each scalar of the G-code state is read back (GCodeState's field types)
_SCALAR_TYPES = {"absolute_coord": Fields.flag, "absolute_extrude": Fields.flag, "unit_mm": Fields.number,
                 "feed_mm_s": Fields.number, "speed_factor": Fields.number, "extrude_factor": Fields.number,
                 "plane": Fields.integer, "layer": Fields.string, "layers": Fields.integer,
                 "feature": Fields.string}
_SCALAR_STATE = tuple(_SCALAR_TYPES)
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
        f = Fields(path, data)
        pose = np.array(f.vector("pose", 6))
        st = f.mapping("gcode_state")
        gstate = {k: read(st, k) for k, read in _SCALAR_TYPES.items()}
        gstate.update({k: st.vector(k, n) for k, n in _VECTOR_STATE.items()})
        retr = f.mapping("retraction")
        retraction = {k: retr.number(k) for k in _RETRACTION[:-1]}
        retraction["retracted"] = retr.flag("retracted")
        temps = f.mapping("temperatures_c")
        return cls(reason=f.string("reason"), file=f.string("file"), line=f.integer("line"),
                   offset=f.integer("offset"), pose=pose, e_m=f.number("e_m"), e_before_m=f.number("e_before_m"),
                   temperatures_c={k: temps.number(k) for k in temps.data}, fan=f.number("fan"),
                   gcode_state=gstate, retraction=retraction)




def save_job(path: str | Path, job: JobState, machine=None) -> None:
    """Write the job state atomically; with `machine`, stamped with its fingerprint for `load_job`."""
    data = job.to_json()
    if machine is not None:
        data[MACHINE_KEY] = machine_fingerprint(machine)
    write_atomic(path, JOB_KIND, JOB_VERSION, data)


def load_job(path: str | Path, machine=None) -> JobState:
    """The job state in `path`; ConfigError naming the file and the key if it is unsound, StateMismatch
    if `machine` is given and the job was stopped on another one."""
    data = read_checked(path, JOB_KIND, JOB_VERSION)
    job = JobState.from_json(data, path)
    if machine is not None:
        check_machine(path, Fields(path, data).string(MACHINE_KEY), machine, "a job stopped",
                      "it cannot be resumed here")
    return job


def restore_gcode_state(job: JobState, state: GCodeState, retraction: Retraction) -> None:
    """Put the interpreter's modal state and retraction back as they were before the stopped line."""
    st = job.gcode_state
    for key in _SCALAR_STATE:
        setattr(state, key, st[key])
    for key in _VECTOR_STATE:
        getattr(state, key)[:] = st[key]
    for key, value in job.retraction.items():
        setattr(retraction, key, value)
