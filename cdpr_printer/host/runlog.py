"""The log a run leaves for a user to send: the version and the resolved config at its top, then events."""

from __future__ import annotations

import json
import logging
import platform
import sys
import time
from pathlib import Path

from cdpr_printer import __version__

LOG = logging.getLogger("cdpr_printer")


def start_run_log(path: str | Path | None, machine, argv: list[str] | None = None) -> Path | None:
    """Open the run log (None: no file) and write its header; later `LOG` records go to it too."""
    if path is None:
        return None
    from cdpr_printer.config.export import machine_to_dict

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for h in list(LOG.handlers):
        if getattr(h, "_cdpr_run_log", False):
            LOG.removeHandler(h)
            h.close()
    handler = logging.FileHandler(path, mode="w", encoding="utf-8")
    handler._cdpr_run_log = True
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    with open(path, "w", encoding="utf-8") as f:
        f.write(f"# cdpr-printer {__version__} run log\n")
        f.write(f"# started {time.strftime('%Y-%m-%d %H:%M:%S %z')}\n")
        f.write(f"# python {sys.version.split()[0]} on {platform.platform()}\n")
        f.write(f"# command: {' '.join(argv if argv is not None else sys.argv)}\n")
        f.write("# resolved machine configuration (SI units):\n")
        for line in json.dumps(machine_to_dict(machine), indent=1).splitlines():
            f.write(f"#   {line}\n")
    handler.stream.close()
    handler.stream = open(path, "a", encoding="utf-8")  # noqa: SIM115 - owned by the handler
    LOG.addHandler(handler)
    LOG.setLevel(logging.INFO)
    return path
