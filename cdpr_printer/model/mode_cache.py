"""The mode map's cache (`ModeMap.cached`, model/modes.py): a built map kept in the user's cache directory.

    default_cache_dir() -> Path | None   $XDG_CACHE_HOME (else ~/.cache)/cdpr-printer/mode-maps; None where
                                         CDPR_PRINTER_NO_CACHE is set
    cache_key(machine, tensions, counts, preload_n) -> str   the SHA-256 of everything the map is computed from
    read_cached(path, key, counts) -> (table, cell_modes, cell_decided) | None
    write_cached(path, key, shape, table, cell_modes, cell_decided)

A file is named by its key: every value of the machine, the map's arguments, the model's source text, numpy's
version and whether the compiled inverse runs, so a changed machine.cfg or program never reads another's map.
~2 MB a map, the CACHE_ENTRIES most recent kept. A file that is not whole, holds another key or arrays of
another shape is not read (the map is built anew and replaces it); files are written under a temporary name and
renamed into place, so a reader never sees half of one; a cache that cannot be written only does not cache.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

from cdpr_printer.config.machine import Machine

CACHE_FORMAT = 1  # in every cache key: raise when what a cache file holds changes
CACHE_ENTRIES = 16  # the cache keeps this many maps, the most recently written
# what a map is computed by: their text is in the cache key (the machine's values are too)
_SOURCES = ("model/*.py", "pose.py", "units.py", "errors.py", "config/machine.py")


def default_cache_dir() -> Path | None:
    """Where `ModeMap.cached` keeps its maps: $XDG_CACHE_HOME (else ~/.cache)/cdpr-printer/mode-maps; None where
    CDPR_PRINTER_NO_CACHE is set."""
    if os.environ.get("CDPR_PRINTER_NO_CACHE"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cdpr-printer" / "mode-maps"


def cache_key(machine: Machine, tensions: str, counts: tuple, preload_n) -> str:
    """The SHA-256 (hex) of everything `ModeMap.build(machine, tensions=…, grid=counts, preload_n=…)` is computed
    from: every value of the machine (but its file name and its parsed YAML, which the model does not read),
    the arguments, the text of the modules that compute it (`_SOURCES`), numpy's version and whether the
    compiled inverse chain is loaded (then `CableRobot.inverse` runs it, ~1e-10 from the numpy path; `check`
    and `print` build the map before it loads). TypeError for a value it cannot spell."""
    from cdpr_printer.model import kernel

    h = hashlib.sha256()
    h.update(f"format {CACHE_FORMAT}; numpy {np.__version__}; jit {kernel.loaded()}\n".encode())
    h.update(f"tensions {tensions!r}; grid {counts!r}; preload ".encode())
    _spell(preload_n, h)
    values = {f.name: getattr(machine, f.name) for f in dataclasses.fields(machine) if f.name not in ("source", "raw")}
    _spell(values, h)
    root = Path(__file__).resolve().parent.parent
    for pattern in _SOURCES:
        for source in sorted(root.glob(pattern)):
            h.update(source.relative_to(root).as_posix().encode() + b"\0" + source.read_bytes())
    return h.hexdigest()


def _spell(value, h) -> None:
    """Feed value to the hash h unambiguously: dataclasses by field, dicts by sorted key, arrays by dtype, shape
    and bytes, floats exactly (hex)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(f"<{type(value).__name__}".encode())
        for f in dataclasses.fields(value):
            h.update(f" {f.name}=".encode())
            _spell(getattr(value, f.name), h)
        h.update(b">")
    elif isinstance(value, dict):
        h.update(b"{")
        for k in sorted(value, key=repr):
            _spell(k, h)
            h.update(b":")
            _spell(value[k], h)
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[" if isinstance(value, list) else b"(")
        for v in value:
            _spell(v, h)
            h.update(b",")
        h.update(b"]")
    elif isinstance(value, (np.ndarray, np.generic)):
        a = np.ascontiguousarray(value)
        if a.dtype.hasobject:
            raise TypeError("an object array")
        h.update(f"array {a.dtype.str} {a.shape} ".encode() + a.tobytes())
    elif isinstance(value, float):
        h.update(f"f{value.hex()}".encode())
    elif value is None or isinstance(value, (bool, int, str)):
        h.update(f"{type(value).__name__} {value!r}".encode())
    else:
        raise TypeError(f"cannot spell a {type(value).__name__} for the mode map's cache key")


def read_cached(path: Path, key: str, counts: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(table, cell_modes, cell_decided) of the cache file at path if it is whole and holds the map of key on a
    grid of counts; None for anything else (missing, unreadable, truncated, another key or shape)."""
    cells = (counts[0] - 1) * (counts[1] - 1) * (counts[2] - 1)
    try:
        with np.load(path, allow_pickle=False) as f:  # reading a member whole checks its CRC-32
            if str(f["key"]) != key:
                return None
            table, cell_modes, decided = f["table"], f["cell_modes"], f["cell_decided"]
    except Exception:  # noqa: BLE001 - whatever is wrong with the file, the map is built anew
        return None
    ok = (table.dtype == np.float64 and table.shape == counts + (48,) and np.isfinite(table).all()
          and cell_modes.dtype == np.float64 and cell_modes.shape == (cells, 8, 12)
          and decided.dtype == np.bool_ and decided.shape == (cells,))
    return (table, np.ascontiguousarray(cell_modes), decided) if ok else None


def write_cached(path: Path, key: str, shape: tuple, table: np.ndarray, cell_modes: np.ndarray,
                 cell_decided: np.ndarray) -> None:
    """Write a map (its grid shape, table (nodes, 48) and cell picks) under path whole (a temporary file renamed
    over it), then drop all but the CACHE_ENTRIES most recent files; a cache that cannot be written is left as
    it is."""
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".tmp-", suffix=".npz", delete=False) as f:
            tmp = f.name
            np.savez(f, key=np.array(key), table=table.reshape(tuple(shape) + (-1,)), cell_modes=cell_modes,
                     cell_decided=cell_decided)
        os.replace(tmp, path)
        tmp = None
        entries = sorted(path.parent.glob("*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in entries[CACHE_ENTRIES:]:
            old.unlink(missing_ok=True)
    except OSError:
        pass
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
