"""Shared helpers: a gravity-compensated joint hold on any backend, and the pinocchio model."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from fp_adapter_sims.base import BackendConfig


class JointHold:
    """tau = rnea(q, dq, 0) + Kp (q_ref - q) - Kd dq: holds a posture on the backend's own URDF."""

    def __init__(self, backend, kp: float = 400.0, kd: float = 30.0) -> None:
        self.be = backend
        self.model = pin.buildModelFromUrdf(str(backend.urdf))
        self.data = self.model.createData()
        self.kp, self.kd = kp, kd

    def torque(self, q_ref: np.ndarray, st) -> np.ndarray:
        tau = pin.rnea(self.model, self.data, st.q, st.dq, np.zeros(7))
        tau = tau + self.kp * (q_ref - st.q) - self.kd * st.dq
        return np.clip(tau, -self.be.tau_max, self.be.tau_max)

    def run(self, q_ref: np.ndarray, steps: int, before_step=None):
        st = self.be.read()
        for k in range(steps):
            st = self.be.read()
            if before_step is not None:
                before_step(k, st)
            self.be.step(self.torque(q_ref, st))
        return self.be.read()


@pytest.fixture
def pybullet_backend():
    from fp_adapter_sims.pybullet_backend import PyBulletBackend

    be = PyBulletBackend(BackendConfig())
    yield be
    be.close()


@pytest.fixture
def hold():
    return JointHold
