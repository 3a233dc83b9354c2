"""SAPIEN backend on known answers, plus the engine facts its conversions rely on.

Each test states the physics it expects. Engine-internal checks (joint frame of the F/T reaction,
hidden defaults, spring mount) reach into the backend's private handles on purpose: they pin the
SAPIEN 3.0.3 behaviour the conversions were built on, so an upgrade that changes it fails here.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pinocchio as pin
import pytest

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix
from fp_adapter_sims.base import GRAVITY, BackendConfig, CameraSpec, ObjectSpec
from fp_adapter_sims.robot import HOME_Q
from fp_adapter_sims.scenes import make_backend

with warnings.catch_warnings():  # "Failed to find system libvulkan" on CPU-only machines
    warnings.simplefilter("ignore")
    pytest.importorskip("sapien", reason="SAPIEN is the optional [sapien] extra "
                                         "(scripts/install.sh installs it)")
    import sapien.physx as px

from fp_adapter_sims.sapien_backend import SapienBackend, sapien_render_available  # noqa: E402

POSTURES = [HOME_Q,  # tool straight down
            np.array([0.4, -0.3, 0.3, -1.9, 0.4, 1.9, 0.8]),  # tool tilted: com offset matters
            np.array([-0.5, 0.5, -0.3, -1.5, -0.8, 1.2, -1.0])]
# Looks at the arm from the front (+x), OpenCV axes: x_cam = +y, y_cam = -z, z_cam = -x.
FRONT_R = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAMERAS = (CameraSpec("front", 64, 48, mount="world",
                      pose=(1.6, 0.0, 0.5, *matrix_to_quat(FRONT_R))),
           CameraSpec("wrist", 40, 32, mount="wrist", depth=True))


class Model:
    """pinocchio on the backend's own URDF: PD hold with full inverse dynamics, TCP kinematics."""

    def __init__(self, be: SapienBackend) -> None:
        self.be = be
        self.m = pin.buildModelFromUrdf(str(be.urdf))
        self.d = self.m.createData()
        self.fid = self.m.getFrameId("fp_tool")
        self.tcp_local = np.array(be.tool.tcp_xyz)

    def hold(self, q_ref, st, kp=400.0, kd=30.0) -> np.ndarray:
        tau = pin.rnea(self.m, self.d, st.q, st.dq, np.zeros(7)) + kp * (q_ref - st.q) - kd * st.dq
        return np.clip(tau, -self.be.tau_max, self.be.tau_max)

    def tcp(self, q, dq):
        """TCP position, rotation (flange axes; tcp_rpy = 0) and twist [v_tcp, w] in the world."""
        pin.forwardKinematics(self.m, self.d, q, dq)
        pin.updateFramePlacements(self.m, self.d)
        M = self.d.oMf[self.fid]
        v = pin.getFrameVelocity(self.m, self.d, self.fid, pin.LOCAL_WORLD_ALIGNED)
        r = M.rotation @ self.tcp_local
        return M.translation + r, M.rotation, np.r_[v.linear + np.cross(v.angular, r), v.angular]

    def jacobian_tcp(self, q):
        pin.computeJointJacobians(self.m, self.d, q)
        pin.updateFramePlacements(self.m, self.d)
        J = pin.getFrameJacobian(self.m, self.d, self.fid, pin.LOCAL_WORLD_ALIGNED)
        r = self.d.oMf[self.fid].rotation @ self.tcp_local
        return np.vstack([J[:3] - pin.skew(r) @ J[3:], J[3:]])


@pytest.fixture
def be():
    b = SapienBackend(BackendConfig(cameras=CAMERAS))
    yield b
    b.close()


def run_hold(be, model, q_ref, steps, before_step=None, **gains):
    for k in range(steps):
        st = be.read()
        if before_step is not None:
            before_step(k, st)
        be.step(model.hold(q_ref, st, **gains))
    return be.read()


