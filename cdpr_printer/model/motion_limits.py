"""The cable robot as the planner sees it: `CableRobotLimits`, a `motion.protocols.MotionModel`.

`limit_moves(samples)` checks the sampled platform poses (N, 6) against `CableRobot.check_poses` (tension
distribution within [t_min + margin, t_max − margin], cable on the disks, motor torque) and caps each move's
path speed and acceleration so that no winch turns faster than `speed_max_rad_s` or accelerates harder than
`accel_max_rad_s2`: with w the largest winch rate per unit of path (rad per path unit, over the move's
samples and the 8 winches), speed ≤ speed_max / w and accel ≤ accel_max / w.

The pose cache: a cell is cell_m × cell_rad per axis of the platform pose. A pose whose cell's first pose
passed with a tension margin of at least the configured one plus _CELL_SAFETY_* × (the farthest a pose in
the cell can be from it, √3 cells) is not checked again. Measured with machine.cfg over the printing box on
a 5 mm grid and 0.01 rad steps: the margin changes by at most 0.09 N/mm and 43 N/rad; the figures below are
about twice and 1.2 times that (5.2 N of room with the default cells). The first pose's 8 × 6 Jacobian
stands for the cell's winch rates, raised by _CELL_RATE_FACTOR: over 17.3 mm the largest winch rate per
unit path changed by at most 2.7 %. Capacity and torque are taken to hold across a cell that passed (cable
lengths change by ≤ 17 mm in it). Those verdicts depend on the tension limits and the reference tension, so
the cache is emptied whenever one of them differs from the values it was filled with (`SET_PRELOAD` changes
`CableRobot.t_ref_n` in place).

With reject_infeasible=False (the pre-flight check, which verifies the sampled output itself) no pose is
rejected and nothing is cached: every pose's winch rates are its own, so the speeds are the exact ones.
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_printer.model.robot import LIMIT_UNITS, CableRobot
from cdpr_printer.motion.protocols import MoveFailure, MoveLimits, PathSamples

_CELL_SAFETY_N_PER_M = 200.0
_CELL_SAFETY_N_PER_RAD = 50.0
_CELL_RATE_FACTOR = 1.05
_CACHE_CELLS = 50_000


class CableRobotLimits:
    """`MotionModel` of a `CableRobot` with winch speed (rad/s, None for none) and acceleration (rad/s², None
    or 0 for none) limits; cell_m / cell_rad size the pose cache (see the module text)."""

    def __init__(self, robot: CableRobot, speed_max_rad_s: float | None, accel_max_rad_s2: float | None = None,
                 *, reject_infeasible: bool = True, cell_m: float = 0.01, cell_rad: float = 0.02):
        self.robot = robot
        self.speed_max_rad_s = speed_max_rad_s
        self.accel_max_rad_s2 = accel_max_rad_s2 or None
        self.reject_infeasible = reject_infeasible
        self.cell_m = cell_m
        self.cell_rad = cell_rad
        self.checked_poses = 0  # poses sent to `CableRobot.check_poses`
        self._jacobians: dict = {}  # cache cell -> (8, 6) winch-rate Jacobian at its first pose
        self._filled_with: tuple = ()

    @classmethod
    def of(cls, robot: CableRobot, *, reject_infeasible: bool = True) -> CableRobotLimits:
        """The limits machine.cfg gives the robot's machine: motor.speed_max and motion.winch_max_accel."""
        m = robot.machine
        return cls(robot, m.motor.speed_max_rad_s, m.motion.winch_max_accel_rad_s2,
                   reject_infeasible=reject_infeasible)

    def limit_moves(self, samples: PathSamples) -> MoveLimits:
        rates, failure = self._winch_rates(samples)
        worst = np.zeros(samples.moves)
        np.maximum.at(worst, samples.move, rates)
        speed = np.full(samples.moves, math.inf)
        accel = np.full(samples.moves, math.inf)
        moving = worst > 0.0
        with np.errstate(over="ignore"):  # a rate of a few 1e-308 rad per path unit is no cap (inf)
            if self.speed_max_rad_s is not None:
                speed[moving] = self.speed_max_rad_s / worst[moving]
            if self.accel_max_rad_s2 is not None:
                accel[moving] = self.accel_max_rad_s2 / worst[moving]
        return MoveLimits(speed, accel, failure)

    def _limits_now(self) -> tuple:
        r = self.robot
        # t_ref_n may be one tension or one per cable (an array): compared as a tuple of floats
        return (tuple(np.atleast_1d(r.t_ref_n).astype(float).tolist()), r.t_min_n, r.t_max_n, r.margin_n,
                r.torque_max_nm, r.method)

    def _winch_rates(self, samples: PathSamples) -> tuple[np.ndarray, MoveFailure | None]:
        """The largest winch rate per unit of path (N,) at each sample, and the first rejected sample.

        A pose in a cache cell whose first pose passed with room to spare is not checked again, and its winch
        rates come from that pose's Jacobian; the others are checked one by one."""
        robot = self.robot
        poses, per_s = samples.poses, samples.rates
        if not self.reject_infeasible:
            return np.abs(robot.winch_rates(poses, per_s)).max(axis=1), None
        cache = self._jacobians
        limits = self._limits_now()
        if limits != self._filled_with:
            cache.clear()
            self._filled_with = limits
        rates = np.empty(len(poses))
        cells = np.floor(np.concatenate([poses[:, :3] / self.cell_m, poses[:, 3:] / self.cell_rad],
                                        axis=1)).astype(np.int64)
        keys = list(map(tuple, cells.tolist()))
        found = [cache.get(k) for k in keys]
        hit = np.array([j is not None for j in found])
        miss = np.arange(len(poses))
        if hit.any():
            h = np.flatnonzero(hit)
            jac = np.stack([found[i] for i in h])  # (H, 8, 6)
            rates[h] = np.abs(np.einsum("hij,hj->hi", jac, per_s[h])).max(axis=1) * _CELL_RATE_FACTOR
            miss = np.flatnonzero(~hit)
        if miss.size == 0:
            return rates, None
        check = robot.check_poses(poses[miss])
        self.checked_poses += miss.size
        bad = np.flatnonzero(~check.ok)
        if bad.size:
            return rates, self._failure(samples, int(miss[bad[0]]), str(check.reason[bad[0]]))
        new = []
        safety = _CELL_SAFETY_N_PER_M * math.sqrt(3.0) * self.cell_m + \
            _CELL_SAFETY_N_PER_RAD * math.sqrt(3.0) * self.cell_rad
        seen = set()
        for j in np.flatnonzero(check.margin_n >= robot.margin_n + safety).tolist():
            key = keys[miss[j]]
            if key not in seen and key not in cache:
                seen.add(key)
                new.append((key, int(miss[j])))
        # one call: the rates along the moves at the checked poses, and the Jacobians of new cache cells
        # (winch rates are linear in the pose rate, so the six unit rates give the 8 × 6 Jacobian)
        stack_poses = poses[miss]
        stack_rates = per_s[miss]
        if new:
            rows = np.array([i for _, i in new])
            stack_poses = np.concatenate([stack_poses, np.repeat(poses[rows], 6, axis=0)])
            stack_rates = np.concatenate([stack_rates, np.tile(np.eye(6), (rows.size, 1))])
        out = robot.winch_rates(stack_poses, stack_rates)
        rates[miss] = np.abs(out[:miss.size]).max(axis=1)
        if new:
            if len(cache) + len(new) > _CACHE_CELLS:
                cache.clear()
            jac = out[miss.size:].reshape(len(new), 6, -1).transpose(0, 2, 1)
            for (key, _), jj in zip(new, jac, strict=True):
                cache[key] = jj
        return rates, None

    def _failure(self, samples: PathSamples, k: int, reason: str) -> MoveFailure:
        """What the model says about the rejected sample k, with the amount past the limit."""
        ev = self.robot.evaluate(samples.poses[k:k + 1])
        limit, cable = str(ev.kind[0]), int(ev.cable[0])
        return MoveFailure(sample=k, move=int(samples.move[k]), limit=limit, joint=cable,
                           joint_name=f"cable {cable + 1}" if cable >= 0 else "no single cable",
                           amount=float(ev.amount[0]), unit=LIMIT_UNITS.get(limit, ""), reason=reason)
