"""Thin wrapper: `python tools/calibrate_pulley.py ARGS` = `cdpr-printer calibrate pulley ARGS`;
`python tools/calibrate_pulley.py --winch-axis ARGS` = `cdpr-printer calibrate winch-axis ARGS`
(docs/calibration.md)."""

import sys

from cdpr_printer.cli.calibrate import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    step = "pulley"
    if "--winch-axis" in argv:
        argv.remove("--winch-axis")
        step = "winch-axis"
    raise SystemExit(main([step, *argv]))