# -- construction and engine facts -----------------------------------------------------------------
def test_engine_settings_pgs_no_hidden_defaults_and_global_config_restored(be):
    assert be.system.config.enable_tgs is False  # PGS
    assert px.get_scene_config().enable_tgs is True  # the global default is left as it was
    assert np.allclose(be.system.config.gravity, GRAVITY)
    assert be.scene.timestep == pytest.approx(1e-3)
    assert be.renderer_name == ("sapien" if sapien_render_available() else "pybullet-tiny-mirror")
    for lk in be.robot.links:
        assert lk.linear_damping == 0.0 and lk.angular_damping == 0.0
    for j in be.robot.active_joints:
        assert j.friction == 0.0 and j.stiffness == 0.0 and j.damping == 0.0
    # URDF inertias kept (pybullet_data's placeholders and the tool's own values).
    assert be._tool.mass == pytest.approx(0.6) and np.allclose(be._tool.inertia, [1.2e-3, 1.2e-3, 3e-4])
    assert np.allclose(be._tool.cmass_local_pose.p, be.tool.com, atol=1e-7)
    link7 = next(lk for lk in be.robot.links if lk.name == "panda_link7")
    assert link7.mass == pytest.approx(0.2) and np.allclose(link7.inertia, 0.1)


def test_ft_joint_frame_is_the_child_link_turned_180_deg_about_x(be):
    # SAPIEN's URDF fixed joint: pose_in_child.q = +-[0, 1, 0, 0]. Checked empirically too: at
    # rest the parent holds the tool up (+m g along world z); only the joint frame says so.
    assert np.allclose(np.abs(be._tool.joint.pose_in_child.q), [0, 1, 0, 0], atol=1e-6)
    model = Model(be)
    for q in POSTURES[:2]:
        be.reset(q)
        run_hold(be, model, q, 50)
        F = be.robot.get_link_incoming_joint_forces()[be._tool_index].astype(float)
        p, R = be._flange()
        Rj = R @ quat_to_matrix(np.asarray(be._tool.joint.pose_in_child.q, dtype=float))
        up = -be.tool.mass * GRAVITY
        assert np.allclose(Rj @ F[:3], up, atol=2e-3), Rj @ F[:3]
        assert not np.allclose(R @ F[:3], up, atol=0.5)  # read in the link frame: wrong
        # Moment about the joint origin (the flange), not about the tool's centre of mass.
        com = p + R @ np.array(be.tool.com)
        assert np.allclose(Rj @ F[3:], np.cross(com - p, up), atol=2e-4)


# -- (1) gravity compensation ----------------------------------------------------------------------
@pytest.mark.parametrize("posture", range(len(POSTURES)))
def test_wrench_is_zero_at_rest_under_gravity_compensated_hold(be, posture):
    q = POSTURES[posture]
    st0 = be.reset(q)
    assert not st0.wrench.any(), st0.wrench  # zero until the first step, as on PyBullet
    st = run_hold(be, Model(be), q, 300)
    assert np.abs(st.wrench[:3]).max() < 1e-3, st.wrench  # measured ~2e-6 N (float32 engine)
    assert np.abs(st.wrench[3:]).max() < 1e-4, st.wrench
    assert not be.scene.get_contacts(), "self-collision must be off, nothing else is there"


# -- (2) known push --------------------------------------------------------------------------------
@pytest.mark.parametrize("posture", [0, 1])
def test_known_push_at_an_offset_gives_the_opposite_wrench_about_the_tcp(be, posture):
    q = POSTURES[posture]
    be.reset(q)
    F = np.array([3.0, -2.0, 10.0])
    offset = np.array([0.02, 0.05, -0.01])

    def push(k, st):
        tcp, _ = be.tcp_pose()
        be.apply_external_force(F, tcp + offset)

    st = run_hold(be, Model(be), q, 600, push, kp=2000.0, kd=80.0)
    assert np.abs(st.wrench[:3] - -F).max() < 2e-3, st.wrench  # measured ~1e-4 N
    assert np.abs(st.wrench[3:] - np.cross(offset, -F)).max() < 2e-4, st.wrench


def test_external_force_acts_for_one_step_only(be):
    model = Model(be)
    be.reset(HOME_Q)
    tcp, _ = be.tcp_pose()
    be.apply_external_force(np.array([0.0, 0.0, 50.0]), tcp)
    be.step(model.hold(HOME_Q, be.read()))
    assert be.read().wrench[2] < -20.0
    be.step(model.hold(HOME_Q, be.read()))
    assert abs(be.read().wrench[2]) < 1.0


