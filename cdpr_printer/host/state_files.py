"""Small JSON state files written atomically (temp file, fsync, rename), versioned, and read through checks.

Used for the home calibration (encoder offsets), the job state of a stopped print and the simulated world:
a crash or a power cut leaves either the old file or the new one, never half of one.

    write_atomic(path, kind, version, data)        CdprError naming the file if it cannot be written
    read_checked(path, kind, version) -> dict      ConfigError naming the file: missing, unreadable, not JSON,
                                                   another kind or version
    Fields(path, data)                             typed access to a payload: .number/.integer/.string/.flag/
                                                   .vector(key, n)/.strings/.mapping; ConfigError naming the
                                                   file and the key when one is missing, of another type or shape
    machine_fingerprint(machine) -> str            what a state file belongs to: the cables (names, geometry,
                                                   winches), the drive axes and the mounted platform
    StateMismatch                                  a sound file written for another machine (or platform)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

from cdpr_printer.errors import CdprError, ConfigError

MACHINE_KEY = "machine_id"


class StateMismatch(ConfigError):
    """A state file that reads well but belongs to another machine, platform or set of cables."""


def write_atomic(path: str | Path, kind: str, version: int, data: dict) -> None:
    path = Path(path)
    payload = {"kind": kind, "version": version, **data}
    if path.parent.exists() and not path.parent.is_dir():
        raise CdprError(f"{path}: cannot write the {kind} file: {path.parent} is not a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as e:
        raise CdprError(f"{path}: cannot write the {kind} file: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(payload, f, indent=1, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        try:  # make the rename itself durable
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise CdprError(f"{path}: cannot write the {kind} file: {e.strerror or e}") from None
        raise


def read_checked(path: str | Path, kind: str, version: int) -> dict:
    """The file's data; ConfigError naming the file if it is missing, corrupt, of another kind or version."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no {kind} file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the {kind} file: {e.strerror or e}") from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, NaN/Infinity
        raise ConfigError(f"{path}: cannot read the {kind} file: {_short(str(e))}") from None
    if not isinstance(data, dict) or data.get("kind") != kind:
        raise ConfigError(f"{path}: not a {kind} file")
    if data.get("version") != version:
        raise ConfigError(f"{path}: {kind} file version {_short(repr(data.get('version')))}, this cdpr-printer "
                          f"reads version {version}")
    return data


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number a state file may hold")


def _short(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


class Fields:
    """Typed, located access to one JSON object of a state file (see the module docstring)."""

    def __init__(self, path: str | Path, data, where: str = ""):
        self.path = Path(path)
        self.where = where
        if not isinstance(data, dict):
            raise ConfigError(f"{self.path}: {where.rstrip('.') or 'the file'} is not a mapping")
        self.data = data

    def _fail(self, key: str, what: str) -> ConfigError:
        return ConfigError(f"{self.path}: {self.where}{key} {what}")

    def _get(self, key: str):
        if key not in self.data:
            raise self._fail(key, "is missing")
        return self.data[key]

    def _bad(self, key: str, value, kind: str) -> ConfigError:
        return self._fail(key, f"= {_short(repr(value))} is not {kind}")

    def number(self, key: str) -> float:
        """A finite number (a bool is not one)."""
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self._bad(key, v, "a finite number")
        return float(v)

    def integer(self, key: str) -> int:
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self._bad(key, v, "an integer")
        return v

    def string(self, key: str) -> str:
        v = self._get(key)
        if not isinstance(v, str):
            raise self._bad(key, v, "a string")
        return v

    def flag(self, key: str) -> bool:
        v = self._get(key)
        if not isinstance(v, bool):
            raise self._bad(key, v, "true or false")
        return v

    def vector(self, key: str, n: int, per: str = "") -> list[float]:
        """Exactly n finite numbers; `per` names what there is one of ("axis", "cable") for the message."""
        v = self._get(key)
        if not isinstance(v, list):
            raise self._bad(key, v, f"a list of {n} numbers")
        if len(v) != n:
            one = f"one per {per}: {n}" if per else str(n)
            raise self._fail(key, f"has {len(v)} values, it needs {one}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self._fail(f"{key}[{i}]", f"= {_short(repr(x))} is not a finite number")
        return [float(x) for x in v]

    def strings(self, key: str) -> list[str]:
        """A non-empty list of names."""
        v = self._get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise self._bad(key, v, "a list of names")
        return list(v)

    def mapping(self, key: str) -> Fields:
        v = self._get(key)
        if not isinstance(v, dict):
            raise self._bad(key, v, "a mapping")
        return Fields(self.path, v, f"{self.where}{key}.")


def _rounded(value):
    """Floats to 9 significant digits, so that the fingerprint does not depend on the last bit of a parse."""
    if isinstance(value, float):
        return float(f"{value:.9g}")
    if isinstance(value, list | tuple):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def machine_fingerprint(machine) -> str:
    """16 hex digits naming what the state files depend on: the cables (names, pulleys, winches, lengths),
    the drive axes (names, nodes, channels, counts, directions) and the mounted platform (name, anchors).
    Speeds, tensions, heaters and the like may change without invalidating a home calibration."""
    from cdpr_printer.config.export import machine_to_dict

    d = machine_to_dict(machine)
    key = {"cables": d["cables"], "axes": d["bus"]["axes"],
           "platform": {"name": d["platform"]["name"], "anchors_m": d["platform"]["anchors_m"]}}
    text = json.dumps(_rounded(key), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_machine(path: str | Path, machine_id: str, machine, what: str, remedy: str) -> None:
    """StateMismatch unless `machine_id` (read from the file at `path`) is this machine's fingerprint."""
    want = machine_fingerprint(machine)
    if machine_id != want:
        raise StateMismatch(f"{path}: {what} for another machine (machine_id {_short(machine_id, 20)}, "
                            f"{machine.source} is {want}: its cables, axes or platform differ): {remedy}")
