"""Rigid-body model of the arm (pinocchio) with the quantities the 1 kHz controller needs.

The model is built from the *same* URDF the simulator loads
(``fp_adapter_sims.robot.build_robot_urdf``), with an extra operational frame ``tcp`` at
``ToolSpec.tcp_xyz/rpy`` from the flange. Jacobians are ``LOCAL_WORLD_ALIGNED``: they map joint
velocities (rad/s) to the TCP twist ``[v, w]`` (m/s, rad/s) in world axes, ``v`` being the velocity of
the TCP point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["RobotModel"]


class RobotModel:
    """Kinematics and dynamics at one configuration; call :meth:`update` once per tick.

    After ``update(q, dq)``: ``p`` (m) and ``R`` TCP pose in the world, ``J`` (6x7), ``twist``
    (6,), ``M`` (7x7, kg*m^2), ``h`` (7,) Coriolis + gravity torques (N*m), ``Minv`` (7x7, upper
    triangle filled; :meth:`mass_inverse` returns the full matrix).

    Limits, from the URDF's ``<limit>`` tags: ``q_lower`` / ``q_upper`` (rad), ``dq_max`` (rad/s,
    the joint velocity limits), ``tau_max`` (N*m, the effort limits).
    """

    def __init__(self, urdf: str | Path, tcp_xyz, tcp_R: np.ndarray, tool_link: str = "fp_tool"):
        self.model = pin.buildModelFromUrdf(str(urdf))
        if self.model.nq != 7:
            raise ValueError(f"{urdf}: expected a 7-DoF fixed-base arm, got nq={self.model.nq}")
        parent = self.model.frames[self.model.getFrameId(tool_link)]
        placement = parent.placement * pin.SE3(np.asarray(tcp_R, float), np.asarray(tcp_xyz, float))
        frame = pin.Frame("tcp", parent.parentJoint, self.model.getFrameId(tool_link), placement,
                          pin.FrameType.OP_FRAME)
        self.tcp_id = self.model.addFrame(frame)
        self.data = self.model.createData()
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.tau_max = self.model.effortLimit.copy()
        self.dq_max = self.model.velocityLimit.copy()
        if not (np.all(np.isfinite(self.dq_max)) and np.all(self.dq_max > 0)):
            raise ValueError(f"{urdf}: every joint needs a positive velocity limit (rad/s) in its "
                             f"<limit> tag, got {self.dq_max.tolist()}")
        self._il = np.tril_indices(7, -1)
        self.update(pin.neutral(self.model), np.zeros(7))

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Recompute every quantity at joint positions ``q`` (rad) and velocities ``dq`` (rad/s)."""
        m, d = self.model, self.data
        self._q = q
        self._dq = dq
        pin.computeJointJacobians(m, d, q)  # also the forward kinematics of q
        oMf = pin.updateFramePlacement(m, d, self.tcp_id)
        self.J = pin.getFrameJacobian(m, d, self.tcp_id, pin.LOCAL_WORLD_ALIGNED)
        self.p = oMf.translation
        self.R = oMf.rotation
        self.h = pin.nonLinearEffects(m, d, q, dq)
        # Upper triangle only (pinocchio's convention): the controller's compiled law mirrors it.
        self.Minv = pin.computeMinverse(m, d, q)

    @property
    def twist(self) -> np.ndarray:
        """TCP twist ``[v, w]`` (m/s, rad/s, world axes) at the last :meth:`update`."""
        return self.J @ self._dq

    @property
    def M(self) -> np.ndarray:
        """Joint-space inertia (kg*m^2, full symmetric) at the last :meth:`update`."""
        M = pin.crba(self.model, self.model.createData(), self._q)
        M[self._il] = M.T[self._il]
        return M

    def mass_inverse(self) -> np.ndarray:
        """Full symmetric M^-1 (kg^-1 m^-2) at the last :meth:`update`."""
        Mi = self.Minv.copy()
        Mi[self._il] = Mi.T[self._il]
        return Mi

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (m) and rotation in the world at ``q`` (does not touch the cached state)."""
        d = self.model.createData()
        pin.forwardKinematics(self.model, d, q)
        oMf = pin.updateFramePlacement(self.model, d, self.tcp_id)
        return oMf.translation.copy(), oMf.rotation.copy()

    def ik(self, p: np.ndarray, R: np.ndarray, q0: np.ndarray, iters: int = 1000,
           tol: float = 1e-6) -> np.ndarray:
        """Damped least-squares inverse kinematics of the TCP from ``q0``; returns joint angles.

        Steps are limited to 0.2 rad (full Gauss-Newton steps overshoot into the joint limits and
        stall for tilted poses far from ``q0``). Raises ``RuntimeError`` when the pose is not
        reached within ``tol`` (m / rad).
        """
        d = self.model.createData()
        q = np.array(q0, dtype=float)
        target = pin.SE3(np.asarray(R, float), np.asarray(p, float))
        for _ in range(iters):
            pin.forwardKinematics(self.model, d, q)
            oMf = pin.updateFramePlacement(self.model, d, self.tcp_id)
            err6 = pin.log6(oMf.actInv(target)).vector  # in the TCP frame
            if np.linalg.norm(err6) < tol:
                return q
            Jl = pin.computeFrameJacobian(self.model, d, q, self.tcp_id, pin.LOCAL)
            dq = Jl.T @ np.linalg.solve(Jl @ Jl.T + 1e-4 * np.eye(6), err6)
            n = float(np.linalg.norm(dq))
            if n > 0.2:
                dq *= 0.2 / n
            q = np.clip(q + dq, self.q_lower, self.q_upper)
        raise RuntimeError(f"IK did not converge to p={np.round(p, 4).tolist()} (residual "
                           f"{np.linalg.norm(err6):.2e})")