# -- (3) pressing and sliding on a compliant static box --------------------------------------------
def press_and_slide(be, steps_press=1200, steps_slide=1500, force=15.0, speed=0.05):
    """Cartesian force/impedance: -force along z, x/y and orientation held, then slide along x."""
    model = Model(be)
    st = be.reset(HOME_Q)
    p0, R0, _ = model.tcp(st.q, st.dq)
    log = []
    for k in range(steps_press + steps_slide):
        st = be.read()
        p, R, tw = model.tcp(st.q, st.dq)
        J = model.jacobian_tcp(st.q)
        target = p0 + np.array([speed * max(0, k - steps_press) * be.dt, 0.0, 0.0])
        f = 800.0 * (target - p) - 60.0 * tw[:3]
        f[2] = -force * min(1.0, k / 300) - 30.0 * tw[2]
        m = 60.0 * pin.log3(R0 @ R.T) - 3.0 * tw[3:]
        tau = pin.rnea(model.m, model.d, st.q, st.dq, np.zeros(7)) + J.T @ np.r_[f, m] - 1.0 * st.dq
        be.step(np.clip(tau, -be.tau_max, be.tau_max))
        if k in (steps_press - 1, steps_press + steps_slide - 1):
            log.append((be.read().wrench, be.contact_wrench(), be.object_pose("pad")))
        elif k > steps_press + 500:
            w = be.read().wrench
            log.append(w)
    return p0, log


def test_pressing_a_compliant_static_box_ft_matches_contacts_spring_and_friction(be):
    k_spring, mu = 2e4, 0.6
    be.reset(HOME_Q)
    tcp0, _ = be.tcp_pose()
    nominal = np.array([tcp0[0], tcp0[1], tcp0[2] - 0.01 - 0.02])  # top face 1 cm below the tip
    be.add_object(ObjectSpec("pad", "box", (0.2, 0.2, 0.02), pose=(*nominal, 1, 0, 0, 0),
                             friction=mu, contact_stiffness=k_spring))
    _, log = press_and_slide(be)
    (w_press, c_press, pad_press), *sliding, (w_end, c_end, pad_end) = log
    # Pressing at rest: the sensor and the summed contact normals agree; the spring carries it.
    assert w_press[2] < -14.0
    assert abs(w_press[2] - c_press[2]) < 0.02, (w_press, c_press)  # measured ~2e-3 N
    assert np.allclose(w_press[3:], c_press[3:], atol=5e-3), (w_press, c_press)
    assert abs((nominal[2] - pad_press[2]) - (-c_press[2]) / k_spring) < 2e-5, pad_press
    assert np.allclose(pad_press[:2], nominal[:2], atol=1e-6)  # locked across the normal
    # Sliding along +x at 5 cm/s: Coulomb friction mu * N opposes it (PyBullet's product
    # mu_object * 1.0 reproduced under PhysX averaging); contacts report normals only.
    w = np.array(sliding)
    ratio = w[:, 0] / -w[:, 2]
    assert abs(ratio.mean() - mu) < 0.01 and ratio.std() < 0.01, (ratio.mean(), ratio.std())
    assert abs(w_end[2] - c_end[2]) < 0.1
    assert w_end[0] > 8.0 and abs(c_end[0]) < 0.01  # the sensor feels friction, contacts do not
    assert np.std(w[:, 2]) < 0.2  # compliant contact: no chatter


def test_spring_mount_is_k_along_any_compliance_axis_and_rigid_across(be):
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    k = 5e3
    be.add_object(ObjectSpec("pad", "box", (0.05, 0.05, 0.05), pose=(0.0, 0.6, 0.3, 1, 0, 0, 0),
                             friction=0.5, contact_stiffness=k, compliance_axis=tuple(axis)))
    body = be._bodies["pad"]
    F_along, F_across = 10.0 * axis, np.array([0.0, 0.0, 40.0])
    model = Model(be)
    be.reset(HOME_Q)

    def push(k, st):
        body.add_force_torque((F_along + F_across).astype(np.float32),
                              np.array([0.5, -0.3, 0.2], dtype=np.float32))

    run_hold(be, model, HOME_Q, 1500, push)
    d = be.object_pose("pad")[:3] - np.array([0.0, 0.6, 0.3])
    assert abs(d @ axis - 10.0 / k) < 2e-5, d
    assert np.abs(d - (d @ axis) * axis).max() < 1e-5, d
    assert np.allclose(quat_to_matrix(be.object_pose("pad")[3:]), np.eye(3), atol=1e-4)
    # Teleporting moves the nominal pose with it.
    be.set_object_pose("pad", np.array([0.1, 0.5, 0.2, 1, 0, 0, 0]))
    run_hold(be, model, HOME_Q, 50)
    assert np.allclose(be.object_pose("pad")[:3], [0.1, 0.5, 0.2], atol=1e-6)


