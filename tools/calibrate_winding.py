"""Thin wrapper: `python tools/calibrate_winding.py ARGS` = `cdpr-printer calibrate winding ARGS`
See docs/calibration.md."""

import sys

from cdpr_printer.cli.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main(["winding", *sys.argv[1:]]))
