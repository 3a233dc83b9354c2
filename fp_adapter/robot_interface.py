"""What a robot (real or simulated) offers the 1 kHz control loop, and the simulated one.

A real arm is a plug-in (hook ``fp_register_robots``) implementing :class:`RobotInterface`: the
loop reads the measured TCP state, sends one atomic
:class:`~fp_adapter.hybrid_controller.MotionForceCommand` (the Flexiv RDK non-real-time Cartesian
motion-force mode: pose, reference wrench, force frame, force axes, impedance, max contact wrench,
speed cap together), and waits for the next control period. :class:`SimRobot` implements it on a
:class:`sims.env.TaskEnv`, where the command goes to the project's hybrid controller and
``wait()`` advances the simulation by one 1 kHz tick.

Conventions: times in s (episode clock); poses ``[x, y, z, qw, qx, qy, qz]`` (m, world); twists
``[v, w]`` (m/s, rad/s, world axes, TCP point); wrench ``[f, m]`` (N, N*m) applied by the robot on
the environment, about the TCP, world axes, gravity-compensated.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fp_adapter.hybrid_controller import MotionForceCommand
from fp_adapter.spatial import matrix_to_quat

__all__ = ["RobotReading", "RobotInterface", "SimRobot"]


@dataclass(frozen=True)
class RobotReading:
    """One measurement: time ``t`` (s), ``tcp_pose`` (7,), ``tcp_twist`` (6,), ``wrench`` (6,)
    and ``gripper`` (m of finger width; 0 for a rigid tool)."""

    t: float
    tcp_pose: np.ndarray
    tcp_twist: np.ndarray
    wrench: np.ndarray
    gripper: float = 0.0


@runtime_checkable
class RobotInterface(Protocol):
    """A robot for the control loop. ``dt``: control period (s, 0.001 at 1 kHz)."""

    dt: float

    def read(self) -> RobotReading:
        """The latest measured state."""
        ...

    def send(self, cmd: MotionForceCommand) -> None:
        """Execute ``cmd`` atomically from now on; raise
        :class:`~fp_adapter.hybrid_controller.CommandRejected` (the previous command keeps
        running) or :class:`~fp_adapter.hybrid_controller.ControllerFault` (latched)."""
        ...

    def observation(self) -> dict:
        """The sensor observation dict of the tasks (``t``, ``tcp_pose``, ``tcp_twist``,
        ``wrench``, ``gripper``, ``images``: camera -> ``{"rgb", "depth", "t", "K", "pose"}``)."""
        ...

    def wait(self) -> None:
        """Return at the next control period (a simulator advances one tick)."""
        ...

    def close(self) -> None:
        """Release the robot (stop streaming, disconnect)."""
        ...


class SimRobot:
    """:class:`RobotInterface` over a :class:`sims.env.TaskEnv` that has been ``reset()``.

    Besides the interface it evaluates the task's stage flags at the environment's control rate
    (50 Hz), tracks the largest contact force (N, norm of the F/T force), and keeps the task's
    privileged state of the last ``privileged_s`` seconds for :meth:`privileged_at`.
    """

    def __init__(self, env: Any, privileged_s: float = 2.0) -> None:
        if env.be is None:
            raise ValueError("SimRobot needs an environment that has been reset()")
        self.env = env
        self.dt = float(env.be.dt)
        self._per_step = max(1, int(round(1.0 / (env.control_hz * self.dt))))
        self._k = 0
        self.max_force_n = 0.0
        n = max(2, int(math.ceil(privileged_s * env.control_hz)) + 1)
        self._priv: collections.deque = collections.deque(maxlen=n)
        self._sample_privileged()

    def read(self) -> RobotReading:
        """``t`` is the simulation time of the next tick; the pose, twist and wrench are those
        the controller read at the start of the last tick (1 ms earlier, as a 1 kHz robot
        reports its latest sample), or at the reset."""
        env = self.env
        m, st = env.model, env.state
        return RobotReading(float(env.be.t), np.concatenate([m.p, matrix_to_quat(m.R)]),
                            m.J @ st.dq, st.wrench.copy(), 0.0)

    def send(self, cmd: MotionForceCommand) -> None:
        self.env.ctl.set_command(cmd)

    def observation(self) -> dict:
        return self.env._obs()

    def wait(self) -> None:
        env = self.env
        env._tick()
        fx, fy, fz = env.state.wrench[:3].tolist()  # Python floats: the same arithmetic
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n > self.max_force_n:
            self.max_force_n = n
        self._k += 1
        if self._k % self._per_step == 0:
            env.task.update_stages(env.be, env.be.t)
            self._sample_privileged()

    def close(self) -> None:
        self.env.close()

    # -- simulation only ---------------------------------------------------------------------------
    def _sample_privileged(self) -> None:
        env = self.env
        self._priv.append((float(env.be.t), {**env.task.privileged(env.be), "params": env.params}))

    def privileged_at(self, t: float) -> dict:
        """The task's privileged state (``Task.privileged``: object poses, ...; plus ``params``,
        the episode's layout parameters) as it was at time ``t`` (s): the latest sample (taken at
        the control rate) not after ``t``, or the oldest one kept."""
        best = self._priv[0][1]
        for ts, value in self._priv:
            if ts > t + 1e-9:
                break
            best = value
        return best

    @property
    def fault(self) -> Any:
        """The controller's latched fault (``FaultInfo``) or None."""
        return self.env.ctl.fault