def test_compliant_dynamic_object_sinks_m_g_over_k_and_rigid_objects_do_not(be):
    k, m, r = 4e3, 0.5, 0.03
    be.add_object(ObjectSpec("floor", "box", (0.3, 0.3, 0.02), pose=(0.0, 0.6, -0.02, 1, 0, 0, 0)))
    be.add_object(ObjectSpec("soft", "sphere", (r,), pose=(0.1, 0.6, r, 1, 0, 0, 0), mass=m,
                             contact_stiffness=k))
    be.add_object(ObjectSpec("hard", "sphere", (r,), pose=(-0.1, 0.6, r, 1, 0, 0, 0), mass=m))
    zs = []

    def record(k, st):
        if k >= 500:
            zs.append([be.object_pose("soft")[2], be.object_pose("hard")[2]])

    be.reset(HOME_Q)
    run_hold(be, Model(be), HOME_Q, 1500, record)
    soft, hard = np.mean(zs, axis=0)
    assert abs((r - soft) - m * 9.81 / k) < 0.05 * m * 9.81 / k, soft  # undamped: mean of a swing
    assert abs(r - hard) < 2e-4, hard


def test_friction_is_the_product_for_the_tool_and_squares_average_between_objects(be):
    # Tool copies: (mu_tool_copy + mu^2) / 2 == mu * 1.0 for each object friction.
    be.add_object(ObjectSpec("a", "box", (0.3, 0.2, 0.02), pose=(0, 0.6, 0.0, 1, 0, 0, 0),
                             friction=0.3))
    be.add_object(ObjectSpec("b", "box", (0.1, 0.1, 0.02), pose=(0, -0.6, 0.0, 1, 0, 0, 0),
                             friction=0.8))
    be.add_object(ObjectSpec("c", "box", (0.03, 0.03, 0.03), pose=(0, 0.6, 0.05, 1, 0, 0, 0),
                             mass=1.0, friction=0.3))
    copies = {}
    for s in be._tool.collision_shapes:
        copies.setdefault(s.collision_groups[1], s.physical_material.dynamic_friction)
    for name, mu in (("a", 0.3), ("b", 0.8)):
        shape = be._bodies[name].collision_shapes[0]
        obj_mu = shape.physical_material.dynamic_friction
        tool_mu = copies[shape.collision_groups[0] & ~7]
        assert (tool_mu + obj_mu) / 2 == pytest.approx(mu * 1.0, abs=1e-6)
    assert len(be._tool_classes) == 2  # "c" shares the class of "a"
    # Between objects: a 1 kg box with mu 0.3 on a mu 0.3 floor, pushed with 5 N: mu_eff = 0.09.
    model = Model(be)
    be.reset(HOME_Q)
    run_hold(be, model, HOME_Q, 200)  # settle
    c = be._bodies["c"]
    run_hold(be, model, HOME_Q, 300, lambda k, st: c.add_force_torque(
        np.array([5.0, 0, 0], dtype=np.float32), np.zeros(3, dtype=np.float32)))
    a = float(c.linear_velocity[0]) / 0.3
    assert (5.0 - a) / 9.81 == pytest.approx(0.09, abs=0.005)


# -- (3b) supports: an object slides on the table with its own coefficient, on both engines --------
def _slide_on_tilted_support(name, hold, tilt_deg, T=0.4):
    """Two 0.5 kg boxes (mu 0.4 added before the support, mu 0.7 after it) released at rest on a
    static support tilted ``tilt_deg``, the arm held away from it. Known answer: a box slides
    downhill with ``a = g (sin th - mu cos th)`` where ``tan th > mu``, sticks otherwise. Returns,
    per mu, the fitted acceleration, the mu it implies and the largest drift off the slope line."""
    th = math.radians(tilt_deg)
    R = axis_angle_to_matrix([0.0, 1.0, 0.0], th)
    q, n, down, side = matrix_to_quat(R), R[:, 2], R[:, 0], R[:, 1]  # x axis: (cos, 0, -sin)
    center, half, h = np.array([0.0, 0.9, 0.4]), (0.3, 0.2, 0.02), 0.015
    start = {mu: center + n * (half[2] + h) - down * 0.2 + side * (0.08 if mu > 0.5 else -0.08)
             for mu in (0.4, 0.7)}

    def box(mu):
        return ObjectSpec(f"box{mu}", "box", (0.03, 0.03, h), pose=(*start[mu], *q), mass=0.5,
                          friction=mu)

    with make_backend(name) as b:
        b.add_object(box(0.4))
        b.add_object(ObjectSpec("slope", "box", half, pose=(*center, *q), friction=1.0,
                                support=True))
        b.add_object(box(0.7))
        b.reset(HOME_Q)
        h_ = hold(b)
        ts, d = [], {mu: [] for mu in start}
        for _ in range(int(T / b.dt)):
            b.step(h_.torque(HOME_Q, b.read()))
            ts.append(b.t)
            for mu in start:
                d[mu].append(b.object_pose(f"box{mu}")[:3] - start[mu])
    ts = np.array(ts)
    out = {}
    for mu, dm in d.items():
        dm = np.array(dm)
        s = dm @ down
        sel = ts > 0.05  # after the first contact transient
        a = 2.0 * np.polyfit(ts[sel], s[sel], 2)[0]
        out[mu] = (a, math.tan(th) - a / (-GRAVITY[2] * math.cos(th)), np.abs(dm @ n).max())
    return out


