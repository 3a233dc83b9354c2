"""Backend conventions checked on known answers, on every backend.

Weights hung on the tool, known pushes, pressing against a surface (F/T vs summed contacts),
gravity compensation at several postures, zero hidden damping (engine vs pinocchio forward
dynamics), torque rejection, TCP pose/twist vs the model, quaternion boundaries, cameras.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix
from fp_adapter_sims.base import GRAVITY, BackendConfig, CameraSpec, ObjectSpec, ft_to_tcp_wrench
from fp_adapter_sims.robot import HOME_Q
from fp_adapter_sims.scenes import make_backend, press_surface

BACKENDS = ["pybullet", "sapien"]
POSTURES = [HOME_Q, HOME_Q + np.array([0.4, -0.2, 0.3, 0.3, 0.5, -0.4, 0.8]),
            HOME_Q + np.array([-0.6, 0.3, -0.2, 0.4, -0.7, -0.6, -1.2])]


@pytest.fixture(params=BACKENDS)
def backend(request):
    be = make_backend(request.param, cameras=(
        CameraSpec("global", 64, 48, mount="world",
                   pose=(1.3, 0.0, 0.6, *matrix_to_quat(np.array(
                       [[0, 0, -1], [-1, 0, 0], [0, 1, 0.0]]) @ axis_angle_to_matrix(
                       [1, 0, 0], 0.3)))),
        CameraSpec("wrist", 32, 32, mount="wrist", depth=True)))
    yield be
    be.close()


def test_ft_formula_hanging_weight_and_pure_moment():
    # The flange holds a 2 kg tool at rest: parent-on-child force is +m g up, nothing else
    # touches it, so the robot applies nothing to the environment.
    com, tcp = np.array([0.1, 0.0, 0.5]), np.array([0.1, 0.0, 0.4])
    w = ft_to_tcp_wrench(-2.0 * GRAVITY, np.zeros(3), com, com, tcp, 2.0)
    assert np.allclose(w, 0.0)
    # Same tool, the environment pushes up 5 N at the TCP: the flange carries less.
    f_s = -2.0 * GRAVITY - np.array([0, 0, 5.0])
    m_s = np.cross(tcp - com, np.array([0, 0, 5.0]))  # about the com, env force at the tcp
    w = ft_to_tcp_wrench(f_s, -m_s, com, com, tcp, 2.0)
    assert np.allclose(w, [0, 0, -5.0, 0, 0, 0])


@pytest.mark.parametrize("posture", range(len(POSTURES)))
def test_gravity_compensation_at_several_postures(backend, hold, posture):
    q = POSTURES[posture]
    backend.reset(q)
    st = hold(backend).run(q, 400)
    assert np.abs(st.wrench[:3]).max() < 0.05, st.wrench
    assert np.abs(st.wrench[3:]).max() < 0.01, st.wrench


@pytest.mark.parametrize("F, offset", [
    (np.array([3.0, -2.0, 10.0]), np.array([0.0, 0.05, 0.02])),  # a push off the TCP
    (np.array([0.0, 0.0, -0.5 * 9.81]), np.array([0.02, 0.0, -0.08])),  # a 0.5 kg weight hung
])
def test_known_push_gives_opposite_wrench_about_tcp(backend, hold, F, offset):
    backend.reset(HOME_Q)

    def push(k, st):
        if k >= 300:
            tcp, _ = backend.tcp_pose()
            backend.apply_external_force(F, tcp + offset)

    h = hold(backend, kp=2000.0, kd=80.0)
    st = h.run(HOME_Q, 900, before_step=push)
    # The environment pushes the tool with F: the robot pushes back with -F.
    assert np.allclose(st.wrench[:3], -F, atol=0.05), st.wrench
    assert np.allclose(st.wrench[3:], np.cross(offset, -F), atol=0.01), st.wrench


def test_ft_agrees_with_summed_contact_forces_while_pressing(backend, hold):
    spec, normal, _ = press_surface(center=(0.55, 0.0, 0.10), stiffness=3e4, friction=0.3)
    backend.add_object(spec)
    model = RobotModel(backend.urdf, *backend.tool.tcp_in_flange())
    R = np.diag([1.0, -1.0, -1.0])
    q_touch = model.ik(np.array([0.55, 0, 0.10]), R, HOME_Q)
    q_press = model.ik(np.array([0.55, 0, 0.094]), R, HOME_Q)  # 6 mm into the surface
    backend.reset(q_touch)
    st = hold(backend, kp=300.0, kd=30.0).run(q_press, 1200)
    c = backend.contact_wrench()
    assert st.wrench[2] < -3.0, "the robot should push down on the surface"
    assert np.isclose(st.wrench[2], c[2], rtol=0.03, atol=0.1), (st.wrench, c)
    assert np.allclose(st.wrench[3:], c[3:], atol=0.05), (st.wrench, c)


def test_no_hidden_damping_engine_matches_pinocchio_forward_dynamics(backend):
    q0 = POSTURES[1]
    backend.reset(q0)
    model = pin.buildModelFromUrdf(str(backend.urdf))
    data = model.createData()
    tau = np.array([3.0, -2.0, 1.5, 2.0, 0.5, -0.4, 0.3])
    q, dq = q0.copy(), np.zeros(7)
    for _ in range(200):  # 0.2 s of free motion under a constant torque, gravity uncompensated
        backend.step(tau)
        ddq = pin.aba(model, data, q, dq, tau)
        dq = dq + ddq * backend.dt  # semi-implicit Euler, as both engines integrate
        q = q + dq * backend.dt
    st = backend.read()
    assert np.abs(st.dq - dq).max() < 0.02 * max(1.0, np.abs(dq).max()), (st.dq, dq)
    assert np.abs(st.q - q).max() < 2e-3


@pytest.mark.parametrize("tau", [
    np.full(7, np.nan), np.array([0, 0, 0, 0, 0, 0, np.inf]), np.full(7, 1e3), np.zeros(6)])
def test_bad_torques_never_reach_the_engine(backend, tau):
    st0 = backend.reset(HOME_Q)
    with pytest.raises(ValueError):
        backend.step(tau)
    assert backend.t == 0.0
    assert np.allclose(backend.read().q, st0.q)


def test_state_types_and_tcp_agree_with_the_model(backend, hold):
    backend.reset(POSTURES[2])
    st = hold(backend).run(POSTURES[2] + 0.05, 300)
    assert st.q.dtype == np.float64 and st.dq.dtype == np.float64 and st.q.shape == (7,)
    model = RobotModel(backend.urdf, *backend.tool.tcp_in_flange())
    model.update(st.q, st.dq)
    p, R = backend.tcp_pose()
    assert np.allclose(model.p, p, atol=1e-5) and np.allclose(model.R, R, atol=1e-5)
    assert np.allclose(model.twist, backend.tcp_twist(), atol=1e-4)
    assert np.allclose(st.flange_R.T @ st.flange_R, np.eye(3), atol=1e-9)


def test_object_pose_quaternion_round_trip(backend):
    q = matrix_to_quat(axis_angle_to_matrix([0.2, 0.5, 1.0], 0.9))
    backend.add_object(ObjectSpec("cube", "box", (0.02, 0.03, 0.04), pose=(0.3, 0.3, 0.5, *q),
                                  mass=0.2))
    pose = backend.object_pose("cube")
    assert np.allclose(pose[:3], [0.3, 0.3, 0.5], atol=1e-6)
    assert np.allclose(quat_to_matrix(pose[3:]), quat_to_matrix(q), atol=1e-6)
    new = np.array([0.4, -0.2, 0.3, *matrix_to_quat(axis_angle_to_matrix([1, 0, 0], 0.4))])
    backend.set_object_pose("cube", new)
    assert np.allclose(backend.object_pose("cube"), new, atol=1e-6)


def test_cameras_world_and_wrist(backend):
    backend.reset(HOME_Q)
    g = backend.render("global")
    assert g.rgb.shape == (48, 64, 3) and g.rgb.dtype == np.uint8 and g.depth is None
    assert g.rgb.std() > 1.0, "a blank image: the robot should be in view"
    w = backend.render("wrist")
    assert w.rgb.shape == (32, 32, 3) and w.depth.shape == (32, 32)
    assert w.depth.dtype == np.float32 and np.all(w.depth > 0)
    assert g.renderer in ("pybullet-tiny", "pybullet-tiny-mirror", "sapien")
    assert np.allclose(g.K[0, 2], 32) and g.t == backend.t


def test_wrist_depth_sees_the_surface_at_the_right_distance(backend, hold):
    spec, _, _ = press_surface(center=(0.55, 0.0, 0.10))
    backend.add_object(spec)
    model = RobotModel(backend.urdf, *backend.tool.tcp_in_flange())
    q = model.ik(np.array([0.55, 0, 0.25]), np.diag([1.0, -1.0, -1.0]), HOME_Q)
    backend.reset(q)
    frame = backend.render("wrist")
    cam_p = frame.pose[:3]
    ray = quat_to_matrix(frame.pose[3:])[:, 2]  # optical axis
    expected = (cam_p[2] - 0.10) / -ray[2]  # distance along the axis to the plane z = 0.10
    assert abs(float(frame.depth[16, 16]) - expected) < 0.01


def test_backend_config_rejects_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("mujoco")
    assert BackendConfig().dt == 1e-3
