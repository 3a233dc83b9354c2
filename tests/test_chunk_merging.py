"""Merge strategies (ours and the baselines) on cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime.action_chunk import GridChunk
from fp_adapter.runtime.chunk_merging import (
    DTWMerger,
    LatestOnlyMerger,
    MergeContext,
    SequentialMerger,
    TemporalEnsembleMerger,
    WaypointQueue,
    WeightedAverageMerger,
    _blend_poses,
    _min_jerk,
    crossfade,
    make_merger,
)
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, matrix_to_rotvec, quat_to_matrix

DT = 0.02
Q0 = matrix_to_quat(np.eye(3))


def chunk(n0, n, x0=0.0, vx=0.0, t_obs=None, cid=1):
    t = DT * (n0 + np.arange(n))
    poses = np.tile(np.r_[0.0, 0.0, 0.3, Q0], (n, 1))
    poses[:, 0] = x0 + vx * (t - t[0])
    return GridChunk(t=t, poses=poses, gripper=np.full(n, np.nan), t_obs=t[0] if t_obs is None
                     else t_obs, dt=DT, n0=n0, chunk_id=cid)


def ctx(n_now, queue=None, consumed=1, hist=None):
    ht, hp = (np.zeros(0), np.zeros((0, 7))) if hist is None else hist
    return MergeContext(n_now * DT, DT, ht, hp, consumed, queue, 1e-3)


def test_latest_only_trusts_the_timestamps():
    q = LatestOnlyMerger().merge(chunk(10, 20, vx=0.1), ctx(15))
    assert q.t[0] == pytest.approx(16 * DT) and q.poses[0, 0] == pytest.approx(0.1 * 6 * DT)


def test_weighted_average_blends_overlaps_0p3_old_0p7_new():
    m = WeightedAverageMerger()
    old = m.merge(chunk(10, 10, x0=1.0), ctx(10))  # covers due times 11..19
    new = m.merge(chunk(12, 20, x0=2.0, cid=2), ctx(12, queue=old))
    assert new.t[0] == pytest.approx(13 * DT)
    overlap = new.t <= 19 * DT + 1e-9
    assert np.allclose(new.poses[overlap, 0], 0.3 * 1.0 + 0.7 * 2.0)
    assert np.allclose(new.poses[~overlap, 0], 2.0)


def test_temporal_ensemble_uses_exponential_weights_oldest_first():
    m = TemporalEnsembleMerger(m=math.log(2.0))  # weights 1, 1/2, 1/4
    for i, x in enumerate((0.0, 1.0, 2.0)):
        q = m.merge(chunk(10, 30, x0=x, cid=i), ctx(11 + i))
    assert q.t[0] == pytest.approx(14 * DT)
    assert q.poses[0, 0] == pytest.approx((0 * 1 + 1 * 0.5 + 2 * 0.25) / 1.75)
    q2 = m.merge(chunk(10, 30, x0=2.0, cid=2), ctx(13))  # the same chunk again: not re-counted
    assert q2.poses[0, 0] == pytest.approx(q.poses[0, 0])


def test_sequential_plays_the_chunk_from_its_start_now():
    m = make_merger("sequential")
    assert isinstance(m, SequentialMerger) and m.blocking
    q = m.merge(chunk(10, 5, x0=0.4), ctx(30))
    assert q.t[0] == pytest.approx(31 * DT) and q.poses[0, 0] == 0.4 and len(q) == 5
    with pytest.raises(ValueError):
        make_merger("fifo")


def test_dtw_merger_enters_at_the_aligned_index_and_retimes():
    ch = chunk(50, 40, x0=0.5, vx=0.05)
    lag = 12  # the history ends where the chunk's waypoint 12 is
    th = DT * (50 + np.arange(lag + 1)) - 0.0
    hp = ch.poses[: lag + 1]
    m = DTWMerger(blend_s=0.0)
    q = m.merge(ch, ctx(62, consumed=14, hist=(th, hp)))
    assert m.last.k_star == lag and m.last.entry == lag + 1
    assert q.t[0] == pytest.approx(63 * DT) and np.allclose(q.poses[0], ch.poses[lag + 1])
    assert np.allclose(q.v[0], [0.05, 0, 0])


def test_crossfade_is_the_minimum_jerk_convex_combination():
    old = WaypointQueue.build(DT * np.arange(1, 40), np.tile(np.r_[1.0, 0, 0.3, Q0], (39, 1)),
                              np.full(39, np.nan), DT, 0.0, "global", 0)
    t = DT * np.arange(1, 40)
    new = np.tile(np.r_[2.0, 0, 0.3, Q0], (39, 1))
    out = crossfade(old, t, new, 0.0, 0.3)
    s = _min_jerk(t / 0.3)
    assert np.allclose(out[:, 0], (1 - s) * 1.0 + s * 2.0)
    assert out[0, 0] - 1.0 < 3e-3 and np.allclose(out[15:, 0], 2.0)  # joined after 0.3 s
    assert np.all((out[:, 0] >= 1.0) & (out[:, 0] <= 2.0))
    assert np.array_equal(crossfade(None, t, new, 0.0, 0.3), new)


def test_pose_average_of_rotations():
    qa = matrix_to_quat(axis_angle_to_matrix([0, 0, 1], 0.2))
    qb = -matrix_to_quat(axis_angle_to_matrix([0, 0, 1], 0.6))  # other hemisphere: aligned first
    m = _blend_poses([np.r_[0, 0, 0, qa], np.r_[1, 2, 3, qb]], [1.0, 1.0])
    assert np.allclose(m[:3], [0.5, 1.0, 1.5])
    assert np.allclose(matrix_to_rotvec(quat_to_matrix(m[3:])), [0, 0, 0.4])
