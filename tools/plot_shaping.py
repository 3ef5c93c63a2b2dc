"""Plot `tools/bench_shaping.py --json` output: error against print time, one point per case and platform.

  python tools/plot_shaping.py RESULT.json [--out DIR]

One PNG per target (`shaping_circle.png`, `shaping_disc.png`), two panels: the vibration error (RMS of the
distance to the path above 5 Hz) and the distance to the path (RMS) against print time, each point a case
(a–d, by marker) on a platform (by colour), labelled with its case letter. Cases that did not run are left out
and listed in the title. Needs matplotlib (the `plot` extra: pip install cdpr-printer[plot]).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cdpr_printer.plots import PlotError, _pyplot

MARKERS = {"a": "o", "b": "s", "c": "^", "d": "D"}
PANELS = (("vibration_rms_um", "vibration error, RMS above 5 Hz (µm)"),
          ("contour_rms_um", "distance to the path, RMS (µm)"))


def plot_target(rows: list[dict], target: str, path: Path) -> Path:
    """The figure of one target from bench_shaping's rows; returns its path."""
    plt = _pyplot()
    ok = [r for r in rows if r["target"] == target and r["status"] == "ok"]
    missing = sorted({f"{r['platform']} ({r['case']})" for r in rows if r["target"] == target and r not in ok})
    platforms = list(dict.fromkeys(r["platform"] for r in rows))
    colours = {p: f"C{i}" for i, p in enumerate(platforms)}
    fig, axes = plt.subplots(1, len(PANELS), figsize=(11, 4.5))
    for ax, (key, label) in zip(axes, PANELS, strict=True):
        for r in ok:
            ax.scatter(r["print_time_s"], r[key], marker=MARKERS[r["case"]], color=colours[r["platform"]], s=50,
                       label=f"{r['platform']} ({r['case']}) {r['label']}")
            ax.annotate(r["case"], (r["print_time_s"], r[key]), textcoords="offset points", xytext=(6, 4))
        ax.set_xlabel("print time (s)")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.margins(x=0.2, y=0.15)
        ax.grid(True, alpha=0.3)
    if ok:
        axes[0].legend(fontsize=7, loc="best")
    title = f"Input shaping on the twin: {target}"
    if missing:
        title += f" (not run: {', '.join(missing)})"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", help="the JSON file of bench_shaping.py --json")
    ap.add_argument("--out", default=".", help="directory for the PNGs (default: here)")
    args = ap.parse_args(argv)
    try:
        doc = json.loads(Path(args.result).read_text())
    except (OSError, json.JSONDecodeError) as e:
        print(f"{args.result}: cannot read the bench's JSON: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        for target in dict.fromkeys(r["target"] for r in doc["rows"]):
            print(plot_target(doc["rows"], target, out / f"shaping_{target}.png"))
    except (PlotError, OSError) as e:
        print(f"plot_shaping: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
