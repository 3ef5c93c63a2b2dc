"""`cdpr-printer serve` in a subprocess, for the tests that talk to it as a print host or Moonraker would."""

from __future__ import annotations

import subprocess
import sys
import threading

READY = "serving the Marlin protocol"  # serve's banner once the pty (and the API socket) answer


def start_serve(args: list[str], **popen) -> tuple[subprocess.Popen, list[str]]:
    """Start `python -m cdpr_printer serve ARGS` and return once it is ready: the process and its stderr lines
    (collected in the background from then on). AssertionError with what it said if it ends first."""
    proc = subprocess.Popen([sys.executable, "-m", "cdpr_printer", "serve", *args], stderr=subprocess.PIPE,
                            text=True, **popen)
    log: list[str] = []
    for line in proc.stderr:
        log.append(line)
        if READY in line:
            break
    else:
        raise AssertionError("serve did not start:\n" + "".join(log))
    threading.Thread(target=lambda: log.extend(proc.stderr), daemon=True).start()
    return proc, log
