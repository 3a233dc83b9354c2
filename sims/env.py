"""Gymnasium-style environment around a task, a backend and the 1 kHz hybrid controller.

``env.reset(seed=...)`` builds a new randomised layout and returns ``(obs, info)``;
``env.step(cmd)`` executes one control period (``1 / control_hz`` s, 20 ms by default) of the
atomic :class:`~fp_adapter.runtime.controller_types.MotionForceCommand` ``cmd`` and returns
``(obs, reward, terminated, truncated, info)``. Between two 50 Hz commands the pose target advances
with the command's feed-forward twist (a first-order hold), as a motion-force controller
interpolates its streamed targets.

Observation (all times are seconds from reset, every stream with its own timestamp):
``t``; ``tcp_pose`` ``[x, y, z, qw, qx, qy, qz]`` (world, from the arm's model and joint readings,
as a robot reports it); ``tcp_twist`` ``[v, w]`` (world axes, TCP point); ``wrench`` (robot on
environment, about the TCP, world axes, gravity-compensated F/T); ``q``; ``gripper`` (0: a rigid
tool); ``images``: camera name -> ``{"rgb", "depth", "t", "K", "pose"}`` of the latest frame (15 Hz);
``meta``: frames and conventions, the renderer that produced the images; ``wrench_history``:
the last :data:`WRENCH_HISTORY_S` s of the 1 kHz F/T stream, ``{"t": (N,) s, "wrench": (N, 6)}``
(same convention as ``wrench``, oldest first, the latest sample last), for policies that take a
window of the wrench (the force-aware baselines, ``fp_adapter.learning.force_global_policy``).
``info``: ``stages`` (accumulated stage-wise scores), ``success``, ``phase``, ``fault``,
``privileged`` (object poses; for experts and metrics only), ``gt_frame``.

A recorder (``fp_adapter.data.writer.EpisodeWriter``) gets every 1 kHz state, every image, the
ground-truth frame at the control rate, stage events (``"push"``, ``"flip_partial"``, ...),
task-phase changes as events named ``"phase:<name>"`` (the phases of the task's
``power_source_prior``) and the command stream: ``add_command(t, cmd, pose, target_hold)`` on the
first tick that executes a command the controller had not executed before (a new command, a
fault's hold), with the controller's pose target at that tick; after a rejected command, whose
predecessor keeps running, the same command again with its advanced target, so that "pose + twist
x (t - t_row)" is the target at every later tick until the next row. ``target_hold`` is True when
:meth:`TaskEnv.step` advances the target along the twist (False for ticks driven one by one, as
``fp_adapter.runtime.robot_interface.SimRobot`` does).

Scripted external push (:class:`fp_adapter.runtime.disturbance.Disturbance`, a contact-robustness
experiment): give ``TaskEnv(..., disturbance=d)`` or call ``env.set_disturbance(d)`` (either takes
effect at the next :meth:`TaskEnv.reset`; ``None`` switches it off). In each episode the force is
applied to the named arm link on every 1 kHz tick of the window ``[t_on, t_off)``, which starts
``delay_s`` after the trigger fires and lasts ``duration_s``; ``env.disturbance_window`` holds
``(t_on, t_off)`` (s from reset) once the trigger has fired, ``None`` before (or if it never
fires). The recorder gets the events ``"disturbance:on"`` and ``"disturbance:off"``. The push acts
on the robot's own link, not on the tool, so the F/T sensor sees only its dynamic effect. The
window also applies when ``fp_adapter.runtime.robot_interface.SimRobot`` drives the env tick by
tick.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from fp_adapter.runtime.controller_types import CommandRejected, ControllerFault, MotionForceCommand
from fp_adapter.runtime.disturbance import CONTACT_TRIGGER_N, Disturbance
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter.spatial import matrix_to_quat
from fp_adapter_sims.base import ROBOT_LINKS, Backend, CameraSpec
from fp_adapter_sims.robot import HOME_Q
from fp_adapter_sims.scenes import make_backend
from fp_adapter_sims.tasks.base import GTFrame, Task

__all__ = ["TaskEnv", "Recorder", "Disturbance", "default_cameras", "CONTACT_TRIGGER_N",
           "WRENCH_HISTORY_S"]

WRENCH_CONVENTION = "robot_on_environment; moment about tcp; world axes; gravity-compensated"
WRENCH_HISTORY_S = 2.0  # s of the 1 kHz wrench stream kept for the observation's wrench_history


class Recorder(Protocol):
    """What the environment feeds a demonstration writer (see ``fp_adapter.data.writer``)."""

    def add_state(self, t: float, tcp_pose: np.ndarray, tcp_twist: np.ndarray, wrench: np.ndarray,
                  q: np.ndarray, dq: np.ndarray, gripper: float) -> None: ...

    def add_image(self, camera: str, t: float, rgb: np.ndarray, depth, K: np.ndarray,
                  pose: np.ndarray, renderer: str) -> None: ...

    def add_gt_frame(self, t: float, origin: np.ndarray, R: np.ndarray, kind: str) -> None: ...

    def add_stage(self, t: float, name: str) -> None: ...

    def add_command(self, t: float, cmd: MotionForceCommand, pose: np.ndarray,
                    target_hold: bool) -> None: ...


def default_cameras(width: int = 128, height: int = 128, depth: bool = False) -> tuple:
    """A global camera looking at the table from the front-right and a wrist camera."""
    # OpenCV axes: z forward. Look from the front right down at the middle of the table.
    eye, target = np.array([1.05, -0.42, 0.48]), np.array([0.62, 0.0, 0.06])
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return (CameraSpec("global", width, height, fov_deg=50.0, mount="world",
                       pose=tuple(np.concatenate([eye, matrix_to_quat(R)])), depth=depth),
            CameraSpec("wrist", width, height, fov_deg=70.0, mount="wrist", depth=depth))


class TaskEnv:
    """One task on one backend. ``recorder`` (optional) receives every 1 kHz state sample,
    every image, the ground-truth frame at the control rate, and stage events."""

    def __init__(self, task: Task, backend: str = "pybullet", control_hz: float = 50.0,
                 image_hz: float = 15.0, cameras: tuple[CameraSpec, ...] | None = None,
                 ft_noise: tuple[float, float] = (0.05, 0.002), render: bool = True,
                 backend_factory=None, disturbance: Disturbance | None = None) -> None:
        """``backend_factory(**BackendConfig fields) -> Backend`` overrides the built-in
        ``fp_adapter_sims.scenes.make_backend(backend, ...)`` (a backend plug-in); ``disturbance``: a
        scripted push in every episode (see :meth:`set_disturbance`)."""
        self.task = task
        self.backend_name = backend
        self.backend_factory = backend_factory
        self.control_hz = control_hz
        self.image_hz = image_hz
        self.cameras = default_cameras() if cameras is None else cameras
        self.ft_noise = ft_noise
        self.render_images = render
        self.be: Backend | None = None
        self.recorder: Recorder | None = None
        self.rng = np.random.default_rng()
        self.disturbance: Disturbance | None = None
        self.disturbance_window: tuple[float, float] | None = None
        self.set_disturbance(disturbance)

    def set_disturbance(self, disturbance: Disturbance | None) -> None:
        """Push the arm with ``disturbance`` in every episode from the next :meth:`reset` on
        (``None``: no push). A ``"phase:<name>"`` trigger must name one of the task's phases."""
        if disturbance is not None and not isinstance(disturbance, Disturbance):
            raise TypeError(f"disturbance must be a Disturbance or None, got {type(disturbance)}")
        if disturbance is not None and disturbance.link not in ROBOT_LINKS:
            raise ValueError(f"Disturbance: unknown link {disturbance.link!r}; links are "
                             f"{list(ROBOT_LINKS)}")
        phase = None if disturbance is None else disturbance.phase
        if phase is not None and phase not in self.task.power_source_prior:
            raise ValueError(f"Disturbance: task {self.task.name!r} has no phase {phase!r}; phases "
                             f"are {sorted(self.task.power_source_prior)}")
        self.disturbance = disturbance

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, params: dict | None = None,
              recorder: Recorder | None = None) -> tuple[dict, dict]:
        """New layout from ``seed`` (or the given ``params``), arm at the task's start pose."""
        if self.be is not None:
            self.be.close()
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.params = self.task.draw(self.rng) if params is None else dict(params)
        config = {"tool": self.task.tool, "ft_noise": self.ft_noise,
                  "seed": 0 if seed is None else seed, "cameras": self.cameras}
        self.be = be = (make_backend(self.backend_name, **config) if self.backend_factory is None
                        else self.backend_factory(**config))
        self.task.build(be, self.params)
        self.task.reset_tracker()
        self.model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
        self.ctl = HybridForcePositionController(self.model)
        p0, R0 = self.task.start_pose()
        self.q0 = self.model.ik(p0, R0, HOME_Q)
        self.state = be.reset(self.q0)
        self.model.update(self.state.q, self.state.dq)
        # ring buffer of (t, wrench) rows, one per tick; _n_hist rows written so far
        self._hist = np.zeros((int(round(WRENCH_HISTORY_S / be.dt)) + 1, 7))
        self._n_hist = 0
        self._push_history(self.state.t, self.state.wrench)
        self.recorder = recorder
        self.faults: list[str] = []
        self._next_image_t = 0.0
        self._images: dict = {}
        self.max_wrench = np.zeros(6)
        self._stage_seen: dict[str, float] = {}
        self._phase = None
        self._ticks = 0
        self._cmd_recorded: MotionForceCommand | None = None  # last command given to recorder
        self._stepping = False  # inside step(): the target advances along the twist
        self._push = self.disturbance  # this episode's push; None once its window has ended
        self._push_on = False
        self.disturbance_window = None
        self._render_if_due()
        self.task.update_stages(be, be.t)
        self._record_gt()
        self._emit_stage_events()
        return self._obs(), self._info()

    def step(self, cmd: MotionForceCommand) -> tuple[dict, float, bool, bool, dict]:
        """Execute ``cmd`` for one control period; a rejected command is counted in
        ``info["faults"]`` and the previous one keeps running."""
        be, ctl = self.be, self.ctl
        try:
            ctl.set_command(cmd)
        except (CommandRejected, ControllerFault) as exc:
            self.faults.append(f"t={be.t:.3f}s {type(exc).__name__}: {exc}")
            if ctl.cmd is not None and ctl.cmd.twist.any():
                self._cmd_recorded = None  # no advance on this step's first tick: re-record
        n = max(1, int(round(1.0 / (self.control_hz * be.dt))))
        self._stepping = True
        try:
            for k in range(n):
                if k > 0:
                    ctl.advance_target(be.dt)
                self._tick()
        finally:
            self._stepping = False
        self.task.update_stages(be, be.t)
        self._record_gt()
        self._emit_stage_events()
        info = self._info()
        terminated = self.task.tracker.success()
        truncated = be.t >= self.task.duration_s
        return self._obs(), float(sum(info["stages"].values())), terminated, truncated, info

    def close(self) -> None:
        """Release the backend."""
        if self.be is not None:
            self.be.close()
            self.be = None

    # -- driven tick by tick (a robot driver: fp_adapter.runtime.robot_interface.SimRobot)
    # ---------------
    @property
    def t(self) -> float:
        """Simulation time (s from reset) of the next tick."""
        return float(self.be.t)

    def tick(self) -> None:
        """Run one 1 kHz tick of the controller's current command (its target is not advanced
        along the twist, as a robot executes a streamed command)."""
        self._tick()

    def observation(self) -> dict:
        """The observation dict of the latest tick (see the module docstring)."""
        return self._obs()

    # -- internals ------------------------------------------------------------------------------
    def _tick(self) -> None:
        be, ctl, model = self.be, self.ctl, self.model
        st = be.read()
        self.task.on_tick(be, st.t)
        tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
        if self._push is not None:
            self._disturb(st.t, st.wrench)
        self._ticks += 1
        self.state = st
        self._push_history(st.t, st.wrench)
        np.maximum(self.max_wrench, np.abs(st.wrench), out=self.max_wrench)
        if self.recorder is not None:
            pose = np.concatenate([model.p, matrix_to_quat(model.R)])
            self.recorder.add_state(st.t, pose, model.J @ st.dq, st.wrench, st.q, st.dq, 0.0)
            if ctl.cmd is not self._cmd_recorded:  # what compute() executed on this tick
                self._cmd_recorded = ctl.cmd
                self.recorder.add_command(st.t, ctl.cmd, ctl.pose_target, self._stepping)
        if ctl.fault is not None and (not self.faults or "fault" not in self.faults[-1]):
            self.faults.append(f"t={st.t:.3f}s controller fault: {ctl.fault.reason}")
        be.step(tau)
        self._render_if_due()

    def _disturb(self, t: float, wrench: np.ndarray) -> None:
        """Fire the trigger, then apply the push on the ticks of its window (time ``t``, s, of the
        tick about to be stepped; ``wrench`` its F/T reading)."""
        d, be = self._push, self.be
        if self.disturbance_window is None:
            if d.trigger == "time":
                fired, t0 = True, 0.0
            elif d.trigger == "contact":
                fired, t0 = float(np.linalg.norm(wrench[:3])) > CONTACT_TRIGGER_N, t
            else:  # a phase, checked at the control rate (as env.step reports it)
                per = max(1, int(round(1.0 / (self.control_hz * be.dt))))
                fired, t0 = self._ticks % per == 0 and self.task.phase(be) == d.phase, t
            if not fired:
                return
            self.disturbance_window = (t0 + d.delay_s, t0 + d.delay_s + d.duration_s)
        t_on, t_off = self.disturbance_window
        eps = 0.5 * be.dt  # tick times accumulate float error: compare to half a tick
        if t + eps < t_on:
            return
        if t + eps >= t_off:
            if self._push_on and self.recorder is not None:
                self.recorder.add_stage(t, "disturbance:off")
            self._push, self._push_on = None, False
            return
        if not self._push_on:
            self._push_on = True
            if self.recorder is not None:
                self.recorder.add_stage(t, "disturbance:on")
        be.apply_link_force(d.link, np.asarray(d.force))

    def _render_if_due(self) -> None:
        be = self.be
        if not self.render_images or be.t + 1e-9 < self._next_image_t:
            return
        for cam in self.cameras:
            fr = be.render(cam.name)
            self._images[cam.name] = fr
            if self.recorder is not None:
                self.recorder.add_image(cam.name, fr.t, fr.rgb, fr.depth, fr.K, fr.pose,
                                        fr.renderer)
        self._next_image_t += 1.0 / self.image_hz

    def _record_gt(self) -> None:
        if self.recorder is None:
            return
        gt: GTFrame = self.task.gt_frame(self.be)
        self.recorder.add_gt_frame(self.be.t, gt.origin, gt.R, gt.kind)

    def _emit_stage_events(self) -> None:
        phase = self.task.phase(self.be)
        if phase != self._phase:
            self._phase = phase
            if self.recorder is not None:  # phases travel as events "phase:<name>"
                self.recorder.add_stage(self.be.t, f"phase:{phase}")
        now = self.task.tracker.scores()
        seen = self._stage_seen
        if self.recorder is not None:
            for name, score in now.items():
                if score > seen.get(name, 0.0):
                    label = name if score >= 1.0 else f"{name}_partial"
                    self.recorder.add_stage(self.task.tracker.times.get(name, self.be.t), label)
        self._stage_seen = now

    def latest_image(self, camera: str):
        """The latest rendered frame of ``camera`` (a ``CameraImage``), or None before its first
        render or for a camera this env does not render."""
        return self._images.get(camera)

    def _push_history(self, t: float, wrench: np.ndarray) -> None:
        cap = self._hist.shape[0]
        if self._n_hist and self._hist[(self._n_hist - 1) % cap, 0] == t:
            self._n_hist -= 1  # the reset's reading and the first tick's are one sample
        row = self._hist[self._n_hist % cap]
        row[0] = t
        row[1:] = wrench
        self._n_hist += 1

    def wrench_history(self) -> dict:
        """The kept 1 kHz F/T samples, oldest first: ``{"t": (N,) s, "wrench": (N, 6)}``."""
        n, cap = self._n_hist, self._hist.shape[0]
        rows = self._hist[:n] if n <= cap else np.roll(self._hist, -(n % cap), axis=0)
        return {"t": rows[:, 0].copy(), "wrench": rows[:, 1:].copy()}

    def _obs(self) -> dict:
        st, m = self.state, self.model
        m_p, m_R = m.p.copy(), m.R.copy()
        images = {name: {"rgb": f.rgb, "depth": f.depth, "t": f.t, "K": f.K, "pose": f.pose}
                  for name, f in self._images.items()}
        renderer = next(iter(self._images.values())).renderer if self._images else None
        return {
            "t": st.t,
            "tcp_pose": np.concatenate([m_p, matrix_to_quat(m_R)]),
            "tcp_twist": m.J @ st.dq,
            "wrench": st.wrench.copy(),
            "wrench_history": self.wrench_history(),
            "q": st.q.copy(),
            "gripper": 0.0,
            "images": images,
            "meta": {"wrench": WRENCH_CONVENTION, "quaternion": "wxyz", "renderer": renderer,
                     "backend": self.backend_name, "task": self.task.name},
        }

    def _info(self) -> dict:
        be = self.be
        return {
            "stages": self.task.tracker.scores(),
            "success": self.task.tracker.success(),
            "phase": self.task.phase(be),
            "fault": self.ctl.fault is not None,
            "faults": list(self.faults),
            "privileged": self.task.privileged(be),
            "gt_frame": self.task.gt_frame(be),
        }

