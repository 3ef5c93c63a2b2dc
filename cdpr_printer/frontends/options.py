"""Command-line options the front ends (`console`, `serve`) and `print` share.

  add_state_args(parser)         --state-dir, --sim-fault, --log

  add_fast_option(parser)        --fast: the simulated bus on virtual time, as fast as the CPU allows
  pace(host, fast)               without --fast the simulated bus stays on its virtual clock and the host
                                 paces it to wall time, so motion takes its real time and ESTOP lands mid-move
"""

from __future__ import annotations

from pathlib import Path

from cdpr_printer.host.host import Host

FAST_HELP = "simulated bus: run on virtual time as fast as the CPU allows (default: wall time)"


def add_fast_option(parser) -> None:
    parser.add_argument("--fast", action="store_true", help=FAST_HELP)


def pace(host: Host, fast: bool) -> None:
    if not fast:
        host.realtime = True


def time_base(fast: bool) -> str:
    """How the banner names the clock."""
    return "virtual time" if fast else "wall time"


def add_state_args(p) -> None:
    p.add_argument("--state-dir", type=Path, default=None,
                   help="home calibration, job state and logs (default: $XDG_STATE_HOME/cdpr-printer)")
    p.add_argument("--sim-fault", action="append", default=[], metavar="KIND:NODE@SECONDS",
                   help="simulated bus: inject a fault (fault, heartbeat, late-tpdo, sdo-abort); repeatable")
    p.add_argument("--log", type=Path, default=None, help="run log file (default: STATE_DIR/logs/<command>-<time>.log)")
