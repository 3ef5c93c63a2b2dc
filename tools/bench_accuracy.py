"""Circle accuracy under real-world error, with and without the kinematic calibration (issue 15's targets).

  python tools/bench_accuracy.py [--seeds 1 2 3 4 5] [--platform optim init_x] [--config machine.cfg] [--json]

For each platform and seed: the §4 circle, preload 2, elastic + dynamic compensation, the twin mismatched
by every error option (anchors 0.5 mm, pulleys 1 mm, winding radii 0.05 mm, E 5 %, mass 3 %) and the
tracker's 21 µm noise, once on machine.cfg's model and once after `circle-test --calibrate`. Errors are
those of point 1's true position (the tracker's noise, 21 µm per coordinate, would add ≈ 21 µm RMS and
≈ 70 µm max to any run); the tracker's own reading is listed beside them.
Targets (optim, the issue's closing note): after calibration circular RMS ≤ 20 µm and max ≤ 50 µm on every
seed, and better than without it. Not a timed test: about 12 s per seed and platform.
"""

from __future__ import annotations

import argparse
import json

from cdpr_printer.config.loader import load_machine
from cdpr_printer.twin.circle import CircleSpec, run_circle
from cdpr_printer.twin.laser_tracker import TRACKER_ACCURACY_M
from cdpr_printer.twin.mismatch import Mismatch

ERRORS = dict(anchor_m=0.5e-3, pulley_m=1e-3, radius_m=0.05e-3, youngs_rel=0.05, mass_rel=0.03)
TARGET_RMS_UM, TARGET_MAX_UM = 20.0, 50.0


def one(machine, platform: str, seed: int, calibrate: bool) -> dict:
    spec = CircleSpec(platform=platform, preload=2, elastic=True, dynamic=True, tracker_noise_m=TRACKER_ACCURACY_M,
                      mismatch=Mismatch(seed=seed, **ERRORS), calibrate=calibrate)
    return run_circle(machine, spec).table()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--platform", nargs="+", default=["optim", "init_x"])
    ap.add_argument("--config", default="machine.cfg")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    machine = load_machine(args.config)
    rows, ok = [], True
    print(f"{'platform':8} {'seed':>4}  {'circular true µm (rms / max)':>30}  {'height true µm':>16}  "
          f"{'tracker µm':>12}  calibration")
    for platform in args.platform:
        for seed in args.seeds:
            for cal in (False, True):
                t = one(machine, platform, seed, cal)
                c, h, m = t["circular_true_um"], t["height_true_um"], t["circular_um"]
                cmax = max(c["max"], -c["min"])
                row = {"platform": platform, "seed": seed, "calibrated": cal, "circular_rms_um": c["rms"],
                       "circular_max_um": cmax, "height_rms_um": h["rms"], "height_max_um": max(h["max"], -h["min"]),
                       "tracker_circular_rms_um": m["rms"], "calibration": t["calibration"]}
                rows.append(row)
                note = ""
                if cal:
                    b = t["calibration"]
                    e = b["errors_vs_twin"]
                    note = (f"{b['poses']} poses, residual {b['residual_rms_um']:.1f} µm, E·S "
                            f"{e['es_percent']['after']:+.2f} %, mass {e['mass_percent']['after']:+.2f} %")
                    if platform == "optim":
                        better = c["rms"] < rows[-2]["circular_rms_um"]
                        hit = c["rms"] <= TARGET_RMS_UM and cmax <= TARGET_MAX_UM and better
                        ok &= hit
                        note += "" if hit else "  MISSES THE TARGET"
                label = "calibrated" if cal else "machine.cfg"
                print(f"{platform:8} {seed:4}  {label:>11} {c['rms']:8.1f} / {cmax:7.1f}  "
                      f"{h['rms']:7.1f} / {row['height_max_um']:6.1f}  {m['rms']:12.1f}  {note}")
    if args.json:
        print(json.dumps(rows, indent=2))
    print(f"targets (optim, calibrated: RMS ≤ {TARGET_RMS_UM:g} µm, max ≤ {TARGET_MAX_UM:g} µm, better than "
          f"uncalibrated): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