@pytest.mark.parametrize("name", ["pybullet", "sapien"])
def test_boxes_slide_on_a_tilted_support_with_their_own_friction(name, hold):
    # 45 deg: both slide; a = g (sin - mu cos) gives mu back. Measured: |mu_est - mu| < 3e-5 on
    # both engines (PhysX averaging without the support copies would give (mu^2 + 1) / 2:
    # 0.58 and 0.745).
    for mu, (a, mu_est, off) in _slide_on_tilted_support(name, hold, 45.0).items():
        assert a > 1.0 and mu_est == pytest.approx(mu, rel=0.02), (mu, a, mu_est)
        assert off < 1e-3  # stays on the face
    # 30 deg (tan = 0.577): mu 0.4 slides at g (sin - 0.4 cos) = 1.507 m/s^2, mu 0.7 sticks.
    res = _slide_on_tilted_support(name, hold, 30.0)
    a, mu_est, _ = res[0.4]
    assert a == pytest.approx(-GRAVITY[2] * (0.5 - 0.4 * math.cos(math.radians(30))), rel=0.03)
    assert mu_est == pytest.approx(0.4, rel=0.02)
    assert abs(res[0.7][0]) < 1e-3, res[0.7]


def _meets(a, b) -> bool:
    """SAPIEN 3's collision-group rule (``PhysxCollisionShape.set_collision_groups``)."""
    ga, gb = a.collision_groups, b.collision_groups
    if (ga[2] & gb[2]) and (ga[3] & 0xFFFF) == (gb[3] & 0xFFFF):
        return False
    return bool((ga[0] & gb[1]) or (ga[1] & gb[0]))


