"""Supervision as a pure function: one snapshot per case, no bus. Expected values worked out by hand."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.bus.supervision import Limits, ProblemKind, Screen, Snapshot, host_stop, supervise, underrun
from cdpr_printer.config.machine import Bus, BusChannel, DriveAxis

N = 3
NODES = (11, 12, 13)
OK_SW = 0x0237  # OPERATION ENABLED, voltage enabled, remote, target reached
LIMITS = Limits(lateness_limit_s=0.004, missed_tpdo_limit=1, following_error_window_rad=0.05,
                heartbeat_period_s=0.1, heartbeat_timeout_s=0.25, max_step_rad=np.full(N, 0.01),
                underrun_speed_rad_s=np.full(N, 0.2), period_s=0.004)


def healthy(**changes) -> Snapshot:
    """Cycle 100 at t = 1 s: every node answered, enabled, on target, heard 50 ms ago; targets still."""
    s = Snapshot(cycle=100, now_s=1.0, late_s=0.0001, node_ids=NODES, statusword=np.full(N, OK_SW),
                 position_rad=np.array([1.0, 2.0, 3.0]), target_prev_rad=np.array([1.0, 2.0, 3.0]),
                 missed=np.zeros(N, dtype=np.int64), new_sync=True, sync_cycle=99,
                 last_heartbeat_s=np.full(N, 0.95), emcy=[], target_last_rad=np.array([1.0, 2.0, 3.0]),
                 target_rad=np.array([1.0, 2.0, 3.0]))
    return replace(s, **changes)


def test_a_healthy_snapshot_is_no_problem():
    assert supervise(healthy(), LIMITS) is None


def test_late_host_comes_first_and_names_no_node():
    p = supervise(healthy(late_s=0.0061, emcy=[(1, 0x2310, "continuous over-current", 0.99)]), LIMITS)
    assert p.kind is ProblemKind.LATE_HOST and p.axis is None and p.node is None
    assert p.value == 0.0061 and p.limit == 0.004 and p.cycle == 100
    assert "host late by 6.100 ms (limit 4.000 ms)" in p.text


def test_emcy_names_the_node_and_carries_the_code():
    p = supervise(healthy(emcy=[(2, 0x8611, "following error", 0.998)]), LIMITS)
    assert p.kind is ProblemKind.EMCY and p.axis == 2 and p.node == 13 and p.code == 0x8611
    assert p.text == "EMCY 0x8611 (following error), statusword 0x0237"


def test_statusword_that_left_operation_enabled():
    sw = np.full(N, OK_SW)
    sw[1] = 0x0218  # FAULT
    p = supervise(healthy(statusword=sw), LIMITS)
    assert p.kind is ProblemKind.STATUSWORD and p.node == 12 and p.value == 0x0218
    assert p.text == "statusword 0x0218: left OPERATION ENABLED for FAULT"


def test_following_error_beyond_the_window():
    # target 2.0 rad, position 1.93 rad: error +0.07 rad > 0.05 rad
    p = supervise(healthy(position_rad=np.array([1.0, 1.93, 3.0])), LIMITS)
    assert p.kind is ProblemKind.FOLLOWING_ERROR and p.node == 12
    assert p.value == pytest.approx(0.07) and p.limit == 0.05
    assert "following error +0.07000 rad" in p.text


def test_following_error_is_not_judged_on_a_stale_answer():
    missed = np.array([0, 1, 0])  # node 12 one SYNC behind: within missed_tpdo_limit 1, its position is old
    assert supervise(healthy(position_rad=np.array([1.0, 1.93, 3.0]), missed=missed), LIMITS) is None


def test_missed_tpdos_beyond_the_limit():
    p = supervise(healthy(missed=np.array([0, 0, 3])), LIMITS)
    assert p.kind is ProblemKind.MISSED_TPDO and p.node == 13 and p.value == 3 and p.limit == 1
    assert p.text == "no TPDO answered the SYNC of cycle 99 nor the 2 before it (missed_tpdo_limit 1)"
    # counted once per SYNC: without a new SYNC the count is not judged again
    assert supervise(healthy(missed=np.array([0, 0, 3]), new_sync=False,
                             position_rad=np.array([1.0, 2.0, 3.0])), LIMITS) is None


def test_one_missed_tpdo_with_limit_zero_says_late_or_missing():
    p = supervise(healthy(missed=np.array([1, 0, 0])), replace(LIMITS, missed_tpdo_limit=0))
    assert p.node == 11 and p.text == "no TPDO answered the SYNC of cycle 99 (late or missing)"


def test_heartbeat_lost_after_the_consumer_time():
    heard = np.array([0.95, 0.70, 0.95])  # node 12 silent for 1.0 - 0.70 = 0.30 s > 0.25 s
    p = supervise(healthy(last_heartbeat_s=heard), LIMITS)
    assert p.kind is ProblemKind.HEARTBEAT_LOST and p.node == 12
    assert p.value == pytest.approx(0.30) and p.limit == 0.25
    assert p.text == "heartbeat lost: none for 0.300 s (consumer time 0.25 s)"
    # 0.24 s of silence is within the consumer time; without heartbeats nothing is watched
    assert supervise(healthy(last_heartbeat_s=np.array([0.95, 0.76, 0.95])), LIMITS) is None
    assert supervise(healthy(last_heartbeat_s=heard), replace(LIMITS, heartbeat_period_s=0.0)) is None


def test_target_jump_above_one_period_at_top_speed():
    p = supervise(healthy(target_rad=np.array([1.0, 2.0, 3.015])), LIMITS)  # 0.015 rad > 0.01 rad
    assert p.kind is ProblemKind.TARGET_JUMP and p.node == 13
    assert p.value == pytest.approx(0.015) and p.limit == 0.01
    assert supervise(healthy(target_rad=np.array([1.0, 2.0, 3.009])), LIMITS) is None


def test_nan_target_is_a_jump():
    p = supervise(healthy(target_rad=np.array([np.nan, 2.0, 3.0])), LIMITS)
    assert p.kind is ProblemKind.TARGET_JUMP and p.node == 11 and np.isnan(p.value)


def test_order_emcy_before_statusword_before_following_error():
    sw = np.array([OK_SW, 0x0218, OK_SW])
    pos = np.array([0.9, 2.0, 3.0])
    both = healthy(statusword=sw, position_rad=pos)
    assert supervise(both, LIMITS).kind is ProblemKind.STATUSWORD
    assert supervise(replace(both, emcy=[(0, 0x7305, "position encoder error", 0.999)]), LIMITS).kind \
        is ProblemKind.EMCY


def test_underrun_while_moving_names_the_axis_furthest_above_its_limit():
    last, prev = np.array([1.0, 2.002, 3.0]), np.array([1.0, 2.0, 2.9996])
    # speeds 0, 0.002/0.004 = 0.5, 0.0004/0.004 = 0.1 rad/s; limit 0.2: node 12 at 0.5 rad/s
    p = underrun(last, prev, LIMITS, 101, NODES)
    assert p.kind is ProblemKind.UNDERRUN and p.node == 12 and p.cycle == 101
    assert p.value == pytest.approx(0.5) and p.limit == 0.2
    assert "ran dry while moving at 0.500 rad/s" in p.text
    # at 0.1 rad/s the axis counts as at rest: an empty buffer is no underrun
    assert underrun(np.array([1.0, 2.0004, 3.0]), np.array([1.0, 2.0, 3.0]), LIMITS, 101, NODES) is None


def test_host_stop_names_no_node():
    p = host_stop("operator pressed stop", 7)
    assert p.kind is ProblemKind.HOST_STOP and p.node is None and p.text == "operator pressed stop"


def test_limits_from_the_bus_configuration():
    channel = BusChannel(name="can0", interface="virtual", channel="can0", bitrate=1_000_000, fd=False,
                         data_bitrate=0)
    axes = tuple(DriveAxis(axis=f"c{k}", node_id=k, channel="can0", counts_per_rev=2**20, direction=1)
                 for k in (1, 2))
    bus = Bus(period_s=0.004, channels=(channel,), axes=axes, load_ceiling=0.8, velocity_feedforward="none",
              following_error_window_rad=0.05, heartbeat_period_s=0.1, heartbeat_timeout_s=0.25,
              sdo_timeout_s=0.3, state_timeout_s=1.0, simulated=True, sim_process=False)
    lim = Limits.from_bus(bus, np.array([10.0, 20.0]))
    # one 4 ms period at 10 and 20 rad/s, with 5 % margin; an empty buffer above 2 % of top speed
    np.testing.assert_allclose(lim.max_step_rad, [0.042, 0.084])
    np.testing.assert_allclose(lim.underrun_speed_rad_s, [0.2, 0.4])
    assert lim.lateness_limit_s == 0.004  # max_lateness unset: one period


# -- the cycle path's plain-Python screen: it never passes what supervise would stop on ------------------------

CPR = np.array([2**20 / (2 * np.pi), -2**20 / (2 * np.pi), 4096 / (2 * np.pi)])  # counts per rad, signed


def raw_case(target_prev_rad, error_counts, sw, missed, heard_s, late_s, emcy, step_rad):
    """The cycle path's raw feedback and the Snapshot that CycleCore.snapshot builds from the same values."""
    target_prev = np.asarray(target_prev_rad, dtype=float)
    counts = np.rint(target_prev * CPR).astype(np.int64) + np.asarray(error_counts, dtype=np.int64)
    target_last = target_prev + 0.001
    target = target_last + np.asarray(step_rad, dtype=float)
    snap = Snapshot(cycle=100, now_s=1.0, late_s=late_s, node_ids=NODES, statusword=np.asarray(sw, dtype=np.int64),
                    position_rad=counts / CPR, target_prev_rad=target_prev, missed=np.asarray(missed, dtype=np.int64),
                    new_sync=True, sync_cycle=99, last_heartbeat_s=np.asarray(heard_s, dtype=float), emcy=emcy,
                    target_last_rad=target_last, target_rad=target)
    raw = dict(late_s=late_s, emcy=emcy, answered=not np.any(snap.missed), statusword=[int(v) for v in sw],
               position_counts=counts.tolist(), target_prev_counts=(target_prev * CPR).tolist(), now_s=1.0,
               last_heartbeat_s=[float(h) for h in heard_s])
    return snap, raw


