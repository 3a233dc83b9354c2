"""Scripted experts that stand in for force-feedback teleoperation.

Each expert is a state machine with privileged state (object poses from the simulator) that streams
atomic motion-force commands at the control rate, as a skilled operator with force feedback would:
force control where a person pushes, motion elsewhere. Operator-like variability comes from the
episode's generator: speed, force level within the task's band, pauses and small pose offsets, so
no two demonstrations are identical.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import frame_with_z, matrix_to_quat

__all__ = ["Expert", "MinJerk", "motion", "force_z", "frame_z"]


class MinJerk:
    """Minimum-jerk segment from ``p0`` to ``p1`` (m) over ``duration`` s starting at ``t0``."""

    def __init__(self, p0: np.ndarray, p1: np.ndarray, t0: float, duration: float) -> None:
        self.p0, self.p1 = np.asarray(p0, float), np.asarray(p1, float)
        self.t0, self.T = t0, max(duration, 1e-3)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and velocity (m/s) at time ``t``."""
        s = min(max((t - self.t0) / self.T, 0.0), 1.0)
        pos = 10 * s**3 - 15 * s**4 + 6 * s**5
        vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / self.T
        d = self.p1 - self.p0
        return self.p0 + pos * d, vel * d

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.T


def motion(p: np.ndarray, R: np.ndarray, v: np.ndarray | None = None, **kw) -> MotionForceCommand:
    """Pure motion command to pose ``(p, R)`` with optional linear feed-forward ``v`` (m/s)."""
    twist = np.zeros(6) if v is None else np.concatenate([v, np.zeros(3)])
    return MotionForceCommand(pose=np.concatenate([p, matrix_to_quat(R)]), twist=twist, **kw)


def force_z(p: np.ndarray, R: np.ndarray, R_force: np.ndarray, f: float,
            v: np.ndarray | None = None, speed: float = 0.05, **kw) -> MotionForceCommand:
    """Hybrid command: force ``f`` (N) along the z axis of ``R_force``, motion elsewhere."""
    twist = np.zeros(6) if v is None else np.concatenate([v, np.zeros(3)])
    return MotionForceCommand(pose=np.concatenate([p, matrix_to_quat(R)]), twist=twist,
                              wrench=[0, 0, f, 0, 0, 0], force_frame=matrix_to_quat(R_force),
                              force_axes=(False, False, True, False, False, False),
                              max_force_axis_speed=(speed, 0.5), **kw)


class Expert(ABC):
    """Streams one command per control step: ``reset(env)`` once, then ``act(obs, info)``."""

    def reset(self, env, rng: np.random.Generator) -> None:
        self.env = env
        self.rng = rng
        self.state = "start"
        self.t_state = 0.0
        self.speed = float(rng.uniform(0.8, 1.25))  # operator tempo
        self.segment: MinJerk | None = None
        #: Episode time (s) from which this episode is an imitation target: an expert that errs
        #: on purpose (a recovery demonstration) sets it where the recovery starts; the
        #: collector records it as the episode meta's ``imitation_from_s``.
        self.imitation_from_s = 0.0

    def goto(self, state: str, t: float) -> None:
        self.state = state
        self.t_state = t
        self.segment = None

    def move(self, t: float, p_from: np.ndarray, p_to: np.ndarray, v_nominal: float = 0.15):
        """Follow a minimum-jerk segment (created on first call in a state); returns
        ``(p, v, done)``."""
        if self.segment is None:
            dist = float(np.linalg.norm(p_to - p_from))
            self.segment = MinJerk(p_from, p_to, t, 0.3 + 1.875 * dist / (v_nominal * self.speed))
        p, v = self.segment.at(t)
        return p, v, self.segment.done(t)

    @abstractmethod
    def act(self, obs: dict, info: dict) -> MotionForceCommand:
        """The command for the next control period."""


def frame_z(z: np.ndarray, x_hint: np.ndarray | None = None) -> np.ndarray:
    """Rotation with z along ``z`` and x toward ``x_hint`` (default world z)."""
    return frame_with_z(z, (0.0, 0.0, 1.0) if x_hint is None else x_hint)
