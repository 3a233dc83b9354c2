"""Planning: SO(3) Jacobians, ruckig continuity across chunk switches, the linear baseline, toppra."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime.planning import (
    LinearInterpolator,
    PlannerLimits,
    RuckigPlanner,
    make_planner,
    retime_path,
    right_jacobian,
    right_jacobian_inverse,
)
from fp_adapter.spatial import (
    axis_angle_to_matrix,
    matrix_to_quat,
    matrix_to_rotvec,
    quat_to_matrix,
    rotvec_to_matrix,
)

T = 0.02
DT = 1e-3
LIM = PlannerLimits()


def test_right_jacobian_identities_and_finite_differences():
    rng = np.random.default_rng(1)
    assert np.allclose(right_jacobian(np.zeros(3)), np.eye(3))
    for r in [*rng.normal(0, 1.0, (20, 3)), np.array([1e-7, 0, 0]), np.array([0, 2.9, 0])]:
        J = right_jacobian(r)
        assert np.allclose(J @ r, r)  # rotating along the axis itself
        assert np.allclose(J @ right_jacobian_inverse(r), np.eye(3), atol=1e-9)
        d = rng.normal(size=3)
        eps = 1e-6
        lhs = rotvec_to_matrix(r).T @ rotvec_to_matrix(r + eps * d)
        assert np.allclose(matrix_to_rotvec(lhs) / eps, J @ d, atol=1e-5)


def path(t):
    """A smooth waypoint stream: position, rotation, twist, acceleration at time t (s)."""
    p = np.array([0.5 + 0.05 * t, 0.02 * np.sin(2 * t), 0.3 + 0.01 * np.cos(t)])
    v = np.array([0.05, 0.04 * np.cos(2 * t), -0.01 * np.sin(t)])
    a = np.array([0.0, -0.08 * np.sin(2 * t), -0.01 * np.cos(t)])
    R = axis_angle_to_matrix([0, 0, 1], 0.3 * t)
    return p, R, np.r_[v, 0, 0, 0.3], np.r_[a, 0, 0, 0]


def feed(planner, stream, steps, start_step=0, look=5):
    """Run `steps` execution periods, targets from stream(t); returns the 1 kHz samples."""
    out = []
    for n in range(start_step, start_step + steps):
        W = [stream((n + 1 + j) * T) for j in range(look)]
        planner.set_targets(np.array([w[0] for w in W]), np.array([w[1] for w in W]),
                            np.array([w[2] for w in W]), np.array([w[3] for w in W]))
        for _ in range(int(round(T / DT))):
            s = planner.step()
            out.append(np.r_[s.pose, s.twist, s.accel])
    return np.array(out)


def test_consistent_stream_reaches_every_waypoint_on_time():
    pl = RuckigPlanner(LIM, DT, T)
    p0, R0, tw0, ac0 = path(0.0)
    pl.reset(p0, R0, tw0, ac0)
    log = feed(pl, path, 50)
    for n in range(50):
        p, R, tw, _ = path((n + 1) * T)
        got = log[20 * n + 19]
        assert np.linalg.norm(got[:3] - p) < 1e-9
        assert np.linalg.norm(matrix_to_rotvec(quat_to_matrix(got[3:7]) @ R.T)) < 1e-9
        assert np.allclose(got[7:13], tw, atol=1e-9)
    assert pl.failures == 0


def continuity_bounds(log):
    """Per-tick changes, translation per world axis, rotation as a norm (the rotational limits
    hold per axis of the moving chart, so in world axes only the norm is bounded, by sqrt(3))."""
    vmax, amax, jmax = LIM.vectors()
    d = lambda x: np.abs(np.diff(x, axis=0))  # noqa: E731
    nrm = lambda x: np.linalg.norm(np.diff(x, axis=0), axis=1)  # noqa: E731
    dv = np.c_[d(log[:, 7:10]), nrm(log[:, 10:13])]
    da = np.c_[d(log[:, 13:16]), nrm(log[:, 16:19])]
    dp = np.linalg.norm(np.diff(log[:, :3], axis=0), axis=1)
    s3 = math.sqrt(3.0) * 1.01  # 1 %: J_r varies within a step
    return dp, dv, da, vmax[:4] * [1, 1, 1, s3], amax[:4] * [1, 1, 1, s3], jmax[:4] * [1, 1, 1, s3]


def test_chunk_switch_is_continuous_in_position_velocity_and_acceleration():
    pl = RuckigPlanner(LIM, DT, T)
    p0, R0, tw0, ac0 = path(0.0)
    pl.reset(p0, R0, tw0, ac0)
    jump = np.array([0.003, -0.002, 0.001])
    turn = axis_angle_to_matrix([1, 0, 0], 0.05)

    def other(t):  # the next chunk: 3.7 mm and 2.9 deg away, 5 mm/s faster
        p, R, tw, ac = path(t)
        return p + jump + np.array([0.005 * t, 0, 0]), turn @ R, tw + np.r_[0.005, 0, 0, 0, 0, 0], ac
    log = np.vstack([feed(pl, path, 30), feed(pl, other, 40, start_step=30)])
    dp, dv, da, vmax, amax, jmax = continuity_bounds(log)
    # Acceleration changes by at most jerk * dt per tick: continuous; velocity by accel * dt.
    assert np.all(da <= jmax * DT * (1 + 1e-6) + 1e-12)
    assert np.all(dv <= amax * DT * (1 + 1e-6) + 1e-12)
    assert np.all(np.abs(log[:, 7:10]) <= vmax[:3] * (1 + 1e-6))
    assert np.all(np.linalg.norm(log[:, 10:13], axis=1) <= vmax[3])
    assert dp.max() < 0.5e-3  # no step between 1 kHz targets above 0.5 mm
    # ... and the new chunk is joined: 0.8 s later the 3.7 mm jump is down to < 0.2 mm.
    p, R, _, _ = other(70 * T)
    assert np.linalg.norm(log[-1, :3] - p) < 0.2e-3
    assert pl.failures == 0


def test_lookahead_makes_a_start_from_rest_catch_up():
    errs = {}
    for look in (1, 5):
        pl = RuckigPlanner(LIM, DT, T)
        pl.reset(*path(0.0)[:2])
        log = feed(pl, path, 40, look=look)
        p, _, _, _ = path(40 * T)
        errs[look] = np.linalg.norm(log[-1, :3] - p)
        dp, dv, da, vmax, amax, jmax = continuity_bounds(log)
        assert np.all(da <= jmax * DT * (1 + 1e-6) + 1e-12)
    assert errs[5] < 0.3e-3 and errs[5] < errs[1] / 5


def test_hold_comes_to_rest_at_the_pose():
    pl = RuckigPlanner(LIM, DT, T)
    pl.reset(*path(0.0))
    feed(pl, path, 10)
    p_hold, R_hold = pl.p.copy(), pl.R.copy()
    out = []
    for _ in range(40):
        pl.set_target(p_hold, R_hold)
        for _ in range(20):
            s = pl.step()
            out.append(np.r_[s.pose, s.twist, s.accel])
    log = np.array(out)
    _, _, da, _, _, jmax = continuity_bounds(log)
    assert np.all(da <= jmax * DT * (1 + 1e-6) + 1e-12)
    assert np.linalg.norm(log[-1, :3] - p_hold) < 1e-9 and np.abs(log[-1, 7:]).max() < 1e-9


def test_project_moves_only_the_selected_subspace():
    pl = RuckigPlanner(LIM, DT, T)
    pl.reset(np.array([0.5, 0.0, 0.3]), np.eye(3), np.r_[0.01, 0.02, 0.03, 0, 0, 0])
    Pz = np.diag([0.0, 0.0, 1.0])
    pl.project(Pz, np.zeros((3, 3)), np.array([0.6, 0.1, 0.25]), axis_angle_to_matrix([1, 0, 0], 0.2),
               np.r_[0.0, 0.0, -0.05, 1, 0, 0])
    assert np.allclose(pl.p, [0.5, 0.0, 0.25]) and np.allclose(pl.v, [0.01, 0.02, -0.05])
    assert np.allclose(pl.R, np.eye(3)) and np.allclose(pl.w, 0.0)


def test_ruckig_refusal_brakes_and_is_counted():
    pl = RuckigPlanner(LIM, DT, T)
    pl.reset(np.array([0.5, 0.0, 0.3]), np.eye(3), np.r_[0.1, 0, 0, 0, 0, 0])
    pl._inp.target_velocity = [5.0] * 6  # beyond the limits: ruckig refuses this input
    s = pl.step()
    assert pl.failures == 1 and np.all(np.isfinite(s.pose))
    for _ in range(300):
        s = pl.step()
    assert np.abs(s.twist).max() < 1e-9  # came to rest


def test_linear_interpolator_is_the_conventional_baseline():
    li = make_planner("linear", LIM, DT, T)
    assert isinstance(li, LinearInterpolator)
    li.reset(np.array([0.5, 0.0, 0.3]), np.eye(3))
    R1 = axis_angle_to_matrix([0, 0, 1], 0.02)
    li.set_target(np.array([0.502, 0.0, 0.3]), R1)
    samples = [li.step() for _ in range(20)]
    assert np.allclose(samples[-1].pose[:3], [0.502, 0, 0.3])
    assert np.allclose(samples[9].pose[:3], [0.501, 0, 0.3])
    assert np.allclose(samples[5].twist, [0.1, 0, 0, 0, 0, 1.0])
    assert np.allclose(quat_to_matrix(samples[-1].pose[3:]), R1)
    with pytest.raises(ValueError):
        make_planner("cubic")


def test_toppra_retiming_matches_the_bang_bang_optimum():
    lim = PlannerLimits(v_lin=0.1, a_lin=0.5, v_ang=0.5, a_ang=2.0)
    n = 10
    poses = np.zeros((n, 7))
    poses[:, 0] = np.linspace(0.4, 0.6, n)
    poses[:, 3:] = matrix_to_quat(np.eye(3))
    ts, out = retime_path(poses, lim, 0.01)
    assert ts[-1] == pytest.approx(0.2 / 0.1 + 0.1 / 0.5, rel=0.01)  # d/v + v/a = 2.2 s
    assert np.allclose(out[0], poses[0]) and np.allclose(out[-1], poses[-1], atol=1e-9)
    v = np.diff(out[:, 0]) / np.diff(ts)
    assert v.max() <= 0.1 * 1.02 and v.min() >= -1e-9
    # A pure rotation of 1 rad: theta/w + w/alpha.
    for i, a in enumerate(np.linspace(0, 1.0, n)):
        poses[i, :3] = 0.4
        poses[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0, 1, 0], a))
    ts, out = retime_path(poses, lim, 0.01)
    assert ts[-1] == pytest.approx(1.0 / 0.5 + 0.5 / 2.0, rel=0.01)
    ang = [np.linalg.norm(matrix_to_rotvec(quat_to_matrix(q))) for q in out[:, 3:]]
    assert ang[-1] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError):
        retime_path(poses[:1], lim, 0.01)


def test_limits_are_validated():
    with pytest.raises(ValueError):
        PlannerLimits(v_lin=0.0)
    with pytest.raises(ValueError):
        PlannerLimits(j_ang=math.inf)