def screen_passes(screen, snap, raw) -> bool:
    return screen.clear(**raw) and screen.steps_ok(snap.target_rad, snap.target_last_rad)


def test_the_screen_passes_a_healthy_cycle_and_stops_at_the_window():
    screen = Screen(LIMITS, CPR)
    window_counts = 0.05 * np.abs(CPR)  # 8344.4, 8344.4, 32.6 counts
    for inside in (0, 1):  # just inside and just beyond the following-error window, on the coarse encoder
        error = [0, 0, int(np.floor(window_counts[2])) + (1 - inside) * 2]
        snap, raw = raw_case([1.0, 2.0, 3.0], error, [OK_SW] * 3, [0, 0, 0], [0.95] * 3, 0.0001, [], [0.0] * 3)
        assert screen_passes(screen, snap, raw) is bool(inside)
        assert (supervise(snap, LIMITS) is None) is bool(inside)
    snap, raw = raw_case([1.0, 2.0, 3.0], [0, 0, 0], [OK_SW, 0x0233, OK_SW], [0] * 3, [0.95] * 3, 0.0001, [], [0.0] * 3)
    assert not screen_passes(screen, snap, raw)  # SWITCHED ON, not OPERATION ENABLED


def mostly(healthy, *others, weight=60):
    """A value drawn mostly healthy: the healthy one `weight` times as often as each of the others."""
    return st.sampled_from([healthy] * weight + list(others))


