"""Thin wrapper: `python tools/calibrate_frame.py ARGS` = `cdpr-printer calibrate frame ARGS`
See docs/calibration.md."""

import sys

from cdpr_printer.cli.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main(["frame", *sys.argv[1:]]))
