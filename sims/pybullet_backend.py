"""PyBullet backend: 1 kHz torque control, a fixed-joint F/T sensor at the flange, TinyRenderer.

Engine facts this module handles (each checked in ``tests/test_backends.py``):

* the default velocity motors are switched off, then torques are applied every step;
* PyBullet's hidden 0.04 linear/angular link damping and any joint damping are zeroed, so the
  engine agrees with the controller's pinocchio model;
* ``URDF_USE_INERTIA_FROM_FILE`` keeps the URDF inertias (PyBullet recomputes them otherwise);
* the fixed-joint reaction is the wrench the flange applies on the tool, in the tool link's axes,
  moment about the tool's centre of mass; it is converted at this boundary (:func:`ft_to_tcp_wrench`);
* link states are cached from before the last integration step unless
  ``computeForwardKinematics=1`` is asked, which puts them one tick behind the joint states;
* a smooth Bullet cylinder lying on its side drifts into a roll by itself (contact-manifold jitter:
  from rest, ~0.15 m in 3 s on the compliant table); dynamic cylinders get a rolling friction of
  :data:`CYLINDER_ROLLING_FRICTION` (Bullet combines it with the partner's Coulomb coefficient, 1
  for the table and the tool), which holds them still and resists a roll with
  ``CYLINDER_ROLLING_FRICTION * N`` N*m, a rolling-resistance coefficient below 0.01 for
  the task's cylinders (SAPIEN's cylinder stays at rest without it);
* forces applied with ``applyExternalForce`` act for the next ``stepSimulation`` only;
* quaternions cross as ``[x, y, z, w]`` only inside this file.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb
from numba import njit

from fp_adapter.data.camera import CameraImage
from fp_adapter.spatial import cross3, quat_from_xyzw, quat_to_matrix, quat_to_xyzw
from fp_adapter_sims.base import (
    GRAVITY,
    ROBOT_LINKS,
    Backend,
    BackendConfig,
    ObjectSpec,
    RobotState,
)
from fp_adapter_sims.render import add_pybullet_visual, camera_pose, render_pybullet
from fp_adapter_sims.robot import ARM_JOINTS, FT_JOINT

__all__ = ["PyBulletBackend"]

TOOL_FRICTION = 1.0  # the tool's own coefficient: PyBullet multiplies it with the object's
CYLINDER_ROLLING_FRICTION = 2e-4  # m, on dynamic cylinders: stops Bullet's spurious roll


@njit(cache=True)
def _convert_ft(raw, tcp_local, mass, gravity):  # pragma: no cover - compiled
    """Compiled boundary conversion of one PyBullet reading (the 1 kHz path).

    ``raw`` = tool-link quaternion ``[x, y, z, w]`` | link-frame origin | centre of mass | joint
    reaction (force, moment about the centre of mass, link axes). Returns the flange rotation,
    position and :func:`fp_adapter_sims.base.ft_to_tcp_wrench` of the reading (the tests check the two
    agree).
    """
    n = np.sqrt(raw[0] ** 2 + raw[1] ** 2 + raw[2] ** 2 + raw[3] ** 2)
    x, y, z, w = raw[0] / n, raw[1] / n, raw[2] / n, raw[3] / n
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    p = raw[4:7].copy()
    com = raw[7:10]
    fs = R @ raw[10:13]
    ms = R @ raw[13:16]
    tcp = p + R @ tcp_local
    mg = mass * gravity
    a = com - tcp  # moment arm of both the reaction (taken about the com) and the weight
    f = fs + mg
    wr = np.empty(6)
    wr[:3] = f
    wr[3] = ms[0] + a[1] * f[2] - a[2] * f[1]
    wr[4] = ms[1] + a[2] * f[0] - a[0] * f[2]
    wr[5] = ms[2] + a[0] * f[1] - a[1] * f[0]
    return R, p, wr


class PyBulletBackend(Backend):
    """The arm in a private PyBullet ``DIRECT`` client (no GUI, safe to run many in parallel)."""

    name = "pybullet"

    def __init__(self, config: BackendConfig | None = None) -> None:
        super().__init__(config)
        c = self.client = pb.connect(pb.DIRECT)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=c)
        self.robot = pb.loadURDF(str(self.urdf), useFixedBase=True,
                                 flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        names = {pb.getJointInfo(self.robot, j, physicsClientId=c)[1].decode(): j
                 for j in range(pb.getNumJoints(self.robot, physicsClientId=c))}
        self._arm = [names[n] for n in ARM_JOINTS]
        self._ft = names[FT_JOINT]  # link index == joint index in PyBullet
        self._links = {pb.getJointInfo(self.robot, j, physicsClientId=c)[12].decode(): j
                       for j in range(pb.getNumJoints(self.robot, physicsClientId=c))}
        self._links[pb.getBodyInfo(self.robot, physicsClientId=c)[0].decode()] = -1  # the base
        if set(self._links) != set(ROBOT_LINKS):
            raise RuntimeError(f"pybullet: robot links {sorted(self._links)}, expected {ROBOT_LINKS}")
        self._read_idx = self._arm + [self._ft]
        for link in [-1, *range(pb.getNumJoints(self.robot, physicsClientId=c))]:
            pb.changeDynamics(self.robot, link, linearDamping=0.0, angularDamping=0.0,
                              jointDamping=0.0, physicsClientId=c)
        pb.changeDynamics(self.robot, self._ft, lateralFriction=TOOL_FRICTION, physicsClientId=c)
        pb.setJointMotorControlArray(self.robot, self._arm, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * 7, physicsClientId=c)
        pb.enableJointForceTorqueSensor(self.robot, self._ft, True, physicsClientId=c)
        self._bodies: dict[str, int] = {}
        self._com_local = np.array(self.tool.com, dtype=float)
        self._tcp_local = np.array(self.tool.tcp_xyz, dtype=float)
        self._tcp_R_local = self.tool.tcp_in_flange()[1]
        self._mass = float(self.tool.mass)
        self._ft_valid = False

    # -- scene ---------------------------------------------------------------------------------
    def add_object(self, spec: ObjectSpec) -> None:
        if spec.name in self._bodies:
            raise ValueError(f"pybullet: object {spec.name!r} already exists")
        body = add_pybullet_visual(self.client, spec, collision=spec.collide)
        kw = {"lateralFriction": spec.friction, "linearDamping": 0.0, "angularDamping": 0.0}
        if spec.kind == "cylinder" and spec.mass > 0:
            kw["rollingFriction"] = CYLINDER_ROLLING_FRICTION
        if spec.contact_stiffness is not None:
            damping = spec.contact_damping
            if damping is None:
                damping = 2.0 * np.sqrt(spec.contact_stiffness * max(spec.mass, 1.0))
            kw.update(contactStiffness=spec.contact_stiffness, contactDamping=damping)
        pb.changeDynamics(body, -1, physicsClientId=self.client, **kw)
        self._bodies[spec.name] = body
        self.objects[spec.name] = spec

    def object_pose(self, name: str) -> np.ndarray:
        pos, orn = pb.getBasePositionAndOrientation(self._bodies[name], physicsClientId=self.client)
        return np.concatenate([pos, quat_from_xyzw(orn)])

    def set_object_pose(self, name: str, pose7: np.ndarray) -> None:
        pose7 = np.asarray(pose7, dtype=float)
        b = self._bodies[name]
        pb.resetBasePositionAndOrientation(b, pose7[:3].tolist(), quat_to_xyzw(pose7[3:]),
                                           physicsClientId=self.client)
        pb.resetBaseVelocity(b, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    # -- robot ---------------------------------------------------------------------------------
    def reset(self, q0: np.ndarray | None = None) -> RobotState:
        q0 = np.asarray(self.config.q0 if q0 is None else q0, dtype=float)
        for j, qj in zip(self._arm, q0, strict=True):
            pb.resetJointState(self.robot, j, float(qj), 0.0, physicsClientId=self.client)
        self.t = 0.0
        # The engine fills joint reactions only when it solves a step, and a step now would move
        # the arm: until the first step() the sensor reports zero, as on the real arm at start-up.
        self._ft_valid = False
        return self.read()

    def step(self, tau: np.ndarray) -> None:
        tau = self.check_torque(tau)
        pb.setJointMotorControlArray(self.robot, self._arm, pb.TORQUE_CONTROL,
                                     forces=tau.tolist(), physicsClientId=self.client)
        pb.stepSimulation(physicsClientId=self.client)
        self.t += self.dt
        self._ft_valid = True

    def read(self) -> RobotState:
        js = pb.getJointStates(self.robot, self._read_idx, physicsClientId=self.client)
        ls = pb.getLinkState(self.robot, self._ft, computeForwardKinematics=1,
                             physicsClientId=self.client)
        q = np.array([s[0] for s in js[:7]])
        dq = np.array([s[1] for s in js[:7]])
        R, p, w = _convert_ft(np.array(ls[5] + ls[4] + ls[0] + js[7][2]), self._tcp_local,
                              self._mass, GRAVITY)
        if not self._ft_valid:
            w[:] = 0.0
        return RobotState(self.t, q, dq, self._noisy(w), R, p)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        ls = pb.getLinkState(self.robot, self._ft, computeForwardKinematics=1,
                             physicsClientId=self.client)
        R = quat_to_matrix(quat_from_xyzw(ls[5]))
        return np.array(ls[4]) + R @ self._tcp_local, R @ self._tcp_R_local

    def tcp_twist(self) -> np.ndarray:
        ls = pb.getLinkState(self.robot, self._ft, computeLinkVelocity=1,
                             computeForwardKinematics=1, physicsClientId=self.client)
        R = quat_to_matrix(quat_from_xyzw(ls[5]))
        w = np.array(ls[7])
        v_com = np.array(ls[6])
        r = (np.array(ls[4]) + R @ self._tcp_local) - np.array(ls[0])
        return np.concatenate([v_com + cross3(w, r), w])

    def contact_wrench(self) -> np.ndarray:
        tcp, _ = self.tcp_pose()
        total = np.zeros(6)
        for c in pb.getContactPoints(bodyA=self.robot, linkIndexA=self._ft,
                                     physicsClientId=self.client):
            # Contact normal points from B to A; normalForce pushes A (the tool) along it. The
            # force the tool applies on B is the opposite of what B applies on the tool.
            n = np.array(c[7])
            f_on_tool = (c[9] * n + c[10] * np.array(c[11]) + c[12] * np.array(c[13]))
            point = np.array(c[5])  # on A (the tool)
            f = -f_on_tool
            total[:3] += f
            total[3:] += cross3(point - tcp, f)
        return total

    def apply_link_force(self, link: str, force: np.ndarray, point: np.ndarray | None = None) -> None:
        force, point = self.check_link_force(link, force, point)
        if point is None:
            point = self.link_com(link)
        # WORLD_FRAME: force and point in world coordinates; cleared by the next stepSimulation.
        pb.applyExternalForce(self.robot, self._links[link], force.tolist(), point.tolist(),
                              pb.WORLD_FRAME, physicsClientId=self.client)

    def link_com(self, link: str) -> np.ndarray:
        self.check_link(link)
        i = self._links[link]
        if i < 0:
            pos, _ = pb.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
            return np.array(pos)
        ls = pb.getLinkState(self.robot, i, computeForwardKinematics=1, physicsClientId=self.client)
        return np.array(ls[0])  # linkWorldPosition: the link's centre of mass

    def render(self, camera: str) -> CameraImage:
        spec = self.cameras[camera]
        ls = pb.getLinkState(self.robot, self._ft, computeForwardKinematics=1,
                             physicsClientId=self.client)
        p, R = camera_pose(spec, self.tool, np.array(ls[4]), quat_to_matrix(quat_from_xyzw(ls[5])))
        return render_pybullet(self.client, spec, p, R, self.t)

    def close(self) -> None:
        if getattr(self, "client", None) is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None
