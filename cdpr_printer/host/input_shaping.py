"""The host's input shaper: machine.cfg `input_shaper:` to a shaper on the planner's sink, and SET_INPUT_SHAPER.

    ShaperSettings.of(config: InputShaperConfig)   kind, freq_hz (6,), damping (6,), follow_freq, follow_damping,
                                                   compensate, max_rounding_m
        .modes(machine, cache) -> ModeSource | None   FixedModes, or the pose-following ModeMap (model/modes.py)
    ShaperControl(machine, sink, flush, respond)   machine.cfg's shaper (.shaper) in front of a planner sink
        .register(gcode)   SET_INPUT_SHAPER on a G-code registry; .settings
    HELP             its help text (docs/gcode.md, docs/console.md)

SET_INPUT_SHAPER waits for the queued moves (the planner ends them at rest and the shaper plays its tail),
so a change never moves the platform under samples already shaped; it applies to the moves queued after it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from cdpr_printer.config.machine import InputShaperConfig
from cdpr_printer.errors import ConfigError
from cdpr_printer.gcode.parser import GCodeLine
from cdpr_printer.motion.input_shaper import (
    AXES,
    KINDS,
    MAX_DAMPING,
    MIN_FREQ_HZ,
    FixedModes,
    InputShaper,
    OverrideModes,
)
from cdpr_printer.units import UM

HELP = ("Set or report the input shaper: SHAPER_TYPE=none|zv|mzv|ei, SHAPER_FREQ_X= _Y= _Z= _A= _B= _C= (Hz), "
        "DAMPING_RATIO_X= … _C=, FOLLOW=1 (the platform's modes along the path) or 0, COMPENSATE=1 (compensate the "
        "shaper's smoothing) or 0, MAX_ROUNDING= (µm: limit the shaper's rounding) or NONE; after the queued moves")
FREQ_RANGE_HZ = (MIN_FREQ_HZ, 500.0)  # as machine.cfg accepts (config/loader.py)
_DEFAULT = InputShaperConfig()


@dataclass(frozen=True)
class ShaperSettings:
    """What the shaper is set to: the fixed values stay known while following, for FOLLOW=0."""

    kind: str
    freq_hz: tuple
    damping: tuple
    follow_freq: bool
    follow_damping: bool
    compensate: bool = False
    max_rounding_m: float | None = None

    @classmethod
    def of(cls, cfg: InputShaperConfig) -> ShaperSettings:
        return cls(cfg.kind, cfg.freq_hz or _DEFAULT.freq_hz, cfg.damping or _DEFAULT.damping,
                   cfg.freq_hz is None, cfg.damping is None, cfg.compensate, cfg.max_rounding_m)

    def modes(self, machine, cache: dict):
        """The ModeSource of these settings (None for `none`); the pose-following map is built once into
        cache["map"]."""
        if self.kind == "none":
            return None
        if not (self.follow_freq or self.follow_damping):
            return FixedModes.of(self.freq_hz, self.damping)
        if "map" not in cache:
            from cdpr_printer.model.modes import ModeMap  # only when asked: ~50 ms to build, a few ms cached

            cache["map"] = ModeMap.cached(machine)
        return OverrideModes(cache["map"], None if self.follow_freq else self.freq_hz,
                             None if self.follow_damping else self.damping)

    def describe(self) -> str:
        if self.kind == "none":
            return "input shaper: none"
        f = "following the modes" if self.follow_freq else " ".join(
            f"{a}={x:g}" for a, x in zip(AXES, self.freq_hz, strict=True))
        z = "following the modes" if self.follow_damping else " ".join(
            f"{a}={x:g}" for a, x in zip(AXES, self.damping, strict=True))
        comp = "; smoothing compensated" if self.compensate else ""
        rounding = "" if self.max_rounding_m is None else f"; rounding limited to {self.max_rounding_m / UM:g} µm"
        return f"input shaper: {self.kind}; frequency (Hz) {f}; damping ratio {z}{comp}{rounding}"


class ShaperControl:
    """machine.cfg's input shaper in front of a planner sink, and SET_INPUT_SHAPER to change it.

    flush(): makes the queued moves run (the planner's final release: the shaper then plays its tail);
    respond(message): where the command's report goes. .shaper is the planner's sink; .settings what it is set
    to.
    """

    def __init__(self, machine, sink, flush, respond):
        self.machine = machine
        self.settings = ShaperSettings.of(machine.input_shaper)
        self.cache: dict = {}  # the pose-following mode map, built once
        self.shaper = InputShaper(sink, machine.bus.period_s, self.settings.kind,
                                  self.settings.modes(machine, self.cache), compensate=self.settings.compensate,
                                  max_rounding_m=self.settings.max_rounding_m)
        self.flush = flush
        self.respond = respond

    def register(self, gcode) -> None:
        """SET_INPUT_SHAPER on a G-code registry (the host's, or `check`'s)."""
        gcode.register("SET_INPUT_SHAPER", lambda line: self.set_input_shaper(gcode, line), HELP)

    def set_input_shaper(self, gcode, line: GCodeLine) -> None:
        names = {"SHAPER_TYPE", "FOLLOW", "COMPENSATE", "MAX_ROUNDING"} | {
            f"{p}_{a.upper()}" for p in ("SHAPER_FREQ", "DAMPING_RATIO") for a in AXES}
        unknown = sorted(set(line.params) - names)
        if unknown:
            raise gcode.error(line, f"unknown parameter {unknown[0]}; takes SHAPER_TYPE, SHAPER_FREQ_X…_C, "
                                    "DAMPING_RATIO_X…_C, FOLLOW, COMPENSATE, MAX_ROUNDING (one shaper type for "
                                    "every axis)")
        old = self.settings
        if not line.params:
            self.respond(old.describe())
            return
        kind = str(line.params.get("SHAPER_TYPE", old.kind)).lower()
        if kind not in KINDS:
            given = str(line.params["SHAPER_TYPE"])[:40]
            raise gcode.error(line, f"SHAPER_TYPE={given!r} is not one of {', '.join(KINDS)}")
        freq = _axis_values(gcode, line, "SHAPER_FREQ", old.freq_hz, *FREQ_RANGE_HZ, "a frequency in Hz")
        damping = _axis_values(gcode, line, "DAMPING_RATIO", old.damping, 0.0, MAX_DAMPING, "a damping ratio")
        follow = gcode.number(line, "FOLLOW")
        if follow not in (None, 0.0, 1.0):
            raise gcode.error(line, f"FOLLOW={follow:g} must be 0 or 1")
        compensate = gcode.number(line, "COMPENSATE")
        if compensate not in (None, 0.0, 1.0):
            raise gcode.error(line, f"COMPENSATE={compensate:g} must be 0 or 1")
        new = replace(old, kind=kind, freq_hz=freq, damping=damping,
                      compensate=old.compensate if compensate is None else bool(compensate),
                      max_rounding_m=_max_rounding(gcode, line, old.max_rounding_m))
        if follow is not None:
            new = replace(new, follow_freq=bool(follow), follow_damping=bool(follow))
        else:  # a frequency or damping given explicitly is fixed from now on
            if any(f"SHAPER_FREQ_{a.upper()}" in line.params for a in AXES):
                new = replace(new, follow_freq=False)
            if any(f"DAMPING_RATIO_{a.upper()}" in line.params for a in AXES):
                new = replace(new, follow_damping=False)
        try:
            modes = new.modes(self.machine, self.cache)  # refused before anything waits or changes
        except ConfigError as e:
            raise gcode.error(line, str(e)) from None
        self.flush()  # the queued moves end at rest and the shaper plays its tail
        self.shaper.configure(new.kind, modes, new.compensate, new.max_rounding_m)
        self.settings = new
        self.respond(new.describe())


def _max_rounding(gcode, line: GCodeLine, old: float | None) -> float | None:
    """MAX_ROUNDING=<µm> (> 0, m returned) or NONE (full shaping); the old value when not given."""
    if "MAX_ROUNDING" not in line.params:
        return old
    if str(line.params["MAX_ROUNDING"]).strip().lower() == "none":
        return None
    v = gcode.number(line, "MAX_ROUNDING")
    if not v > 0:
        raise gcode.error(line, f"MAX_ROUNDING={v:g} must be a rounding in µm > 0, or NONE")
    return v * UM


def _axis_values(gcode, line: GCodeLine, prefix: str, old: tuple, lo: float, hi: float, what: str) -> tuple:
    values = list(old)
    for i, a in enumerate(AXES):
        v = gcode.number(line, f"{prefix}_{a.upper()}")
        if v is None:
            continue
        if not lo <= v <= hi:
            raise gcode.error(line, f"{prefix}_{a.upper()}={v:g} must be {what} within [{lo:g}, {hi:g}]")
        values[i] = v
    return tuple(values)
