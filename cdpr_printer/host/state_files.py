"""Small JSON state files written atomically (temp file, fsync, rename) and versioned.

Used for the home calibration (encoder offsets) and the job state of a stopped print: a crash or a
power cut leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from cdpr_printer.errors import ConfigError


def write_atomic(path: str | Path, kind: str, version: int, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"kind": kind, "version": version, **data}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(payload, f, indent=1)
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
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def read_checked(path: str | Path, kind: str, version: int) -> dict:
    """The file's data; ConfigError naming the file if it is missing, corrupt, of another kind or version."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no {kind} file") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: cannot read the {kind} file: {e}") from None
    if not isinstance(data, dict) or data.get("kind") != kind:
        raise ConfigError(f"{path}: not a {kind} file")
    if data.get("version") != version:
        raise ConfigError(f"{path}: {kind} file version {data.get('version')!r}, this cdpr-printer reads {version}")
    return data
