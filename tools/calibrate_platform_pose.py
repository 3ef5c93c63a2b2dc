"""Thin wrapper: `python tools/calibrate_platform_pose.py ARGS` = `cdpr-printer calibrate platform-pose ARGS`
See docs/calibration.md."""

import sys

from cdpr_printer.cli.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main(["platform-pose", *sys.argv[1:]]))
