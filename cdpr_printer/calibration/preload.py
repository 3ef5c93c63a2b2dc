"""Preload (§3.3.3): motor torques and angles at rest → tensions (Table 5) and the equilibrium of Table 6.

`measure_preload(machine, angle_rad (8,), torque_nm (8,), pose (6,)) -> PreloadEquilibrium`: the input checked
(a CalibrationError says what is wrong), then the model's one preload check (`model/preload.py`) with the
tolerances of machine.cfg. `preload_from_table(machine, table, pose)`: the same from `tables.read_preload`'s
CSV, rows in any cable order. `preload_json(eq) -> dict`: the report in mm, degrees, N and N·m.
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_printer.calibration.report import pose_json, wrench_json
from cdpr_printer.calibration.tables import Table, resolve_cable
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import CalibrationError, ConfigError
from cdpr_printer.model.preload import PreloadEquilibrium, check_preload
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.units import DEG, MM


def measure_preload(machine: Machine, angle_rad, torque_nm, pose) -> PreloadEquilibrium:
    """Tensions from motor torques at rest and the static equilibrium of eq. 26 at the measured pose."""
    n = machine.n_cables
    a = np.asarray(angle_rad, dtype=float).ravel()
    q = np.asarray(torque_nm, dtype=float).ravel()
    p = np.asarray(pose, dtype=float).ravel()
    if a.size != n or q.size != n:
        raise CalibrationError(f"preload: need an angle and a torque for each of the {n} cables, "
                               f"got {a.size} and {q.size}")
    if p.size != 6 or not np.all(np.isfinite(p)):
        raise CalibrationError(f"preload: the platform pose must be 6 finite numbers, got {p.tolist()}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(q))):
        raise CalibrationError("preload: the angles and torques must be finite")
    eq = check_preload(CableRobot(machine), p, q, a)
    if np.any(eq.tension_n < 0):
        i = int(np.argmin(eq.tension_n))
        raise CalibrationError(f"preload: {machine.cables[i].name} has a negative torque ({q[i]} N·m); a cable "
                               "only pulls — check the torque sign convention")
    return eq


def preload_from_table(machine: Machine, t: Table, pose) -> PreloadEquilibrium:
    names = [c.name for c in machine.cables]
    idx = [resolve_cable(c, names, t.where(i)) for i, c in enumerate(t.texts["cable"])]
    missing = sorted(set(range(len(names))) - set(idx))
    if missing:
        raise ConfigError(f"{t.source}: no row for {', '.join(names[i] for i in missing)}; the equilibrium needs "
                          "all cables")
    if len(idx) != len(set(idx)):
        dup = next(i for i in idx if idx.count(i) > 1)
        raise ConfigError(f"{t.source}: {names[dup]} appears more than once")
    order = np.argsort(idx)
    return measure_preload(machine, t.numbers["angle_deg"][order] * DEG, t.numbers["torque_nm"][order], pose)


def preload_json(eq: PreloadEquilibrium) -> dict:
    """The preload report: per cable angle, torque, radius and tension; Table 6's rows; the discrepancies
    (norms) and, against machine.cfg's preload tolerances, whether it is OK and why not."""
    d = eq.discrepancy_n
    return {
        "kind": "preload", "pose": pose_json(eq.pose),
        "cables": [{"cable": n, "angle_deg": round(math.degrees(a), 4), "torque_nm": round(float(q), 5),
                    "radius_mm": round(float(r) / MM, 5), "tension_n": round(float(t), 4)}
                   for n, a, q, r, t in zip(eq.names, eq.angle_rad, eq.torque_nm, eq.radius_m, eq.tension_n,
                                            strict=True)],
        "mean_tension_n": round(float(np.mean(eq.tension_n)), 4),
        "table_6": {"cables": wrench_json(eq.wrench_n), "theoretical": wrench_json(eq.theoretical_n),
                    "discrepancy": wrench_json(d)},
        "force_discrepancy_n": round(float(np.linalg.norm(d[:3])), 4),
        "moment_discrepancy_nm": round(float(np.linalg.norm(d[3:])), 4),
        "ok": eq.ok, "problems": list(eq.problems),
    }
