"""The planner's bounded look-ahead as `serve` uses it (Marlin's block buffer): `lookahead_moves` and
`commit_moves`, the queue depth `queued_moves`, and the sampled output of a commit-as-you-go plan."""

from __future__ import annotations

import numpy as np
import pytest
from machines import make_planner

from cdpr_printer.motion.trajectory import SetpointBlock


def zigzag(n: int, z_m: float = 0.2) -> list[np.ndarray]:
    """n tip targets 5 mm apart in X, alternating 2 mm in Y: a corner at every move."""
    return [np.array([0.005 * (i + 1), 0.002 * ((i + 1) % 2), z_m, 0.0, 0.0, 0.0]) for i in range(n)]


def test_commit_as_you_go_keeps_the_queue_full_and_releases_one_move_per_move():
    planner, blocks = make_planner(lookahead_moves=8, commit_moves=1)
    planner.set_position([0.0, 0.0, 0.2, 0.0, 0.0, 0.0], 0.0)
    depth, released = [], []
    for i, target in enumerate(zigzag(30)):
        planner.add_move(target, 0.0001 * (i + 1), 0.05, line_no=i + 1)
        depth.append(planner.queued_moves)
        released.append(len(blocks))
    # Marlin's block buffer: it fills up to its size, then each new move releases exactly the oldest one
    assert depth == list(range(1, 8)) + [7] * 23
    assert released == [0] * 7 + list(range(1, 24))
    # each released block ends in the move that was oldest in the queue
    for k, block in enumerate(blocks, start=1):
        assert int(block.line_no[-1]) in (k, k + 1), (k, block.line_no[-1])


def test_the_default_releases_half_the_queue_when_it_fills():
    planner, blocks = make_planner(lookahead_moves=8)
    planner.set_position([0.0, 0.0, 0.2, 0.0, 0.0, 0.0], 0.0)
    depth = []
    for i, target in enumerate(zigzag(16)):
        planner.add_move(target, 0.0, 0.05, line_no=i + 1)
        depth.append(planner.queued_moves)
    assert depth == [1, 2, 3, 4, 5, 6, 7, 4, 5, 6, 7, 4, 5, 6, 7, 4]
    assert len(blocks) == 3


@pytest.mark.parametrize("lookahead", [4, 16])
def test_a_commit_as_you_go_plan_is_one_continuous_trajectory_within_the_limits(lookahead):
    planner, blocks = make_planner(lookahead_moves=lookahead, commit_moves=1)
    start = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    planner.set_position(start, 0.0)
    targets = zigzag(40)
    for i, target in enumerate(targets):
        planner.add_move(target, 0.0001 * (i + 1), 0.1, line_no=i + 1)
    planner.flush()
    out = SetpointBlock.concatenate(blocks)
    period = planner.period_s
    assert np.allclose(np.diff(out.t_s), period)  # one sample per control period, no gap, no overlap
    tips = out.poses[:, :3] + planner.tool_offset_m  # no tilt: the tip is the platform plus the offset
    assert np.allclose(tips[-1], targets[-1][:3], atol=1e-9)  # ends at the last target
    assert np.abs(out.velocities[-1]).max() < 1e-9  # at rest
    speed = np.linalg.norm(out.velocities[:, :3], axis=1)
    assert speed.max() <= 0.1 + 1e-9  # the feed rate caps every sample
    # the velocity is continuous: no sample-to-sample jump beyond what the acceleration limit allows
    dv = np.linalg.norm(np.diff(out.velocities[:, :3], axis=0), axis=1)
    assert dv.max() <= planner.accel_m_s2 * period * (1 + 1e-6) + 1e-9
    assert out.e_m[-1] == pytest.approx(0.0040, abs=1e-12)  # every move's filament, once
