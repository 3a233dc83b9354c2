"""What a robot (real or simulated) offers the 1 kHz control loop, and the simulated one.

A real arm is a plug-in (hook ``fp_register_robots``) implementing :class:`RobotInterface`: the
loop reads the measured TCP state, sends one atomic
:class:`~fp_adapter.runtime.controller_types.MotionForceCommand` (the Flexiv RDK non-real-time
Cartesian motion-force mode: pose, reference wrench, force frame, force axes, impedance, max contact
wrench, speed cap together), and waits for the next control period. :class:`SimRobot` implements it on a
simulated task environment (``fp_adapter_sims.env.TaskEnv``, duck-typed: this module never imports a
simulator), where the command goes to the project's hybrid controller and ``wait()`` advances the
simulation by one 1 kHz tick.

Optional capabilities, which a real robot need not have:

* ``fault``: the latched controller fault (an object with ``t`` in s and ``reason``) or None. A
  robot without it reports a latched fault by raising ``ControllerFault`` from ``send()``.
* ``evaluator``: a :class:`TrialEvaluator`, the simulation-only side channel that starts an
  episode from a layout seed and scores it (stage flags, task metrics, privileged state). A trial
  on a robot without one runs for ``RolloutConfig.max_duration_s`` and is not scored.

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

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import matrix_to_quat

__all__ = ["RobotReading", "RobotInterface", "TrialEvaluator", "SimRobot", "evaluator_of",
           "latched_fault"]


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
        :class:`~fp_adapter.runtime.controller_types.CommandRejected` (the previous command keeps
        running) or :class:`~fp_adapter.runtime.controller_types.ControllerFault` (latched)."""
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


@runtime_checkable
class TrialEvaluator(Protocol):
    """The simulation-only side channel of a trial (``robot.evaluator``): what the trial loop
    needs besides the robot to start a seeded episode and to score it. A real robot has none.

    ``task_name``; ``stage_names`` (the task's stages in order); ``duration_s`` (s, the task's
    time limit); ``contact_limits`` (the task's
    :class:`~fp_adapter.runtime.contact_limits.ContactLimits`); ``controller_limits`` (the robot
    controller's :class:`~fp_adapter.runtime.controller_types.ControllerLimits`).
    """

    task_name: str
    stage_names: tuple[str, ...]
    duration_s: float
    contact_limits: Any
    controller_limits: Any

    def start(self, seed: int) -> None:
        """Start a new episode with layout ``seed``; the robot's clock restarts at 0 s."""
        ...

    def scores(self) -> dict[str, float]:
        """Accumulated stage-wise scores so far (0, 0.5 or 1 per stage)."""
        ...

    def success(self) -> bool:
        """Every stage complete."""
        ...

    def metrics(self) -> dict[str, float]:
        """The task's own figures of the episode so far (e.g. ``pushed_distance_cm``)."""
        ...

    def extras(self) -> dict:
        """Result entries of the episode's set-up (e.g. ``disturbance_window``); may be empty."""
        ...

    def privileged_at(self, t: float) -> dict:
        """The task's privileged state as it was at time ``t`` (s)."""
        ...


_EVALUATOR_MEMBERS = ("task_name", "stage_names", "duration_s", "contact_limits",
                      "controller_limits", "start", "scores", "success", "metrics", "extras",
                      "privileged_at")


def evaluator_of(robot: Any) -> TrialEvaluator | None:
    """``robot.evaluator`` when the robot offers that side channel, else None; an ``evaluator``
    attribute that is not a :class:`TrialEvaluator` is an error naming what is missing."""
    ev = getattr(robot, "evaluator", None)
    if ev is None:
        return None
    # by name on the class (a property such as controller_limits may need a started episode)
    missing = [n for n in _EVALUATOR_MEMBERS
               if not hasattr(type(ev), n) and n not in getattr(ev, "__dict__", {})]
    if missing:
        raise TypeError(f"{type(robot).__name__}.evaluator ({type(ev).__name__}) is not a "
                        f"TrialEvaluator: it lacks {', '.join(missing)}")
    return ev


def latched_fault(robot: Any) -> Any:
    """The robot's latched fault (``robot.fault``: an object with ``t`` and ``reason``) or None,
    also for a robot that does not report one that way."""
    return getattr(robot, "fault", None)