@given(target=st.lists(st.floats(-20.0, 20.0), min_size=N, max_size=N),
       error=st.lists(mostly(0, 1, -1, 32, 33, -33, 8344, 8345, -8345, 20000, weight=30), min_size=N, max_size=N),
       sw=st.lists(mostly(OK_SW, 0x0637, 0x0233, 0x0218, 0x1237, 0x0227), min_size=N, max_size=N),
       missed=st.lists(mostly(0, 1, 2), min_size=N, max_size=N),
       heard=st.lists(mostly(0.95, 0.75, 0.7499999, 0.74, 0.0), min_size=N, max_size=N),
       late=mostly(0.0001, 0.0, 0.004, 0.0040001, 0.01, weight=30),
       emcy=mostly([], [(1, 0x2310, "continuous over-current", 0.99)]),
       step=st.lists(mostly(0.0, 0.005, -0.0099, 0.01, 0.0100001, -0.02, np.nan, weight=30), min_size=N, max_size=N))
@settings(max_examples=400, deadline=None)
def test_the_screen_passes_nothing_supervise_would_stop_on(target, error, sw, missed, heard, late, emcy, step):
    snap, raw = raw_case(target, error, sw, missed, heard, late, emcy, step)
    if screen_passes(Screen(LIMITS, CPR), snap, raw):
        assert supervise(snap, LIMITS) is None