def test_support_copies_are_lazy_exact_and_each_pair_meets_once(be):
    spec = {
        "a": ObjectSpec("a", "box", (0.03, 0.03, 0.03), pose=(0.0, 0.6, 0.03, 1, 0, 0, 0),
                        mass=0.5, friction=0.4),
        "t1": ObjectSpec("t1", "box", (0.3, 0.2, 0.02), pose=(0.0, 0.7, -0.02, 1, 0, 0, 0),
                         friction=1.0, support=True),
        "b": ObjectSpec("b", "box", (0.03, 0.03, 0.03), pose=(0.1, 0.6, 0.03, 1, 0, 0, 0),
                        mass=0.5, friction=0.7),
        "s": ObjectSpec("s", "box", (0.03, 0.03, 0.03), pose=(-0.1, 0.6, 0.03, 1, 0, 0, 0),
                        friction=0.25),  # static: never meets a support, gets no copy there
        "one": ObjectSpec("one", "sphere", (0.02,), pose=(-0.2, 0.8, 0.02, 1, 0, 0, 0), mass=0.1,
                          friction=1.0),  # meets the support's own shape, exact without a copy
        "t2": ObjectSpec("t2", "box", (0.2, 0.2, 0.02), pose=(0.0, -0.7, -0.02, 1, 0, 0, 0),
                         friction=1.0, support=True, contact_stiffness=1e4),  # spring-mounted
        "c": ObjectSpec("c", "box", (0.02, 0.02, 0.02), pose=(0.0, -0.7, 0.02, 1, 0, 0, 0),
                        mass=0.2, friction=0.4),  # shares a's class: no new copy
    }
    for s in spec.values():
        be.add_object(s)
    assert be._support_classes == [0.4, 0.7]
    assert [len(be._bodies[n].collision_shapes) for n in ("t1", "t2")] == [3, 3]
    assert be._bodies["t2"].mass == pytest.approx(0.5)  # later copies leave the spring's mass
    # Every pair of shapes that can meet, with the friction PhysX gives it (the average).
    shapes = [(f"tool{s.collision_groups[1]}", s) for s in be._tool.collision_shapes]
    shapes += [("arm", s) for lk in be.robot.links if lk is not be._tool
               for s in lk.collision_shapes]
    shapes += [(n, s) for n in spec for s in be._bodies[n].collision_shapes]
    pairs: dict[tuple[str, str], list[float]] = {}  # (body, body) -> mu of each shape pair
    for i, (na, sa) in enumerate(shapes):
        for nb, sb in shapes[i + 1:]:
            if na != nb and _meets(sa, sb):
                mu = (sa.physical_material.dynamic_friction
                      + sb.physical_material.dynamic_friction) / 2
                pairs.setdefault(tuple(sorted((na, nb))), []).append(mu)

    def pop(name, other):  # the one tool copy (all its shapes) or the one shape pair meeting
        keys = [k for k in pairs if other in k and any(
            x == name or (name == "tool" and x.startswith("tool")) for x in k if x != other)]
        assert len(keys) == 1, (name, other, keys)
        return pairs.pop(keys[0])

    n_tool = len(be._tool_shapes)
    dynamic = [n for n, s in spec.items() if s.mass > 0]
    for sup in ("t1", "t2"):
        assert pop("tool", sup) == pytest.approx([1.0] * n_tool)  # 1 * TOOL_FRICTION
        for n in dynamic:  # one shape pair each (no double contact), PyBullet's mu * 1
            assert pop(n, sup) == pytest.approx([spec[n].friction]), n
        assert pop("arm", sup)  # the arm's links, several
        assert not any(sup in k for k in pairs), [k for k in pairs if sup in k]  # nothing else
    for n, s in spec.items():
        if not s.support:  # the tool: its copy of the object's friction only, mu * 1
            assert pop("tool", n) == pytest.approx([s.friction] * n_tool), n
    assert not any(x.startswith("tool") for k in pairs for x in k), pairs
    # Dynamics on a support added after the boxes: pushed with F = 2 mu m g, a = mu g.
    be.set_object_pose("s", np.array([2.0, 2.0, 2.0, 1, 0, 0, 0]))
    model = Model(be)
    be.reset(HOME_Q)
    run_hold(be, model, HOME_Q, 100)
    v0 = {n: float(be._bodies[n].linear_velocity[0]) for n in ("a", "b")}

    def push(k, st):
        for n in ("a", "b"):
            F = 2.0 * spec[n].friction * spec[n].mass * -GRAVITY[2]
            be._bodies[n].add_force_torque(np.array([F, 0, 0], dtype=np.float32),
                                           np.zeros(3, dtype=np.float32))

    run_hold(be, model, HOME_Q, 200, push)
    for n in ("a", "b"):
        a = (float(be._bodies[n].linear_velocity[0]) - v0[n]) / 0.2
        assert a / -GRAVITY[2] == pytest.approx(spec[n].friction, rel=0.02), (n, a)


def test_too_many_distinct_frictions_raise_a_clear_error_and_add_nothing(be):
    for i in range(29):
        be.add_object(ObjectSpec(f"o{i}", "sphere", (0.01,), pose=(0.0, 0.6 + 0.03 * i, 0.01,
                                                                  1, 0, 0, 0), friction=0.01 * (i + 1)))
    n_shapes = len(be._tool.collision_shapes)
    with pytest.raises(ValueError, match="at most 29 distinct object frictions"):
        be.add_object(ObjectSpec("table", "box", (0.3, 0.3, 0.02), friction=1.0, support=True))
    assert "table" not in be.objects and len(be._tool.collision_shapes) == n_shapes
    be.add_object(ObjectSpec("again", "sphere", (0.01,), mass=0.1, friction=0.05))  # known class


# -- (4) torque checks -----------------------------------------------------------------------------
@pytest.mark.parametrize("tau", [np.full(7, np.nan), np.array([0, 0, 0, 0, 0, 0, np.inf]),
                                 np.array([0, 0, 0, 0, 0, 0, 13.0]), np.full(7, -1e3), np.zeros(8)])
