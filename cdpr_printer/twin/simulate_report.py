"""What `cdpr-printer simulate` prints and draws of a `SimulateRun` (twin/simulate.py).

    format_report(run) -> str           the text report: the run's figures, per layer, the checks at rest
    write_plots(run, directory) -> [Path]   the path error along the path and in time, per layer (matplotlib)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cdpr_printer.twin.simulate import SimulateRun


def format_report(run: SimulateRun) -> str:
    """The per-layer table (µm) and the totals, for a person."""
    s = run.summary()
    stop = ""
    if run.stopped_by == "max-time":
        stop = f", stopped after {run.spec.max_time_s:g} s of print time (--max-time)"
    elif run.stopped_by == "layers":
        stop = f", stopped after {run.spec.layers} layer(s) (--layers)"
    elif run.stopped_by == "Ctrl-C":
        stop = f", stopped by Ctrl-C after {run.print_time_s:.1f} s of print time: the report covers what ran"
    lines = [f"simulate {run.file}: platform {run.platform}, {run.spec.label}{stop}",
             "  heating not simulated: temperatures are accepted at once "
             f"({len(run.temperatures_set)} temperature command(s))",
             "  tip error at the same time stamp (µm; 3-D, horizontal xy, vertical z) and distance to the path"]
    head = (f"{'layer':>8} {'line':>6} {'z mm':>7} {'samples':>7}  {'3-D rms':>8} {'max':>8}  {'xy rms':>8} "
            f"{'max':>8}  {'z rms':>7} {'max':>7}  {'path rms':>8} {'max':>8}")
    lines.append(head)

    def row(label, line, z, n, st):
        zs = f"{z:7.2f}" if z is not None else f"{'-':>7}"
        return (f"{label:>8} {line:>6} {zs} {n:>7}  {st['error_3d_rms_um']:8.1f} {st['error_3d_max_um']:8.1f}  "
                f"{st['error_horizontal_rms_um']:8.1f} {st['error_horizontal_max_um']:8.1f}  "
                f"{st['error_vertical_rms_um']:7.1f} {st['error_vertical_max_um']:7.1f}  "
                f"{st['contour_3d_rms_um']:8.1f} {st['contour_3d_max_um']:8.1f}")
    for r in s["layers"]:
        lines.append(row(str(r["layer"])[:8], r["first_line"], r["z_mm"], r["samples"], r))
    lines.append(row("all", "", None, s["samples"], s["overall"]))
    if s["extruding"]:
        lines.append(row("printing", "", None, s["extruding_samples"], s["extruding"]))
    unstable = [r["layer"] for r in s["layers"] if r["statically_stable"] is False]
    if unstable:
        lines.append(f"  warning: the platform is statically unstable (negative stiffness) in layer(s) "
                     f"{', '.join(map(str, unstable[:8]))}{' …' if len(unstable) > 8 else ''}: it tips over "
                     "on its cables whatever the controller does (docs/twin.md)")
    shaky = [r for r in s["layers"] if r["closed_loop_stable"] is False]
    if shaky:
        worst = max(shaky, key=lambda r: r["closed_loop_growth_per_s"])
        g = worst["closed_loop_growth_per_s"]
        lines.append(f"  warning: the closed loop (servo + cables + platform) is unstable at rest in layer(s) "
                     f"{', '.join(str(r['layer']) for r in shaky[:8])}{' …' if len(shaky) > 8 else ''}: a "
                     f"{worst['closed_loop_hz']:.1f} Hz mode grows ×{math.exp(g):.2f} per second (layer "
                     f"{worst['layer']}); the servo gains or the cable layout, not the path (docs/twin.md)")
    short = [r for r in s["layers"] if r.get("loss_factor") is not None and r.get("needed_loss_factor") is not None
             and r["loss_factor"] < r["needed_loss_factor"]]
    if short:
        worst = max(short, key=lambda r: r["needed_loss_factor"])
        lines.append(f"  warning: the cables' loss factor {100 * worst['loss_factor']:.2f} % (machine.cfg "
                     f"twin.cable_loss_factor) is below the {100 * worst['needed_loss_factor']:.2f} % the servo "
                     f"needs in layer(s) {', '.join(str(r['layer']) for r in short[:8])}"
                     f"{' …' if len(short) > 8 else ''} (worst: layer {worst['layer']}; docs/twin.md)")
    needed = [r["needed_loss_factor"] for r in s["layers"] if r.get("needed_loss_factor") is not None]
    if needed:
        lines.append(f"  loss factor the servo needs {100 * min(needed):.2f} .. {100 * max(needed):.2f} % over the "
                     "layers (twin.needed_loss_factor at each layer's pose)")
    lo, hi = s["tension_limits_n"]
    v = s["overall"]
    lines += [
        f"  vibration (above 5 Hz) of the distance to the path: 3-D RMS {v['contour_vibration_3d_rms_um']:.2f} µm, "
        f"max {v['contour_vibration_3d_max_um']:.1f} µm; of the same-time error RMS "
        f"{v['error_vibration_3d_rms_um']:.2f} µm",
        f"  lag along the path {s['lag_ms']:.2f} ms (the CSP interpolation delay is in the same-time error)",
        f"  cable tension {s['tension_min_n']:.2f} .. {s['tension_max_n']:.2f} N (limits {lo:g} .. {hi:g} N), "
        f"{s['slack_events']} slack event(s)",
        f"  following error max {s['following_error_max_um']:.1f} µm of cable",
        f"  print time {s['print_time_s']:.1f} s, wall time {s['wall_time_s']:.1f} s "
        f"({s['print_time_s'] / max(s['wall_time_s'], 1e-9):.2f}× real time), {s['lines_read']} lines, "
        f"{run.substeps} twin sub-steps per {s['period_ms']:g} ms period",
    ]
    return "\n".join(lines)


# --- plots ------------------------------------------------------------------------------------------------

def write_plots(run: SimulateRun, directory) -> list[Path]:
    """PNGs in `directory`: the distance to the path along it (`plots.path_errors`), the same-time error's
    parts against time (`plots.error_parts_in_time`) and the per-layer RMS / max bars (`plots.layer_errors`).
    Returns the paths written."""
    from cdpr_printer import plots

    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise plots.PlotError(f"{d}: cannot create the plot directory: {e.strerror}") from None
    stem = "simulate_" + Path(run.file).stem
    out = [plots.path_errors(run.path_s_m, np.linalg.norm(run.contour_m, axis=1), d / f"{stem}_path.png",
                             title=f"Distance of the nozzle tip to the commanded path, {run.spec.label}")]
    changes = run.time_s[np.flatnonzero(np.diff(run.layer)) + 1] if len(run.layer) else np.zeros(0)
    out.append(plots.error_parts_in_time(run.time_s, run.error_m, d / f"{stem}_time.png", marks_s=changes,
                                         title=f"Tip error at the same time stamp, {run.spec.label} "
                                               "(dotted: layer changes)"))
    out.append(plots.layer_errors(run.layers(), d / f"{stem}_layers.png",
                                  title=f"Tip error per layer, {run.spec.label}"))
    return out