class SimRobot:
    """:class:`RobotInterface` over a simulated task environment (``fp_adapter_sims.env.TaskEnv``), with
    itself as its :class:`TrialEvaluator` (:attr:`evaluator`).

    The environment is used through its public interface: ``reset(seed=)``, ``tick()``,
    ``observation()``, ``t``, ``ctl`` (the hybrid controller), ``task`` and ``be`` (the backend,
    handed to the task's stage and privileged-state functions). Besides the interface it evaluates
    the task's stage flags at the environment's control rate (50 Hz) and keeps the task's
    privileged state of the last
    ``privileged_s`` seconds for :meth:`privileged_at`. An environment that has not been reset
    gets its first episode from :meth:`start`.
    """

    def __init__(self, env: Any, privileged_s: float = 2.0) -> None:
        self.env = env
        self._privileged_s = float(privileged_s)
        self._started = False
        if env.be is not None:
            self._begin()

    def _begin(self) -> None:
        env = self.env
        self.dt = float(env.be.dt)
        self._per_step = max(1, int(round(1.0 / (env.control_hz * self.dt))))
        self._k = 0
        n = max(2, int(math.ceil(self._privileged_s * env.control_hz)) + 1)
        self._priv: collections.deque = collections.deque(maxlen=n)
        self._started = True
        self._sample_privileged()

    def _check_started(self) -> None:
        if not self._started:
            raise RuntimeError("SimRobot: no episode yet; call start(seed) first")

    def read(self) -> RobotReading:
        """``t`` is the simulation time of the next tick; the pose, twist and wrench are those
        the controller read at the start of the last tick (1 ms earlier, as a 1 kHz robot
        reports its latest sample), or at the reset."""
        self._check_started()
        env = self.env
        m, st = env.model, env.state
        return RobotReading(env.t, np.concatenate([m.p, matrix_to_quat(m.R)]),
                            m.J @ st.dq, st.wrench.copy(), 0.0)

    def send(self, cmd: MotionForceCommand) -> None:
        self._check_started()
        self.env.ctl.set_command(cmd)

    def observation(self) -> dict:
        self._check_started()
        return self.env.observation()

    def wait(self) -> None:
        self._check_started()
        env = self.env
        env.tick()
        self._k += 1
        if self._k % self._per_step == 0:
            env.task.update_stages(env.be, env.be.t)
            self._sample_privileged()

    def close(self) -> None:
        self.env.close()
        self._started = False

    @property
    def fault(self) -> Any:
        """The controller's latched fault (``FaultInfo``) or None."""
        return self.env.ctl.fault if self._started else None

    # -- the evaluator side channel (simulation only) ------------------------------------------------
    @property
    def evaluator(self) -> SimRobot:
        """This robot: a simulator scores its own episodes."""
        return self

    def start(self, seed: int) -> None:
        """Reset the environment with layout ``seed`` and restart the robot's bookkeeping."""
        self.env.reset(seed=seed)
        self._begin()

    @property
    def task_name(self) -> str:
        return self.env.task.name

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(self.env.task.stages)

    @property
    def duration_s(self) -> float:
        return float(self.env.task.duration_s)

    @property
    def contact_limits(self) -> Any:
        return getattr(self.env.task, "contact_limits", None)

    @property
    def controller_limits(self) -> Any:
        self._check_started()
        return self.env.ctl.s.limits

    def scores(self) -> dict[str, float]:
        return self.env.task.tracker.scores()

    def success(self) -> bool:
        return bool(self.env.task.tracker.success())

    def metrics(self) -> dict[str, float]:
        return self.env.task.metrics(self.env.be)

    def extras(self) -> dict:
        """``disturbance_window`` ([t_on, t_off] s, or None before its trigger fired) when the
        environment pushes the arm; else nothing."""
        env = self.env
        if getattr(env, "disturbance", None) is None:
            return {}
        window = getattr(env, "disturbance_window", None)
        return {"disturbance_window": None if window is None
                else [round(float(x), 3) for x in window]}

    def _sample_privileged(self) -> None:
        env = self.env
        self._priv.append((env.t, {**env.task.privileged(env.be), "params": env.params}))

    def privileged_at(self, t: float) -> dict:
        """The task's privileged state (``Task.privileged``: object poses, ...; plus ``params``,
        the episode's layout parameters) as it was at time ``t`` (s): the latest sample (taken at
        the control rate) not after ``t``, or the oldest one kept."""
        self._check_started()
        best = self._priv[0][1]
        for ts, value in self._priv:
            if ts > t + 1e-9:
                break
            best = value
        return best
