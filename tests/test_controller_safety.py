"""Safe under faults (issue 13, controller part): bounded motion for target jumps of any size, the
joint speed governor and barrier, a bad first F/T reading, and commands changed after validation."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from fp_adapter.runtime import hybrid_controller as hc
from fp_adapter.runtime.controller_types import (
    DEFAULT_STIFFNESS,
    CommandRejected,
    ControllerLimits,
    ControllerSettings,
    MotionForceCommand,
)
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, matrix_to_rotvec
from fp_adapter_sims.robot import HOME_Q
from fp_adapter_sims.scenes import make_backend, press_surface

ROOT = Path(__file__).resolve().parents[1]
DOWN = np.diag([1.0, -1.0, -1.0])
Q_DOWN = matrix_to_quat(DOWN)
Z_AXIS = (False, False, True, False, False, False)
LIMITS = ControllerLimits()


def load_example():
    spec = importlib.util.spec_from_file_location("target_jump", ROOT / "examples" / "target_jump.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def pose(p, q=Q_DOWN):
    return np.concatenate([p, q])


# -- the bounded reference on its own (no physics: known answers) --------------------------------
class RefRig:
    """The compiled reference step of a controller, driven with a fixed measured state."""

    def __init__(self, settings: ControllerSettings | None = None):
        be = make_backend("pybullet")
        self.model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
        be.close()
        self.ctl = HybridForcePositionController(self.model, settings)
        self.dt = self.ctl.s.dt

    def install(self, cmd: MotionForceCommand) -> None:
        self.ctl._install(cmd)

    def step(self, p, R, xi=None, dq=None) -> None:
        xi = np.zeros(6) if xi is None else np.asarray(xi, float)
        dq = np.zeros(7) if dq is None else np.asarray(dq, float)
        hc._reference_step(np.asarray(p, float), np.asarray(R, float), xi, dq, self.ctl._P,
                           self.ctl._G, self.ctl._Z)

    def run(self, n, p, R, **kw):
        out = []
        for _ in range(n):
            self.step(p, R, **kw)
            out.append(tuple(np.r_[a.ravel()] for a in self.ctl.reference))
        return out


def test_reference_turns_a_step_into_a_bounded_trapezoid():
    rig = RefRig()
    p0 = np.array([0.5, 0.0, 0.3])
    rig.install(MotionForceCommand(pose=pose(p0)))
    rig.step(p0, DOWN)  # goes live at the measured pose
    d = 0.6
    rig.install(MotionForceCommand(pose=pose(p0 + [d, 0, 0])))
    traj = rig.run(2000, p0, DOWN)
    x = np.array([r[0][0] for r in traj]) - p0[0]
    v = np.array([np.linalg.norm(r[2][:3]) for r in traj])
    a = np.array([np.linalg.norm(r[3][:3]) for r in traj])
    vmax, amax = LIMITS.max_speed[0], LIMITS.max_accel[0]
    assert v.max() <= vmax + 1e-12 and v.max() > 0.99 * vmax
    assert a.max() <= amax + 1e-9
    assert x.max() - d < 1e-4, "no overshoot of the target"
    arrive = np.argmax(np.abs(x - d) < 1e-4) * rig.dt
    # Trapezoid: cruise d / v plus the ramps at a_max (up) and brake_fraction * a_max (down).
    brake = rig.ctl.s.brake_fraction * amax
    ideal = d / vmax + vmax / (2 * amax) + vmax / (2 * brake)
    assert ideal <= arrive <= ideal + 0.06, (arrive, ideal)
    assert abs(x[-1] - d) < 1e-9 and v[-1] < 1e-9


def test_reference_tracks_a_consistent_moving_target_exactly():
    """A target within the limits, with its own twist and acceleration, is followed without lag:
    the reference is transparent in normal operation."""
    rig = RefRig()
    p0 = np.array([0.5, 0.0, 0.3])
    A, w = 0.05, 2 * math.pi * 1.0  # 5 cm at 1 Hz: 0.31 m/s, 2 m/s^2

    def target(t):
        return (p0 + [A * math.sin(w * t), 0, 0], [A * w * math.cos(w * t), 0, 0],
                [-A * w * w * math.sin(w * t), 0, 0])

    errs, accs = [], []
    for k in range(2000):
        x, v, acc = target(k * rig.dt)
        rig.install(MotionForceCommand(pose=pose(x), twist=[*v, 0, 0, 0], accel=[*acc, 0, 0, 0]))
        rig.step(p0, DOWN)
        if k >= 500:
            pr, _, vr, ar = rig.ctl.reference
            errs.append(np.linalg.norm(pr - x))
            accs.append(abs(ar[0] - acc[0]))
    assert max(errs) < 1e-5 and max(accs) < 0.05


def test_reference_rotation_is_bounded_by_the_angular_limits():
    rig = RefRig()
    p0 = np.array([0.5, 0.0, 0.3])
    rig.install(MotionForceCommand(pose=pose(p0)))
    rig.step(p0, DOWN)
    R_goal = axis_angle_to_matrix([0, 0, 1], 2.5) @ DOWN
    rig.install(MotionForceCommand(pose=pose(p0, matrix_to_quat(R_goal))))
    traj = rig.run(3000, p0, DOWN)
    w = np.array([np.linalg.norm(r[2][3:]) for r in traj])
    ang = np.array([np.linalg.norm(matrix_to_rotvec(r[1].reshape(3, 3) @ DOWN.T)) for r in traj])
    assert w.max() <= LIMITS.max_speed[1] + 1e-9 and w.max() > 0.99 * LIMITS.max_speed[1]
    assert ang.max() < 2.5 + 1e-4 and abs(ang[-1] - 2.5) < 1e-6
    assert np.allclose([r[0] for r in traj], p0, atol=1e-12), "a rotation moves no position"


def test_reference_follows_the_measurement_along_force_axes():
    rig = RefRig()
    p0 = np.array([0.5, 0.0, 0.3])
    rig.install(MotionForceCommand(pose=pose(p0 + [0.2, 0, 0.2]), wrench=[0, 0, 10, 0, 0, 0],
                                   force_frame=Q_DOWN, force_axes=Z_AXIS))
    measured = p0 + [0.0, 0.0, -0.05]
    xi = np.array([0.0, 0.0, -0.02, 0, 0, 0])
    traj = rig.run(300, measured, DOWN, xi=xi)
    pr, _, vr, ar = traj[-1]
    assert pr[2] == pytest.approx(measured[2], abs=1e-12)  # force axis: on the measurement
    assert vr[2] == pytest.approx(-0.02, abs=1e-12) and ar[2] == 0.0
    assert pr[0] > p0[0] + 0.05  # motion axes head for the target


def test_joint_speed_governor_scales_the_reference_speed():
    """Joint 1 at 90 % of its limit: the speed target is (1 - 0.9) / (1 - 0.8) = 0.5 of v_max."""
    rig = RefRig()
    p0 = np.array([0.5, 0.0, 0.3])
    rig.install(MotionForceCommand(pose=pose(p0)))
    rig.step(p0, DOWN)
    rig.install(MotionForceCommand(pose=pose(p0 + [0.8, 0, 0])))
    dq = np.zeros(7)
    dq[0] = 0.9 * rig.model.dq_max[0]
    traj = rig.run(400, p0, DOWN, dq=dq)
    v = np.array([np.linalg.norm(r[2][:3]) for r in traj])
    assert v.max() == pytest.approx(0.5 * LIMITS.max_speed[0], rel=1e-3)


# -- the torque law ------------------------------------------------------------------------------
@pytest.fixture
def arm():
    be = make_backend("pybullet")
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    be.reset(model.ik(np.array([0.55, 0, 0.2]), DOWN, HOME_Q))
    yield be, model, ctl
    be.close()


def test_joint_speed_barrier_adds_the_known_damping(arm):
    be, model, ctl = arm
    st = be.read()
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.2])))
    ctl.compute(st.t, st.q, st.dq, st.wrench)
    dq = np.zeros(7)
    dq[6] = -0.95 * model.dq_max[6]  # 5 % over the barrier onset (0.9)
    dq[5] = 0.5 * model.dq_max[5]
    model.update(st.q, dq)
    taus = []
    for gain in (ctl._G[57], 0.0):
        G = ctl._G.copy()
        G[57] = gain
        G[35:42] = 1e6  # no clipping: compare the raw law
        tau = np.zeros(7)
        code = hc._hybrid_law(st.q, dq, st.wrench, model.J, model.Minv.copy(), model.h, model.p,
                              model.R, ctl._P.copy(), G, ctl._Z.copy(), tau)
        assert code == hc.OK
        taus.append(tau)
    Minv77 = model.mass_inverse()[6, 6]
    expected = ctl.s.joint_speed_gain / Minv77 * 0.05 * model.dq_max[6]  # opposes the motion
    diff = taus[0] - taus[1]
    assert diff[6] == pytest.approx(expected, rel=1e-9)
    assert np.allclose(diff[:6], 0.0, atol=1e-9)


def test_robot_model_reads_the_urdf_velocity_limits(arm):
    _, model, _ = arm
    assert np.allclose(model.dq_max, [2.175] * 4 + [2.61] * 3)


@pytest.mark.parametrize("case", ["jump_1m", "jump_0.3m"])
def test_target_jumps_stay_within_speed_and_joint_limits(case):
    res = load_example().run_case(case)
    assert res["peak_tcp_speed_m_s"] <= 1.05 * res["speed_limit_m_s"], res
    assert res["peak_joint_speed_ratio"] < 1.0, res
    assert res["fault"] is None and res["saturated_ticks"] == 0, res
    assert res["overshoot_mm"] < 2.0 and res["final_error_mm"] < 1.0, res
    assert res["settle_s"] is not None and res["settle_s"] < 2.0, res


def test_releasing_a_force_axis_does_not_snap():
    """Press 20 N with a pose target 10 cm above the surface, then release the force axis: the TCP
    rises to the target at bounded speed instead of jumping."""
    be = make_backend("pybullet")
    spec, normal, along = press_surface(center=(0.55, 0.0, 0.10))
    be.add_object(spec)
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    be.reset(model.ik(np.array([0.55, 0, 0.12]), DOWN, HOME_Q))
    high = pose([0.55, 0, 0.22])
    ctl.set_command(MotionForceCommand(pose=high, wrench=[0, 0, 20, 0, 0, 0], force_frame=Q_DOWN,
                                       force_axes=Z_AXIS))
    speeds = []
    for k in range(3500):
        if k == 2000:
            assert -be.read().wrench[2] == pytest.approx(20.0, abs=0.5)
            ctl.set_command(MotionForceCommand(pose=high))
        st = be.read()
        be.step(ctl.compute(st.t, st.q, st.dq, st.wrench))
        speeds.append(np.linalg.norm(model.J[:3] @ st.dq))
    be.close()
    assert ctl.fault is None
    assert max(speeds[2000:]) <= 1.05 * LIMITS.max_speed[0]
    assert np.linalg.norm(model.p - high[:3]) < 1e-3


# -- faults ------------------------------------------------------------------------------------
def test_first_tick_nan_keeps_gravity_and_a_working_filter():
    res = load_example().run_case("nan_then_push")
    assert res["first_tick_torque_finite"] and res["first_fault"] == "non-finite F/T reading"
    assert res["first_tick_gravity_error_nm"] < 1e-9, "hold at rest: tau is exactly h(q, 0)"
    assert res["fault_after_push"] is not None and "max_contact_wrench" in res["fault_after_push"]
    assert res["push_latch_ms"] is not None and res["push_latch_ms"] < 20


def test_filter_is_seeded_by_the_first_finite_reading(arm):
    be, model, ctl = arm
    st = be.read()
    ctl.compute(st.t, st.q, st.dq, np.full(6, np.nan))
    assert np.all(ctl.wrench_filtered == 0.0) and ctl.fault is not None
    ctl.clear_fault()
    w = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    ctl.compute(st.t, st.q, st.dq, w)
    assert np.allclose(ctl.wrench_filtered, w)  # seeded, not low-passed from zero
    ctl.compute(st.t, st.q, st.dq, np.full(6, np.inf))  # a later bad reading: value is kept
    assert np.allclose(ctl.wrench_filtered, w) and "F/T" in ctl.fault.reason


def test_a_command_changed_after_validation_is_rejected(arm):
    be, model, ctl = arm
    good = MotionForceCommand(pose=pose([0.55, 0, 0.2]))
    ctl.set_command(good)
    bad = MotionForceCommand(pose=pose([0.55, 0, 0.2]), wrench=[0, 0, 5, 0, 0, 0],
                             force_frame=Q_DOWN, force_axes=Z_AXIS)
    bad.wrench.setflags(write=True)
    bad.wrench[2] = np.nan
    with pytest.raises(CommandRejected, match="wrench: non-finite"):
        ctl.set_command(bad)
    assert ctl.cmd is good and ctl.rejected == 1


def test_non_finite_installed_command_faults_at_compute_time(arm):
    be, model, ctl = arm
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.2]), twist=[0.01, 0, 0, 0, 0, 0]))
    st = be.read()
    ctl.compute(st.t, st.q, st.dq, st.wrench)
    ctl._P[13] = np.nan  # the installed twist, behind the validation's back
    tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
    assert np.all(np.isfinite(tau)) and ctl.fault is not None
    assert "installed command's twist" in ctl.fault.reason
    assert np.all(np.isfinite(ctl._P))  # the hold replaced it
    be.step(tau)


def test_non_finite_joint_state_faults_with_the_last_gravity_torque(arm):
    be, model, ctl = arm
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.2])))
    st = be.read()
    ctl.compute(st.t, st.q, st.dq, st.wrench)
    h_good = model.h.copy()
    q = st.q.copy()
    q[3] = np.nan
    tau = ctl.compute(st.t, q, st.dq, st.wrench)
    assert ctl.fault is not None and "joint state" in ctl.fault.reason
    assert np.allclose(tau, h_good)
    tau = ctl.compute(st.t, st.q, st.dq, st.wrench)  # a good state again: the hold runs
    assert np.all(np.isfinite(tau)) and np.allclose(ctl.cmd.pose[:3], model.p)
    assert ctl.cmd.stiffness[0] == pytest.approx(DEFAULT_STIFFNESS[0] * 0.25)


def test_reference_restarts_from_the_measured_pose(arm):
    be, model, ctl = arm
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0.2, 0.2])))
    for _ in range(300):
        st = be.read()
        be.step(ctl.compute(st.t, st.q, st.dq, st.wrench))
    pr, *_ = ctl.reference
    assert np.linalg.norm(pr - model.p) > 1e-3, "moving: the reference leads the TCP"
    st = be.read()
    ctl.compute(st.t, st.q, st.dq, np.full(6, np.nan))  # latch; the hold restarts the reference
    xi = model.J @ st.dq
    pr, Rr, vr, _ = ctl.reference
    assert np.allclose(pr, model.p, atol=1e-12) and np.allclose(Rr, model.R, atol=1e-12)
    assert np.allclose(vr, xi, atol=1e-12)
    for _ in range(200):
        st = be.read()
        be.step(ctl.compute(st.t, st.q, st.dq, st.wrench))
    ctl.clear_fault()
    st = be.read()
    ctl.compute(st.t, st.q, st.dq, st.wrench)
    pr, Rr, vr, _ = ctl.reference
    assert np.allclose(pr, model.p, atol=1e-12) and np.allclose(Rr, model.R, atol=1e-12)
    assert np.allclose(vr, model.J @ st.dq, atol=1e-12)
    ctl.reset()
    assert ctl._Z[48] == 0.0 and ctl._Z[49] == 0.0


def test_first_tick_nan_joint_state_then_a_good_one_holds_the_measured_pose(arm):
    be, model, ctl = arm
    st = be.read()
    tau = ctl.compute(st.t, np.full(7, np.nan), st.dq, st.wrench)
    assert np.all(tau == 0.0) and "joint state" in ctl.fault.reason  # no model: no torque
    tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
    assert np.allclose(ctl.cmd.pose[:3], model.p) and np.allclose(tau, model.h, atol=1e-6)
    assert np.allclose(ctl._G[42:49], st.q)  # the posture comes from the first finite state
