"""One mapping of machine.cfg read key by key, and the value converters that check and convert to SI.

`Section(src, mapping, path, line)`: `get(key, conv, default)`, `section(key)`, `items(key)`, `has(key)`,
`where(key)` ("file:line: key.path"), and `done()`, which reports any key not read as unknown.
A converter is `conv(value, where) -> SI value`, raising ConfigError with the place: `scaled(MM, "a length in
mm", positive=True)`, `vector(3, MM, ...)`, `integer(...)`, `choice(...)`, `boolean`, `text`, `pose`.
`show(value)` quotes a value in a message, at most SHOW_CHARS characters.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cdpr_printer.config.yaml_lines import LineMap, cut
from cdpr_printer.errors import ConfigError
from cdpr_printer.units import DEG, MM


class Section:
    """Reads one mapping of the file: required and optional keys, each checked and converted.

    Call `done()` after reading: any key not read is reported as unknown.
    """

    def __init__(self, src: str, mapping, path: str, line: int):
        if not isinstance(mapping, dict):
            raise ConfigError(f"{src}:{line}: {path or 'top level'}: expected a mapping of keys, "
                              f"got {show(mapping)}")
        self.src = src
        self.map = mapping
        self.path = path
        self.line = line
        self.read: set = set()

    def _key_path(self, key) -> str:
        key = cut(str(key))  # a key is the user's text too
        return f"{self.path}.{key}" if self.path else key

    def where(self, key) -> str:
        line = self.map.key_lines.get(key, self.line) if isinstance(self.map, LineMap) else self.line
        return f"{self.src}:{line}: {self._key_path(key)}"

    def has(self, key) -> bool:
        return key in self.map

    def get(self, key, conv: Callable, default=...):
        self.read.add(key)
        if key not in self.map:
            if default is ...:
                raise ConfigError(f"{self.src}:{self.line}: {self._key_path(key)}: required key is missing")
            return default
        return conv(self.map[key], self.where(key))

    def section(self, key, default=...) -> Section:
        self.read.add(key)
        if key not in self.map:
            if default is ...:
                raise ConfigError(f"{self.src}:{self.line}: {self._key_path(key)}: required section is missing")
            empty = LineMap()
            empty.line, empty.key_lines = self.line, {}
            return Section(self.src, empty, self._key_path(key), self.line)
        line = self.map.key_lines.get(key, self.line)
        return Section(self.src, self.map[key], self._key_path(key), line)

    def items(self, key) -> list:
        """A list value: [(item, path, line)] for each element."""
        self.read.add(key)
        if key not in self.map:
            raise ConfigError(f"{self.src}:{self.line}: {self._key_path(key)}: required key is missing")
        value = self.map[key]
        if not isinstance(value, list):
            raise ConfigError(f"{self.where(key)}: expected a list, got {show(value)}")
        return [(v, f"{self._key_path(key)}[{i}]", value.item_lines[i]) for i, v in enumerate(value)]

    def done(self) -> None:
        unknown = [k for k in self.map if k not in self.read]
        if unknown:
            k = unknown[0]
            known = ", ".join(sorted(str(x) for x in self.read))
            raise ConfigError(f"{self.where(k)}: unknown key (known keys here: {known})")




def show(v) -> str:
    """A value as a message quotes it: mappings and lists by their kind, scalars cut to SHOW_CHARS."""
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    return cut(repr(v) if isinstance(v, str) else str(v))


# --- value checks: each returns the SI value or raises with the place ----------------------------

def _number(v, where, what):
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
        raise ConfigError(f"{where}: expected {what}, got {show(v)}")
    return float(v)


def scaled(scale: float, what: str, positive=False, nonneg=False, lo=None, hi=None):
    def conv(v, where):
        x = _number(v, where, what)
        if positive and x <= 0 or nonneg and x < 0 or lo is not None and x < lo or hi is not None and x > hi:
            raise ConfigError(f"{where}: expected {what}, got {show(v)}")
        return x * scale
    return conv


def vector(n: int, scale: float, what: str):
    def conv(v, where):
        if not isinstance(v, list) or len(v) != n:
            raise ConfigError(f"{where}: expected {what} (a list of {n} numbers), got {show(v)}")
        return np.array([_number(x, where, what) for x in v]) * scale
    return conv


def integer(what: str, lo=None, hi=None, choices=None):
    def conv(v, where):
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) \
                or (hi is not None and v > hi) or (choices is not None and v not in choices):
            raise ConfigError(f"{where}: expected {what}, got {show(v)}")
        return int(v)
    return conv


def choice(*options: str):
    def conv(v, where):
        if v not in options:
            raise ConfigError(f"{where}: expected one of {', '.join(options)}, got {show(v)}")
        return v
    return conv


def boolean(v, where):
    if not isinstance(v, bool):
        raise ConfigError(f"{where}: expected true or false, got {show(v)}")
    return v


def text(v, where):
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}: expected a non-empty text, got {show(v)}")
    return v


POS_MM = scaled(MM, "a positive length in mm", positive=True)
NONNEG_MM = scaled(MM, "a length ≥ 0 in mm", nonneg=True)
VEC3_MM = vector(3, MM, "a point in mm")


_SIX_NUMBERS = vector(6, 1.0, "a pose [x, y, z] mm + [a, b, c] degrees")


def pose(v, where) -> np.ndarray:
    """[x, y, z] mm + [a, b, c] degrees → (6,) m, rad."""
    p = _SIX_NUMBERS(v, where)
    p[:3] *= MM
    p[3:] *= DEG
    return p