def test_bad_torques_raise_and_do_not_step(be, tau):
    st0 = be.reset(HOME_Q)
    with pytest.raises(ValueError):
        be.step(tau)
    assert be.t == 0.0 and np.array_equal(be.read().q, st0.q)
    be.step(be.tau_max * 0.999)  # at the limit is fine


# -- (5) state types, kinematics, reset ------------------------------------------------------------
def test_state_is_float64_and_tcp_pose_twist_match_pinocchio(be):
    model = Model(be)
    st = be.reset(POSTURES[2])
    assert st.t == 0.0 and np.allclose(st.q, POSTURES[2], atol=1e-6) and not st.dq.any()
    for _ in range(2):
        assert st.q.dtype == np.float64 and st.dq.dtype == np.float64 and st.wrench.dtype == np.float64
        p, R, tw = model.tcp(st.q, st.dq)
        bp, bR = be.tcp_pose()
        assert np.allclose(p, bp, atol=2e-6) and np.allclose(R, bR, atol=2e-6)
        assert np.allclose(tw, be.tcp_twist(), atol=1e-5), (tw, be.tcp_twist())
        assert np.allclose(be.tcp_pose7()[:3], bp) and np.allclose(st.flange_R @ be.tool.tcp_xyz
                                                                    + st.flange_p, bp)
        st = run_hold(be, model, POSTURES[2] + 0.1, 150)  # moving: twist is non-zero
        assert np.abs(st.dq).max() > 0.05
    # reset: t = 0, exactly at q0, at rest, and the torque does not persist.
    st = be.reset(HOME_Q)
    assert be.t == 0.0 and np.allclose(st.q, HOME_Q, atol=1e-6) and not st.dq.any()
    assert not be.robot.get_qf().any()


@pytest.mark.parametrize("name", ["pybullet", "sapien"])
def test_reset_reports_q0_at_rest_with_an_exactly_zero_wrench_until_the_first_step(name, hold):
    q0 = POSTURES[1]
    with make_backend(name) as b:
        b.reset(HOME_Q)
        hold(b).run(HOME_Q + 0.2, 200)  # moving, loaded: the sensor reads something
        assert np.abs(b.read().dq).max() > 0.05
        for _ in range(2):  # reset() and the reads after it, until a step
            st = b.reset(q0) if _ == 0 else b.read()
            assert st.t == 0.0 and b.t == 0.0
            assert np.array_equal(st.q, q0) and st.q.dtype == np.float64
            assert not st.dq.any() and not st.wrench.any(), (st.dq, st.wrench)
        tcp, _ = b.tcp_pose()
        b.apply_external_force(np.array([0.0, 0.0, 20.0]), tcp)
        b.step(hold(b).torque(q0, st))
        assert b.read().wrench[2] < -5.0  # live from the first step on


def test_ft_noise_is_white_with_the_configured_std():
    with SapienBackend(BackendConfig(ft_noise=(0.2, 0.01), seed=3)) as b:
        b.reset(HOME_Q)
        w = np.array([b.read().wrench for _ in range(2000)])
    assert np.allclose(w[:, :3].std(0), 0.2, rtol=0.1) and np.allclose(w[:, 3:].std(0), 0.01, rtol=0.1)
    assert np.abs(w.mean(0)).max() < 0.02


# -- (6) cameras -----------------------------------------------------------------------------------
def test_world_and_wrist_cameras_shapes_types_and_mirror_agrees_with_pybullet(be):
    from fp_adapter_sims.pybullet_backend import PyBulletBackend

    box = ObjectSpec("box", "box", (0.05, 0.05, 0.05), pose=(0.6, 0.0, 0.05, 1, 0, 0, 0),
                     mass=0.3, rgba=(0.9, 0.2, 0.2, 1.0))
    be.add_object(box)
    be.reset(POSTURES[1])
    front, wrist = be.render("front"), be.render("wrist")
    assert front.rgb.shape == (48, 64, 3) and front.rgb.dtype == np.uint8 and front.depth is None
    assert wrist.rgb.shape == (32, 40, 3) and wrist.depth.shape == (32, 40)
    assert wrist.depth.dtype == np.float32 and np.all(wrist.depth > 0)
    assert front.renderer == wrist.renderer == be.renderer_name
    assert front.t == be.t and front.K.shape == (3, 3) and front.pose.shape == (7,)
    assert front.rgb.std() > 5.0
    p, R = be._flange()
    assert np.allclose(wrist.pose[:3], p + R @ np.array(be.tool.camera_xyz), atol=1e-9)
    if be.renderer_name != "pybullet-tiny-mirror":
        return
    # The mirror is posed from SAPIEN's state: the same picture as the PyBullet backend's.
    with PyBulletBackend(BackendConfig(cameras=CAMERAS)) as pb:
        pb.add_object(box)
        pb.reset(POSTURES[1])
        ref = pb.render("front")
    assert np.abs(front.rgb.astype(int) - ref.rgb.astype(int)).mean() < 1.0
    # ...and it follows the arm.
    be.reset(HOME_Q)
    assert np.abs(be.render("front").rgb.astype(int) - front.rgb.astype(int)).mean() > 1.0


