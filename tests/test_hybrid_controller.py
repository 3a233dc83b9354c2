"""The hybrid force-position controller: command validation, the compiled law, faults, tracking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime import hybrid_controller as hc
from fp_adapter.runtime.controller_types import CommandRejected, ControllerFault, MotionForceCommand
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter.spatial import (
    axis_angle_to_matrix,
    matrix_to_quat,
    matrix_to_rotvec,
    rotvec_to_matrix,
)
from fp_adapter_sims.robot import HOME_Q
from fp_adapter_sims.scenes import make_backend, press_surface

DOWN = np.diag([1.0, -1.0, -1.0])
Q_DOWN = matrix_to_quat(DOWN)
Z_AXIS = (False, False, True, False, False, False)


def pose(p, q=Q_DOWN):
    return np.concatenate([p, q])


# -- command validation -------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, match", [
    ("pose", [0.5, 0, 0.2, 1, 0, 0], "pose: expected 7"),
    ("pose", [np.nan, 0, 0.2, 1, 0, 0, 0], "pose: non-finite"),
    ("pose", [0.5, 0, 0.2, 2, 0, 0, 0], "norm"),
    ("wrench", [0, 0, np.inf, 0, 0, 0], "wrench: non-finite"),
    ("wrench", [0, 0, 80, 0, 0, 0], "exceeds max_contact_wrench"),
    ("force_frame", [0, 0, 0, 0], "force_frame"),
    ("force_axes", (1, 0, 0, 0, 0, 0), "force_axes"),
    ("force_axes", (True,) * 5, "force_axes"),
    ("stiffness", [-1, 0, 0, 0, 0, 0], "stiffness: negative"),
    ("damping_ratio", [0.7] * 5, "damping_ratio"),
    ("max_contact_wrench", [0, 50, 50, 30, 30, 30], "max_contact_wrench"),
    ("max_force_axis_speed", (0.0, 0.5), "max_force_axis_speed"),
    ("twist", "fast", "twist: not numeric"),
])
def test_malformed_commands_name_the_field(field, value, match):
    kw = {"pose": pose([0.5, 0, 0.2]), "force_axes": Z_AXIS}
    kw[field] = value
    with pytest.raises(CommandRejected, match=match):
        MotionForceCommand(**kw)


def test_command_is_immutable_and_copied():
    p = pose([0.5, 0, 0.2])
    cmd = MotionForceCommand(pose=p)
    p[0] = 9.0
    assert cmd.pose[0] == 0.5
    with pytest.raises(ValueError):
        cmd.pose[0] = 1.0
    with pytest.raises(AttributeError):
        cmd.wrench = np.zeros(6)


@pytest.fixture
def press_setup():
    be = make_backend("pybullet")
    spec, normal, along = press_surface(center=(0.55, 0.0, 0.10))
    be.add_object(spec)
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    q0 = model.ik(np.array([0.55, 0, 0.12]), DOWN, HOME_Q)
    be.reset(q0)
    yield be, model, ctl
    be.close()


def run(be, ctl, n, cmd_fn=None, wrench_fn=None):
    st = be.read()
    for k in range(n):
        st = be.read()
        if cmd_fn is not None:
            cmd_fn(k)
        w = st.wrench if wrench_fn is None else wrench_fn(k, st.wrench)
        be.step(ctl.compute(st.t, st.q, st.dq, w))
    return be.read()


def test_out_of_limit_command_rejected_and_last_target_held(press_setup):
    be, model, ctl = press_setup
    good = MotionForceCommand(pose=pose([0.55, 0.0, 0.15]))
    ctl.set_command(good)
    for bad in (MotionForceCommand(pose=pose([5.0, 0.0, 0.15])),  # outside the workspace
                MotionForceCommand(pose=pose([0.55, 0, 0.15]), stiffness=[1e6] * 6),
                MotionForceCommand(pose=pose([0.55, 0, 0.15]), twist=[3, 0, 0, 0, 0, 0]),
                "not a command"):
        with pytest.raises(CommandRejected):
            ctl.set_command(bad)
    assert ctl.cmd is good and ctl.rejected == 4
    run(be, ctl, 800)
    assert np.allclose(model.p, [0.55, 0.0, 0.15], atol=2e-3)


def test_free_space_motion_converges_and_stays_smooth(press_setup):
    be, model, ctl = press_setup
    target = np.array([0.50, 0.05, 0.20])
    R_t = axis_angle_to_matrix([0, 0, 1], 0.3) @ DOWN
    ctl.set_command(MotionForceCommand(pose=np.concatenate([target, matrix_to_quat(R_t)])))
    run(be, ctl, 1500)
    assert np.linalg.norm(model.p - target) < 1.5e-3
    assert np.linalg.norm(matrix_to_rotvec(R_t @ model.R.T)) < 0.01


def test_force_axis_tracks_reference_against_the_surface(press_setup):
    be, model, ctl = press_setup
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.12]), wrench=[0, 0, 20, 0, 0, 0],
                                       force_frame=Q_DOWN, force_axes=Z_AXIS))
    st = run(be, ctl, 2500)
    assert abs(-st.wrench[2] - 20.0) < 0.3  # robot pushes down: world f_z = -20 N
    assert ctl.fault is None
    assert abs(ctl.wrench_reference[2] - 20.0) < 1e-9


def test_velocity_cap_limits_force_axis_speed_in_free_space(press_setup):
    be, model, ctl = press_setup
    # Force axis pointing up (away from the surface): nothing resists, the cap must hold.
    up = matrix_to_quat(np.diag([1.0, -1.0, -1.0]) @ np.diag([1.0, -1.0, -1.0]))
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.12]), wrench=[0, 0, 10, 0, 0, 0],
                                       force_frame=up, force_axes=Z_AXIS,
                                       max_force_axis_speed=(0.04, 0.5)))
    speeds = []
    run(be, ctl, 600, cmd_fn=lambda k: speeds.append(model.twist[2]))
    assert max(speeds[200:]) < 0.04 * 1.25 and max(speeds[200:]) > 0.01


def test_excess_contact_wrench_latches_fault_then_refuses_commands(press_setup):
    be, model, ctl = press_setup
    lim = [20, 20, 20, 10, 10, 10]
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.1005]), max_contact_wrench=lim))
    run(be, ctl, 800)
    # Position control 3 cm into a 3e4 N/m surface asks ~900 N: clipped to max_contact_wrench
    # (20 N) on motion axes; the reading exceeds 1.5 x 20 N only through the push below.
    def descend(k):  # quasi-static: a step would overshoot the clipped force dynamically
        z = max(0.07, 0.1005 - 0.03 * k / 1000)
        ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, z]), max_contact_wrench=lim))

    st = run(be, ctl, 1500, cmd_fn=descend)
    assert ctl.fault is None and -st.wrench[2] < 25.0  # the motion wrench is clipped
    run(be, ctl, 50, wrench_fn=lambda k, w: w + np.array([0, 0, -40.0, 0, 0, 0]))
    assert ctl.fault is not None and "max_contact_wrench" in ctl.fault.reason
    with pytest.raises(ControllerFault):
        ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.2])))
    st = run(be, ctl, 300)
    assert -st.wrench[2] < 10.0  # the hold after a fault is soft and at the fault pose
    ctl.clear_fault()
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.2])))


def test_non_finite_sensor_reading_gives_safe_torque_and_fault(press_setup):
    be, model, ctl = press_setup
    ctl.set_command(MotionForceCommand(pose=pose([0.55, 0, 0.15])))
    st = be.read()
    tau = ctl.compute(st.t, st.q, st.dq, np.full(6, np.nan))
    assert np.all(np.isfinite(tau)) and ctl.fault is not None
    be.step(tau)  # the backend accepts it: finite and within limits


def test_compiled_law_equals_its_python_source(press_setup):
    be, model, ctl = press_setup
    ctl.set_command(MotionForceCommand(pose=pose([0.56, 0.01, 0.115]), wrench=[0, 0, 12, 0, 0, 0],
                                       force_frame=Q_DOWN, force_axes=Z_AXIS,
                                       twist=[0.01, 0, 0, 0, 0, 0.1], accel=[0.1, 0, 0, 0, 0, 0]))
    run(be, ctl, 700)
    st = be.read()
    model.update(st.q, st.dq)
    outs = []
    for fn in (hc._hybrid_law, hc._hybrid_law.py_func):
        Z, tau = ctl._Z.copy(), np.zeros(7)
        code = fn(st.q, st.dq, st.wrench, model.J, model.Minv.copy(), model.h, model.p, model.R,
                  ctl._P, ctl._G, Z, tau)
        outs.append((code, tau, Z))
    assert outs[0][0] == outs[1][0] == hc.OK
    assert np.allclose(outs[0][1], outs[1][1], atol=1e-9)
    assert np.allclose(outs[0][2], outs[1][2], atol=1e-12)


def test_compiled_helpers_against_numpy():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    A = A @ A.T + 0.1 * np.eye(6)
    assert np.allclose(hc._spd_inverse(A), np.linalg.inv(A), atol=1e-9)
    for angle in (0.0, 1e-7, 0.4, 3.0, math.pi - 1e-5):
        R = rotvec_to_matrix(np.array([0.6, -0.0, 0.8]) * angle)
        assert np.allclose(hc._rotvec(R), matrix_to_rotvec(R), atol=1e-6)


def test_task_space_law_is_exact_at_rest_against_the_model(press_setup):
    """At rest with zero pose error, the torque is gravity + J^T (force-axis command)."""
    be, model, ctl = press_setup
    st = be.read()
    model.update(st.q, np.zeros(7))
    ctl.set_command(MotionForceCommand(pose=np.concatenate([model.p, matrix_to_quat(model.R)]),
                                       wrench=[0, 0, 7.0, 0, 0, 0], force_frame=Q_DOWN,
                                       force_axes=Z_AXIS))
    ctl._G[33] = 0.0  # no posture torque
    w = np.array([0, 0, -3.0, 0, 0, 0])  # pushing 3 N down already (in contact)
    ctl._Z[0:6] = w
    tau = ctl.compute(0.0, st.q, np.zeros(7), w)
    z = ctl.s
    # First tick in contact: the reference restarts at the measured 3 N and slews one tick on.
    ref = 3.0 + z.wrench_slew[0] * z.dt
    err = ref - 3.0
    f_cmd = ref + z.force_kp * err + z.force_ki * z.dt * err
    expected = model.J.T @ (np.array([0, 0, -f_cmd, 0, 0, 0])) + model.h
    assert np.allclose(tau, expected, atol=1e-6)


def test_rotating_force_frame_carries_reference_and_integral(press_setup):
    """The interaction frame is re-estimated at 50 Hz: a small rotation of the force frame must
    not restart the force loop (that would drop the reference to the measured wrench)."""
    be, model, ctl = press_setup
    R1 = DOWN
    R2 = axis_angle_to_matrix([1, 0, 0], np.radians(3.0)) @ DOWN
    base = dict(pose=pose([0.55, 0, 0.12]), wrench=[0, 0, 20, 0, 0, 0], force_axes=Z_AXIS)
    ctl.set_command(MotionForceCommand(force_frame=matrix_to_quat(R1), **base))
    run(be, ctl, 2000)
    ctl._Z[14] = 2.5  # an integral term (N) as friction or a model error would build up
    ref1, integ1 = ctl._Z[6:12].copy(), ctl._Z[12:18].copy()
    assert abs(ref1[2] - 20.0) < 1e-6
    ctl.set_command(MotionForceCommand(force_frame=matrix_to_quat(R2), **base))
    expected = np.cos(np.radians(3.0))  # old z component seen along the new z axis
    assert ctl._Z[8] == pytest.approx(20.0 * expected, rel=1e-9)
    assert ctl._Z[14] == pytest.approx(integ1[2] * expected, rel=1e-9)
    assert ctl._Z[20] == 1.0, "still in contact"
    # A newly engaged axis starts from the measured wrench instead.
    axes = (False, True, True, False, False, False)
    ctl.set_command(MotionForceCommand(pose=base["pose"], wrench=[0, 0, 20, 0, 0, 0],
                                       force_frame=matrix_to_quat(R2), force_axes=axes))
    wF = (np.kron(np.eye(2), R2).T @ ctl.wrench_filtered)
    assert ctl._Z[7] == pytest.approx(wF[1], abs=1e-9) and ctl._Z[13] == 0.0
