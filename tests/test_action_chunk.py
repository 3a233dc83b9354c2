"""Action chunks: validation of untrusted policy output, resampling onto the 50 Hz grid,
finite-difference rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime.action_chunk import (
    ActionChunk,
    ChunkError,
    matrices_to_quats,
    matrices_to_rotvecs,
    pose_derivatives,
    resample_to_grid,
    rotvecs_to_matrices,
    validate_chunk,
)
from fp_adapter.spatial import (
    axis_angle_to_matrix,
    matrix_to_quat,
    matrix_to_rotvec,
    unit_quats_to_matrices,
)

DOWN = np.diag([1.0, -1.0, -1.0])


def line_chunk(n=10, dt=0.1, t0=0.013, v=(0.05, -0.02, 0.01), wz=0.3):
    t = t0 + dt * np.arange(n)
    poses = np.empty((n, 7))
    poses[:, :3] = np.array([0.5, 0.0, 0.3]) + np.outer(t - t0, v)
    for i, ti in enumerate(t - t0):
        poses[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0, 0, 1], wz * ti) @ DOWN)
    return ActionChunk(t=t, poses=poses, t_obs=t0, gripper=np.linspace(0, 1, n))


def test_valid_chunk_is_copied_and_normalised():
    ch = line_chunk()
    poses = ch.poses.copy()
    poses[3, 3:] *= 1.05  # a rounding-level norm error is normalised
    poses[5, 3:] *= -1.0  # the same rotation, other hemisphere: sign made continuous
    v = validate_chunk(ActionChunk(t=ch.t, poses=poses, t_obs=ch.t_obs))
    assert np.allclose(np.linalg.norm(v.poses[:, 3:], axis=1), 1.0)
    assert np.all(np.sum(v.poses[1:, 3:] * v.poses[:-1, 3:], axis=1) > 0)
    poses[0, 0] = 9.0
    assert v.poses[0, 0] == 0.5


@pytest.mark.parametrize("change, kind", [
    ({"poses": "nan"}, "nonfinite"),
    ({"t": "nan"}, "nonfinite"),
    ({"t_obs": float("inf")}, "nonfinite"),
    ({"poses": "shape"}, "malformed"),
    ({"poses": "empty"}, "malformed"),
    ({"t": "decreasing"}, "malformed"),
    ({"poses": "quat"}, "malformed"),
    ({"t_obs": 5.0}, "malformed"),  # the chunk ends before its own observation
    ({"gripper": "short"}, "malformed"),
    ({"poses": "text"}, "malformed"),
    ({"poses": "far"}, "workspace"),
])
def test_every_bad_chunk_is_rejected_with_its_kind(change, kind):
    ch = line_chunk()
    t, poses, grip, t_obs = ch.t.copy(), ch.poses.copy(), ch.gripper.copy(), ch.t_obs
    what = next(iter(change.values()))
    if "poses" in change:
        if what == "nan":
            poses[4, 1] = np.nan
        elif what == "shape":
            poses = poses[:, :6]
        elif what == "empty":
            poses, t = poses[:0], t[:0]
        elif what == "quat":
            poses[2, 3:] = [0.2, 0.0, 0.0, 0.0]
        elif what == "text":
            poses = "fast"
        elif what == "far":
            poses[7, 0] = 3.0
    if "t" in change:
        if what == "nan":
            t[1] = np.nan
        else:
            t[3] = t[2]
    if "t_obs" in change:
        t_obs = what
    if "gripper" in change:
        grip = grip[:-1]
    with pytest.raises(ChunkError) as exc:
        validate_chunk(ActionChunk(t=t, poses=poses, t_obs=t_obs, gripper=grip),
                       workspace=((-0.9, -0.9, -0.1), (0.9, 0.9, 1.2)))
    assert exc.value.kind == kind


def test_non_chunk_is_malformed():
    with pytest.raises(ChunkError, match="malformed"):
        validate_chunk({"t": [0.0], "poses": [[0, 0, 0, 1, 0, 0, 0]]})


def test_resampling_is_exact_for_constant_velocity_and_on_the_grid():
    ch = validate_chunk(line_chunk())
    g = resample_to_grid(ch, 0.02, chunk_id=3)
    assert g.chunk_id == 3 and g.t_obs == ch.t_obs
    assert np.allclose(g.t / 0.02, np.round(g.t / 0.02), atol=1e-9)
    assert g.t[0] >= ch.t[0] - 1e-12 and g.t[-1] <= ch.t[-1] + 1e-12
    assert g.t[0] - ch.t[0] < 0.02 and ch.t[-1] - g.t[-1] < 0.02
    s = g.t - ch.t_obs
    assert np.allclose(g.poses[:, :3], np.array([0.5, 0.0, 0.3]) + np.outer(s, [0.05, -0.02, 0.01]),
                       atol=1e-12)
    for si, q in zip(s, g.poses[:, 3:], strict=True):
        R = axis_angle_to_matrix([0, 0, 1], 0.3 * si) @ DOWN
        assert np.linalg.norm(matrix_to_rotvec(unit_quats_to_matrices(q[None])[0] @ R.T)) < 1e-9
    assert np.allclose(g.gripper, np.interp(g.t, ch.t, ch.gripper))


def test_resampling_degenerate_chunks():
    # One waypoint, and a span containing no grid time: both become one waypoint, the last pose.
    one = validate_chunk(ActionChunk(t=np.array([0.031]), poses=line_chunk().poses[:1], t_obs=0.0))
    g = resample_to_grid(one, 0.02)
    assert len(g) == 1 and math.isclose(g.t[0], 0.04) and np.isnan(g.gripper[0])
    ch = line_chunk(n=2, dt=0.005, t0=0.021)
    g = resample_to_grid(validate_chunk(ch), 0.02)
    assert len(g) == 1 and math.isclose(g.t[0], 0.04)
    assert np.allclose(g.poses[0], ch.poses[-1])


def test_large_turns_fall_back_to_slerp():
    n = 5
    t = 0.1 * np.arange(n)
    poses = np.zeros((n, 7))
    poses[:, :3] = 0.4
    ang = np.linspace(0, 3.0, n)  # 172 degrees: beyond the rotation-vector chart
    for i, a in enumerate(ang):
        poses[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0, 1, 0], a))
    g = resample_to_grid(validate_chunk(ActionChunk(t=t, poses=poses, t_obs=0.0)), 0.02)
    R = unit_quats_to_matrices(g.poses[:, 3:])
    got = [np.linalg.norm(matrix_to_rotvec(Ri)) for Ri in R]
    assert np.allclose(got, np.interp(g.t, t, ang), atol=1e-9)


def test_batched_rotation_helpers_agree_with_spatial():
    rng = np.random.default_rng(0)
    rv = rng.standard_normal((100, 3))
    rv *= (rng.uniform(0, math.pi, 100) / np.linalg.norm(rv, axis=1))[:, None]
    rv[0] = 0.0
    rv[1] = [math.pi, 0, 0]
    R = rotvecs_to_matrices(rv)
    assert np.allclose(matrices_to_rotvecs(R), [matrix_to_rotvec(Ri) for Ri in R], atol=1e-9)
    q = matrices_to_quats(R)
    assert np.allclose(unit_quats_to_matrices(q), R, atol=1e-12)


def test_pose_derivatives_of_known_motions():
    dt = 0.02
    s = dt * np.arange(8)
    poses = np.empty((8, 7))
    poses[:, :3] = np.stack([0.1 * s + 0.5 * 0.4 * s**2, 0 * s, 0 * s], axis=1)  # a = 0.4 m/s^2
    for i, si in enumerate(s):
        poses[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0, 0, 1], 0.5 * si))  # 0.5 rad/s
    v, a, w, al = pose_derivatives(poses, dt)
    assert np.allclose(v[1:-1, 0], 0.1 + 0.4 * s[1:-1])
    assert np.allclose(a[1:-1, 0], 0.4) and np.all(a[[0, -1]] == 0)
    assert np.allclose(w[:, 2], 0.5) and np.allclose(al, 0.0, atol=1e-9)
    z = pose_derivatives(poses[:1], dt)
    assert all(np.all(x == 0) for x in z)


def test_resampling_does_not_overshoot_where_a_chunk_stops():
    t = np.array([0.0, 0.05, 0.1, 0.5, 1.0])
    poses = np.tile(np.r_[0.5, 0.0, 0.3, 1.0, 0, 0, 0], (5, 1))
    poses[:, 0] = [0.5, 0.59, 0.6, 0.6, 0.6]  # dash, then stop
    g = resample_to_grid(validate_chunk(ActionChunk(t=t, poses=poses, t_obs=0.0)), 0.02)
    assert g.poses[:, 0].max() <= 0.6 + 1e-12
    assert np.all(np.diff(g.poses[:, 0]) >= -1e-12)  # monotone data stay monotone