# -- (7) no hidden damping -------------------------------------------------------------------------
def _free_swing_error(b, q0, n=20):
    model = pin.buildModelFromUrdf(str(b.urdf))
    data = model.createData()
    st = b.reset(q0)
    q, dq, tau = st.q.copy(), np.zeros(7), np.zeros(7)  # gravity uncompensated
    for _ in range(n):
        b.step(tau)
        dq = dq + b.dt * pin.aba(model, data, q, dq, tau)  # semi-implicit Euler, as PhysX
        q = q + b.dt * dq
    st = b.read()
    assert np.abs(dq).max() > 0.3  # it really swings
    return np.abs(st.q - q).max(), np.abs(st.dq - dq).max()


@pytest.mark.parametrize("posture", [0, 1])
def test_free_swing_matches_pinocchio_aba_and_would_not_with_sapien_defaults(be, posture):
    eq, edq = _free_swing_error(be, POSTURES[posture])
    assert eq < 2e-6 and edq < 1e-5, (eq, edq)
    # The same check catches SAPIEN's defaults (0.05 link damping, 0.05 joint friction).
    for lk in be.robot.links:
        lk.set_linear_damping(0.05)
        lk.set_angular_damping(0.05)
    for j in be.robot.active_joints:
        j.set_friction(0.05)
    eq, edq = _free_swing_error(be, POSTURES[posture])
    assert edq > 0.01, edq


def test_tool_copies_replicate_every_tool_primitive():
    from fp_adapter_sims.robot import Shape, ToolSpec

    tool = ToolSpec("paddle", 0.4, (0.0, 0.0, 0.03), (1e-3, 1e-3, 1e-3),
                    (Shape("box", (0.03, 0.01, 0.02), (0.0, 0.0, 0.03), (0.0, 0.0, 0.3)),
                     Shape("cylinder", (0.01, 0.04), (0.0, 0.0, 0.07)),
                     Shape("sphere", (0.012,), (0.0, 0.0, 0.09))), tcp_xyz=(0.0, 0.0, 0.1))
    with SapienBackend(BackendConfig(tool=tool)) as b:
        b.add_object(ObjectSpec("s", "sphere", (0.05,), pose=(0.3, 0.4, 0.3, 1, 0, 0, 0)))
        shapes = b._tool.collision_shapes
        assert len(shapes) == 6 and b._tool.mass == pytest.approx(0.4)
        for orig, copy in zip(shapes[:3], shapes[3:], strict=True):
            assert type(orig) is type(copy)
            assert np.allclose(orig.local_pose.p, copy.local_pose.p)
            assert np.allclose(orig.local_pose.q, copy.local_pose.q)


def test_visual_only_object_touches_nothing(be):
    be.reset(HOME_Q)
    tcp, _ = be.tcp_pose()
    be.add_object(ObjectSpec("sticker", "box", (0.05, 0.05, 0.001), pose=(*tcp, 1, 0, 0, 0),
                             collide=False))
    st = run_hold(be, Model(be), HOME_Q, 50)
    assert not be.scene.get_contacts() and np.abs(st.wrench).max() < 1e-3
    assert np.allclose(be.object_pose("sticker")[:3], tcp, atol=1e-6)
    assert not be._tool_classes  # no tool copy made for it


def test_close_is_idempotent_and_object_names_are_unique():
    b = SapienBackend(BackendConfig())
    b.add_object(ObjectSpec("x", "cylinder", (0.02, 0.05), pose=(0.3, 0.4, 0.3, 1, 0, 0, 0),
                            mass=0.1))
    with pytest.raises(ValueError):
        b.add_object(ObjectSpec("x", "sphere", (0.02,)))
    b.close()
    b.close()
