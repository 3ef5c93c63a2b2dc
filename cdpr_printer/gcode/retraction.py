"""Firmware retraction (Klipper's firmware_retraction, Marlin's M207/M208): G10 G11 M207 M208
SET_RETRACTION GET_RETRACTION.

  Retraction                       the settings, SI (m, m/s), and whether the filament is retracted now
  FirmwareRetraction(gcode, move, extruder)   registers the commands; .settings is the Retraction

One table, SETTINGS, names each setting, its field and its unit; SET_RETRACTION takes the names, M207/M208
map their S and F words onto them (F in mm/min). Every path validates the same way: a negative value is
refused with a located error. Words M207/M208 do not know (Marlin's Z hop, W swap length) are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

from cdpr_printer.gcode.dispatch import GCodeDispatch
from cdpr_printer.gcode.move import GCodeMove
from cdpr_printer.gcode.parser import GCodeLine
from cdpr_printer.units import MM


@dataclass
class Retraction:
    """Firmware retraction settings (G10/G11, SET_RETRACTION), SI."""

    length_m: float
    speed_m_s: float
    unretract_extra_m: float
    unretract_speed_m_s: float
    retracted: bool = False


# SET_RETRACTION parameter → (Retraction field, SI per unit of the parameter: mm or mm/s)
SETTINGS = {
    "RETRACT_LENGTH": ("length_m", MM),
    "RETRACT_SPEED": ("speed_m_s", MM),
    "UNRETRACT_EXTRA_LENGTH": ("unretract_extra_m", MM),
    "UNRETRACT_SPEED": ("unretract_speed_m_s", MM),
}
# M207/M208 word → (SET_RETRACTION parameter, factor to its unit: F is mm/min)
MARLIN_WORDS = {
    "M207": {"S": ("RETRACT_LENGTH", 1.0), "F": ("RETRACT_SPEED", 1.0 / 60.0)},
    "M208": {"S": ("UNRETRACT_EXTRA_LENGTH", 1.0), "F": ("UNRETRACT_SPEED", 1.0 / 60.0)},
}


class FirmwareRetraction:
    """The retraction commands on one dispatcher, moving the filament through `move`."""

    def __init__(self, gcode: GCodeDispatch, move: GCodeMove, extruder):
        self.gcode = gcode
        self.move = move
        self.settings = Retraction(extruder.retract_length_m, extruder.retract_speed_m_s,
                                   extruder.unretract_extra_m, extruder.unretract_speed_m_s)
        r = gcode.register
        r("G10", self._g10, "Retract the filament by the firmware retraction length (see SET_RETRACTION)")
        r("G11", self._g11, "Unretract: push back the retracted length plus the extra length")
        r("M207", self._marlin, "Set the retraction: S length (mm), F speed (mm/min)")
        r("M208", self._marlin, "Set the unretraction: S extra length (mm), F speed (mm/min)")
        r("SET_RETRACTION", self._set_retraction,
          "Set firmware retraction: RETRACT_LENGTH RETRACT_SPEED UNRETRACT_EXTRA_LENGTH UNRETRACT_SPEED")
        r("GET_RETRACTION", self._get_retraction, "Report the firmware retraction settings")

    def _g10(self, line: GCodeLine) -> None:
        rt = self.settings
        if rt.retracted or rt.length_m <= 0:
            return
        self.move.feed_filament(line, self.move.e_m - rt.length_m, rt.speed_m_s)
        rt.retracted = True

    def _g11(self, line: GCodeLine) -> None:
        rt = self.settings
        if not rt.retracted:
            return
        self.move.feed_filament(line, self.move.e_m + rt.length_m + rt.unretract_extra_m, rt.unretract_speed_m_s)
        rt.retracted = False

    def _apply(self, line: GCodeLine, values: dict[str, tuple[str, float]]) -> None:
        """values: parameter → (the word as written, for messages; value in the parameter's unit). All are
        checked before any is set, so a refused line changes nothing."""
        for _name, (written, v) in values.items():
            if v < 0:
                raise self.gcode.error(line, f"{written} must not be negative")
        for name, (_written, v) in values.items():
            attr, scale = SETTINGS[name]
            setattr(self.settings, attr, v * scale)

    def _marlin(self, line: GCodeLine) -> None:
        values = {}
        for word, (name, factor) in MARLIN_WORDS[line.command].items():
            v = line.params.get(word)
            if v is not None:
                values[name] = (f"{word}{v:g} ({name.lower().replace('_', ' ')})", v * factor)
        self._apply(line, values)

    def _set_retraction(self, line: GCodeLine) -> None:
        unknown = set(line.params) - set(SETTINGS)
        if unknown:
            raise self.gcode.error(line, f"unknown parameter {sorted(unknown)[0]}; takes {', '.join(SETTINGS)}")
        values = {}
        for name in SETTINGS:
            v = self.gcode.number(line, name)
            if v is not None:
                values[name] = (f"{name}={v:g}", v)
        self._apply(line, values)

    def _get_retraction(self, line: GCodeLine) -> None:
        rt = self.settings
        self.gcode.hooks.respond(f"RETRACT_LENGTH={rt.length_m / MM:.5f} RETRACT_SPEED={rt.speed_m_s / MM:.5f} "
                                 f"UNRETRACT_EXTRA_LENGTH={rt.unretract_extra_m / MM:.5f} "
                                 f"UNRETRACT_SPEED={rt.unretract_speed_m_s / MM:.5f}")
