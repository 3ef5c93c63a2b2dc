"""The platform's modes over the printing box, per axis, for both platforms (docs/twin.md, "Modes across the
workspace").

    python3 tools/plot_modes.py [--config machine.cfg] [--step MM] [--plot DIR]

Prints, per platform, each axis's mode (the one an acceleration along it excites most) over a grid of the box
at orientation 0, exact (`platform_modes`): frequency and damping ranges, the smallest share of the axis's
effective mass that mode carries, then ModeMap's build time and its query cost per 1000 poses. With --plot
(matplotlib), one figure per platform: each axis's frequency over the box's middle z slice.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from cdpr_printer.config.discovery import shipped_default
from cdpr_printer.config.loader import load_machine
from cdpr_printer.model.modes import AXES, ModeMap, platform_modes, printing_box
from cdpr_printer.model.robot import CableRobot


def grid_poses(machine, step_m: float):
    lo, hi = printing_box(machine)
    axes = [np.linspace(lo[i], hi[i], int(round((hi[i] - lo[i]) / step_m)) + 1) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    poses = np.zeros(nodes.shape[:3] + (6,))
    poses[..., :3] = nodes
    return axes, poses


def timed(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="machine.cfg (default: the shipped one)")
    ap.add_argument("--step", type=float, default=12.5, help="grid step of the exact sweep, mm")
    ap.add_argument("--plot", default=None, help="write modes_<platform>.png here (matplotlib)")
    args = ap.parse_args(argv)
    cfg = args.config or shipped_default()
    rng = np.random.default_rng(0)
    for name in ("init_x", "optim"):
        m = load_machine(cfg, name)
        axes, poses = grid_poses(m, args.step * 1e-3)
        pm = platform_modes(CableRobot(m), poses.reshape(-1, 6))
        f, z = pm.per_axis()
        share = pm.participation / pm.participation.sum(axis=1, keepdims=True)
        picked = np.take_along_axis(share, pm.axis_mode[:, None, :], axis=1)[:, 0, :]
        print(f"{name}: {len(f)} poses, {args.step:g} mm grid over the printing box, orientation 0")
        print("  axis  freq Hz        ζ %          its share of the axis's effective mass (min)")
        for j, a in enumerate(AXES):
            print(f"  {a}     {f[:, j].min():5.1f}–{f[:, j].max():5.1f}   {100 * z[:, j].min():4.2f}–"
                  f"{100 * z[:, j].max():4.2f}    {picked[:, j].min():.2f}")
        build = timed(lambda m=m: ModeMap.build(m), 3)
        mm = ModeMap.build(m)
        lo, hi = printing_box(m)
        q = np.zeros((1000, 6))
        q[:, :3] = lo + (hi - lo) * rng.random((1000, 3))
        query = timed(lambda mm=mm, q=q: mm.axis_modes(q), 50)
        print(f"  ModeMap.build {1e3 * build:.0f} ms ({mm.shape} nodes); "
              f"axis_modes {1e3 * query:.2f} ms per 1000 poses")
        if args.plot:
            plot(name, axes, f.reshape(poses.shape[:3] + (6,)), Path(args.plot))
    return 0


def plot(name, axes, freq, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    k = len(axes[2]) // 2
    fig, grid = plt.subplots(2, 3, figsize=(12, 7), constrained_layout=True)
    ext = [axes[0][0] * 1e3, axes[0][-1] * 1e3, axes[1][0] * 1e3, axes[1][-1] * 1e3]
    for j, ax in enumerate(grid.ravel()):
        im = ax.imshow(freq[:, :, k, j].T, origin="lower", extent=ext, aspect="equal")
        ax.set_title(f"{AXES[j]}: its mode, Hz")
        ax.set_xlabel("platform x, mm")
        ax.set_ylabel("platform y, mm")
        fig.colorbar(im, ax=ax)
    fig.suptitle(f"{name}: modes per axis at platform z = {axes[2][k] * 1e3:.0f} mm")
    path = out / f"modes_{name}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"  wrote {path}")


if __name__ == "__main__":
    raise SystemExit(main())
