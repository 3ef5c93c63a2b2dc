"""The load torque the host queues for the simulated winches: rows, one per period, from a start time.

    LoadPlan(period_s)
        .add(start_s, rows (K, m))     rows from the first step at or after start_s (clock s), one per step
        .clear()                       forget every plan
        .advance(now_s, load (n,))     one step at clock time now_s: write the row due into load[:m]
        bool(plan)                     any plan left
The host hands the model's load torque (cable tension × winding radius) for the setpoints it queues, and
how far ahead of the drives they are queued, so that each row meets the setpoint it belongs to
(`SimulatedDrives.set_cable_load`). Plans run in the order given; a later one, once due, replaces an
earlier one; the last row of the last plan stays.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class LoadPlan:
    """Queued load rows of the simulated drives; see the module docstring."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self._plans: deque[list] = deque()  # [start time (clock s), rows (K, m), index of the row last applied]

    def __bool__(self) -> bool:
        return bool(self._plans)

    def add(self, start_s: float, rows: np.ndarray) -> None:
        self._plans.append([start_s, rows, -1])

    def clear(self) -> None:
        self._plans.clear()

    def advance(self, now_s: float, load: np.ndarray) -> None:
        """One step at now_s: the row of the plan due now into load[:m] (a step is due half a period early,
        so that a start time on the period grid is met in spite of rounding)."""
        plans = self._plans
        due = now_s + 0.5 * self.period_s
        while len(plans) > 1 and plans[1][0] <= due:
            plans.popleft()
        if plans and plans[0][0] <= due:
            plan = plans[0]
            rows = plan[1]
            plan[2] = k = min(plan[2] + 1, rows.shape[0] - 1)
            load[: rows.shape[1]] = rows[k]
            if k == rows.shape[0] - 1 and len(plans) == 1:
                plans.clear()
