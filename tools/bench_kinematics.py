"""Poses per second of the machine model on one core (README, Performance).

  python tools/bench_kinematics.py [--poses 100000] [--config machine.cfg]

Reports: (1) geometry + winch — frame pulleys (eqs. 1–11), winch pulleys and the exact winding inverse
(eqs. 12–18, 19, 22) at given tensions; (2) the full chain with the exact tension distribution;
(3) the feasibility check used by the planner; (4) the full chain on the numpy reference path.
Targets: ≥ 300 000 and ≥ 1 000 000 poses/s.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the figures claim
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from cdpr_printer.config.loader import load_machine  # noqa: E402
from cdpr_printer.model import kernel  # noqa: E402
from cdpr_printer.model.robot import CableRobot  # noqa: E402
from cdpr_printer.units import MS  # noqa: E402


def best_of(fn, repeat: int) -> tuple[float, float]:
    """The best wall time and the best CPU time of this thread (s): on a shared machine the CPU time shows
    what the code costs when other processes take the core away part of the time."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--config", default="machine.cfg")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    robot = CableRobot(load_machine(args.config))
    rng = np.random.default_rng(0)
    n = args.poses
    poses = np.zeros((n, 6))
    poses[:, :3] = rng.uniform(-0.15, 0.15, (n, 3))
    poses[:, 3:] = rng.uniform(-0.05, 0.05, (n, 3))
    tensions = np.full((n, 8), 30.0)
    rows = [
        ("geometry + winch (given tensions)", lambda: robot.inverse(poses, tensions_n=tensions), 300_000),
        ("full chain, exact tension distribution", lambda: robot.inverse(poses), 1_000_000),
        ("feasibility check (check_poses)", lambda: robot.check_poses(poses), None),
        ("full chain, numpy reference path", lambda: robot.inverse_numpy(poses), None),
    ]
    t0 = time.perf_counter()
    if kernel.load():  # the compiled chain loads (or compiles, the first time) before timing
        robot.inverse(poses[:2])
        print(f"compiled chain loaded in {time.perf_counter() - t0:.2f} s (once per process)")
    path = "compiled chain (model/kernel.py)" if robot.use_kernel else "numpy path (numba not available)"
    print(f"{n} poses, best of {args.repeat}, one thread, {path}")
    for name, fn, target in rows:
        t, cpu = best_of(fn, args.repeat)
        goal = f"(target ≥ {target:,})" if target else ""
        print(f"  {name:42s} {n / t:12,.0f} poses/s  {t / MS:8.1f} ms  (CPU {n / cpu:10,.0f} poses/s) {goal}")


if __name__ == "__main__":
    main()
