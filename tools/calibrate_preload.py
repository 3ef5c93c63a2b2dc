"""Thin wrapper: `python tools/calibrate_preload.py ARGS` = `cdpr-printer calibrate preload ARGS`
See docs/calibration.md."""

import sys

from cdpr_printer.cli.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main(["preload", *sys.argv[1:]]))
