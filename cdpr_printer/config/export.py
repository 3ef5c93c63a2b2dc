"""The resolved machine as JSON-able data in SI units: `cdpr-printer config --json` and the run log's header.

`machine_to_dict(machine) -> dict`: every field of every dataclass in `Machine` (config/machine.py), arrays as
nested lists. A contract for other tools: keys are added, never renamed. The shape, by key:
source; platform (the mounted one, all fields); platforms (the names machine.cfg defines); cables (one dict
per cable, `anchor` 1-based, with pulley and winch, plus the winch's derived `r_init_m`); cable (the
material, plus `area_m2`); tension_n (`min`, `max`, `reference`, `margin`, `method`, the preload
tolerances); motor; servo; print_volume; motion; extruder; bus (channels and axes as lists); heaters
(`extruder`, `bed`); heater_backend (heaters.backend); gcode_dir (as written, or null). Left out: `Machine.raw`,
the parsed YAML itself (what the user wrote, unresolved).
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from cdpr_printer.config.machine import Machine

# TensionLimits fields under the names the contract gave them first (the section is already "tension_n")
_TENSION_KEYS = {"min_n": "min", "max_n": "max", "reference_n": "reference", "margin_n": "margin"}


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _fields(obj, rename: dict | None = None, skip: tuple = ()) -> dict:
    """A dataclass's fields by name (or rename[name]), values JSON-able."""
    rename = rename or {}
    return {rename.get(f.name, f.name): _plain(getattr(obj, f.name)) for f in fields(obj) if f.name not in skip}


def machine_to_dict(machine: Machine) -> dict:
    """The whole resolved machine.cfg as a dict of JSON-able values (SI units)."""
    m = machine
    return {
        "source": m.source,
        "platform": _fields(m.platform),
        "platforms": sorted(m.platforms),
        "cables": [{
            "name": c.name, "anchor": c.anchor_index + 1,
            "pulley": _fields(c.pulley),
            "const_length_m": c.const_length_m, "cut_length_m": c.cut_length_m,
            "winch": {**_fields(c.winch), "r_init_m": c.winch.r_init_m},
        } for c in m.cables],
        "cable": {**_fields(m.material), "area_m2": m.material.area_m2},
        "tension_n": _fields(m.tension, _TENSION_KEYS),
        "motor": _fields(m.motor),
        "servo": _fields(m.servo),
        "print_volume": _fields(m.volume),
        "motion": _fields(m.motion),
        "extruder": _fields(m.extruder),
        "bus": {**_fields(m.bus, skip=("channels", "axes")),
                "channels": [_fields(c) for c in m.bus.channels], "axes": [_fields(a) for a in m.bus.axes]},
        "heaters": {name: _fields(h) for name, h in m.heaters.items()},
        "heater_backend": m.heater_backend,
        "gcode_dir": m.gcode_dir,

        "twin": _fields(m.twin),
        "input_shaper": _fields(m.input_shaper),
    }
