"""The loads the host queues for the simulated winches (sim/load_plan.py): rows stepped one per period."""

from __future__ import annotations

import numpy as np

from cdpr_printer.sim.load_plan import LoadPlan

PERIOD = 0.004


def steps(plan: LoadPlan, times, n: int = 3) -> list[list[float]]:
    load = np.zeros(n)
    out = []
    for t in times:
        plan.advance(t, load)
        out.append(load.tolist())
    return out


def test_rows_start_at_the_first_step_due_and_the_last_row_stays():
    plan = LoadPlan(PERIOD)
    plan.add(0.012, np.array([[1.0, 2.0], [3.0, 4.0]]))
    # steps at 4, 8, 12, 16, 20 ms: the plan is due from the step at 12 ms (half a period of slack: 10 ms on)
    got = steps(plan, [0.004, 0.008, 0.012, 0.016, 0.020])
    assert got == [[0, 0, 0], [0, 0, 0], [1, 2, 0], [3, 4, 0], [3, 4, 0]]
    assert not plan  # spent: its last row stays in the load


def test_a_later_plan_once_due_replaces_the_earlier_one():
    plan = LoadPlan(PERIOD)
    plan.add(0.004, np.array([[1.0], [2.0], [3.0], [4.0]]))
    plan.add(0.012, np.array([[10.0], [20.0]]))
    got = [row[0] for row in steps(plan, [0.004, 0.008, 0.012, 0.016, 0.020], n=1)]
    assert got == [1.0, 2.0, 10.0, 20.0, 20.0]


def test_clear_forgets_every_plan():
    plan = LoadPlan(PERIOD)
    plan.add(0.0, np.array([[5.0]]))
    plan.clear()
    assert not plan and steps(plan, [0.004], n=1) == [[0.0]]
