"""A seeded replay for comparing chunk-execution modes: a chunked policy with injected latency and
chunk-to-chunk inconsistency, executed through the scheduler and the 1 kHz hybrid controller in
PyBullet (or on an ideal kinematic robot, for fast tests).

**The task.** A free-space TCP movement of :class:`ReferencePath`: 15 cm forward on a minimum-jerk
profile in ``move_s`` seconds, a lateral sine of 4 cm amplitude, a 2 cm rise and fall, and a 30 deg
turn about the vertical, tool pointing down.

**The policy** (:class:`InconsistentChunkPolicy`) behaves like a learned visuomotor policy at
10 Hz with 1 s chunks: it reads the task progress off the *measured* TCP position (projection on
the path, as a policy sees where the arm is) and predicts the path ahead from there. Each chunk
gets its own progress error (normal, ``jitter_s``; a negative one is the "retreating" chunk of the
paper's supplementary) and its own constant position offset (normal, ``offset_m`` per axis). Its
latency is drawn uniformly from ``latency_s`` per call (seeded); the simulated clock releases the
chunk that much later. Everything is deterministic for a given seed.

Figures (:func:`run_replay`): SPARC of the measured TCP speed profile (1 kHz); RMS motion jerk of
the measured TCP position and RMS ``dF/dt`` of the F/T force, both after block-averaging to 100 Hz;
the largest step between consecutive 1 kHz position targets; the p99 of the scheduler's own
per-tick cost (CPU time of the control thread, so that other processes preempting it on a shared
machine do not count; the wall-clock p99 is reported beside it); the RMS distance to the reference
path; the total backward motion along the path ("retreat"); and the final distance to the path's
end.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from fp_adapter.evaluation.metrics import block_average, force_jerk, motion_jerk, rms, sparc
from fp_adapter.runtime.action_chunk import ActionChunk
from fp_adapter.runtime.policies import Observation
from fp_adapter.runtime.runners import SimulatedRunner
from fp_adapter.runtime.scheduler import Scheduler, SchedulerConfig
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

__all__ = ["ReferencePath", "InconsistentChunkPolicy", "run_replay", "REPLAY_MODES",
           "split_mode"]

DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, tool x along world x

#: Modes of the comparison: each merge strategy with the execution layer it is normally used with;
#: "<merge>+<interpolation>" names the ablations that swap the layer.
REPLAY_MODES = ("sequential", "latest", "temporal_ensemble", "weighted_average", "dtw")
_DEFAULT_INTERP = {"sequential": "linear", "latest": "linear", "temporal_ensemble": "linear",
                   "weighted_average": "linear", "dtw": "ruckig"}


def split_mode(mode: str) -> tuple[str, str]:
    """``"latest"`` -> ``("latest", "linear")``; ``"latest+ruckig"`` -> ``("latest", "ruckig")``."""
    merge, _, interp = mode.partition("+")
    if merge not in _DEFAULT_INTERP:
        raise ValueError(f"unknown mode {mode!r}: merge part must be one of {REPLAY_MODES}")
    return merge, interp or _DEFAULT_INTERP[merge]


@dataclass(frozen=True)
class ReferencePath:
    """The task path, parametrised by progress ``tau`` in seconds (0..``move_s``)."""

    start: tuple[float, float, float] = (0.45, -0.02, 0.30)
    length: float = 0.15  # m along x
    lateral: float = 0.04  # m, amplitude of the sine in y
    rise: float = 0.02  # m, z bump
    turn: float = math.radians(30.0)  # rad about world z
    move_s: float = 6.0

    def _s(self, tau: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(tau, dtype=float) / self.move_s, 0.0, 1.0)
        return 10 * s**3 - 15 * s**4 + 6 * s**5

    def positions(self, tau: np.ndarray) -> np.ndarray:
        """(N, 3) positions (m) at progress ``tau`` (s), clamped to the path."""
        s = self._s(tau)
        p0 = np.asarray(self.start)
        return np.stack([p0[0] + self.length * s,
                         p0[1] + self.lateral * np.sin(2 * math.pi * s),
                         p0[2] + self.rise * np.sin(math.pi * s)], axis=-1)

    def poses(self, tau: np.ndarray) -> np.ndarray:
        """(N, 7) poses at progress ``tau`` (s)."""
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        out = np.empty((tau.shape[0], 7))
        out[:, :3] = self.positions(tau)
        for i, s in enumerate(self._s(tau)):
            out[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0, 0, 1], self.turn * s) @ DOWN)
        return out

    def progress_of(self, p: np.ndarray, grid: np.ndarray | None = None) -> np.ndarray:
        """Progress (s) of the path points nearest to positions ``p`` (N, 3) (search on ``grid``,
        1 ms steps by default)."""
        if grid is None:
            grid = np.arange(0.0, self.move_s + 1e-9, 1e-3)
        P = self.positions(grid)
        p = np.atleast_2d(p)
        out = np.empty(p.shape[0])
        for i in range(0, p.shape[0], 256):  # chunked to bound memory
            d = np.linalg.norm(p[i:i + 256, None, :] - P[None], axis=2)
            out[i:i + 256] = grid[np.argmin(d, axis=1)]
        return out


class InconsistentChunkPolicy:
    """The replay's global policy (module docstring). ``latency(i)`` gives the i-th call's
    simulated latency (s)."""

    def __init__(self, path: ReferencePath = ReferencePath(), horizon: int = 10,
                 dt_policy: float = 0.1, jitter_s: float = 0.06, offset_m: float = 0.0005,
                 latency_s: tuple[float, float] = (0.05, 0.4), seed: int = 0) -> None:
        self.path = path
        self.horizon = int(horizon)
        self.dt_policy = float(dt_policy)
        self.jitter_s = float(jitter_s)
        self.offset_m = float(offset_m)
        self.latency_s = latency_s
        self.seed = int(seed)
        self._grid = np.arange(0.0, path.move_s + 1e-9, 1e-3)
        self._P = path.positions(self._grid)
        self.reset()

    def reset(self) -> None:
        rng = np.random.default_rng(self.seed)
        n = 10_000  # pre-drawn so that every mode sees the same sequence of errors and latencies
        self._jitter = rng.normal(0.0, self.jitter_s, n)
        self._offset = rng.normal(0.0, self.offset_m, (n, 3))
        self._lat = rng.uniform(*self.latency_s, n)
        self._calls = 0

    def latency(self, i: int) -> float:
        return float(self._lat[i % self._lat.shape[0]])

    def __call__(self, obs: Observation) -> ActionChunk:
        i = self._calls
        self._calls += 1
        d = np.linalg.norm(self._P - obs.tcp_pose[:3], axis=1)
        tau = float(self._grid[int(np.argmin(d))]) + self._jitter[i % self._jitter.shape[0]]
        taus = tau + self.dt_policy * np.arange(self.horizon)
        poses = self.path.poses(taus)
        poses[:, :3] += self._offset[i % self._offset.shape[0]]
        return ActionChunk(t=obs.t + self.dt_policy * np.arange(self.horizon), poses=poses,
                           t_obs=obs.t)


class _KinematicRobot:
    """An ideal robot for fast tests: it is wherever it was commanded, feels no force."""

    def __init__(self, pose: np.ndarray, dt: float) -> None:
        self.pose = np.asarray(pose, float).copy()
        self.twist = np.zeros(6)
        self.wrench = np.zeros(6)
        self.t = 0.0
        self.dt = dt

    def apply(self, cmd) -> None:
        self.pose = np.asarray(cmd.pose, float).copy()
        self.twist = np.asarray(cmd.twist, float).copy()
        self.t += self.dt


def _retreat_mm(path: ReferencePath, t: np.ndarray, p: np.ndarray) -> float:
    """Total backward motion along the path (mm): arc length of the negative progress steps."""
    tb, pb = block_average(t, p, 100.0)
    tau = path.progress_of(pb)
    P = path.positions(tau)
    ds = np.linalg.norm(np.diff(P, axis=0), axis=1) * np.sign(np.diff(tau))
    return float(-1e3 * ds[ds < 0].sum())


def run_replay(mode: str = "dtw", backend: str = "pybullet", seed: int = 0,
               duration_s: float | None = None, policy_kw: dict | None = None,
               config_kw: dict | None = None) -> dict:
    """Run one replay and return its figures (and the 1 kHz log under ``"_log"``).

    ``mode``: a merge strategy of :data:`REPLAY_MODES`, optionally ``"+ruckig"``/``"+linear"``
    for the other execution layer; ``backend``: ``"pybullet"`` (hybrid controller at 1 kHz on
    pinocchio dynamics) or ``"kinematic"`` (ideal tracking, no physics); ``duration_s`` defaults to
    ``1.6 * move_s + 1`` s, enough for the blocking baseline to finish.
    """
    merge, interp = split_mode(mode)
    policy = InconsistentChunkPolicy(seed=seed, **(policy_kw or {}))
    path = policy.path
    duration = duration_s if duration_s is not None else 1.6 * path.move_s + 1.0
    ckw = {"mode": merge, "interpolation": interp, "dtw_time": 1e-3}
    ckw.update(config_kw or {})
    cfg = SchedulerConfig(**ckw)
    sched = Scheduler(policy, config=cfg)
    runner = SimulatedRunner(sched, global_latency=policy.latency)
    runner.reset()
    start = path.poses(np.array([0.0]))[0]
    dt = cfg.dt_control
    n_ticks = int(round(duration / dt))
    log = np.empty((n_ticks, 15))  # t, p_meas(3), v_meas(3), f_meas(3), p_cmd(3), tick cpu, wall
    be = ctl = model = robot = None
    if backend == "pybullet":
        from fp_adapter.plugins.manager import make_from_registry
        from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
        from fp_adapter.runtime.robot_model import RobotModel
        from fp_adapter.spatial import quat_to_matrix

        be = make_from_registry("backends", "pybullet", ft_noise=(0.0, 0.0), seed=seed)
        model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
        ctl = HybridForcePositionController(model)
        q0 = model.ik(start[:3], quat_to_matrix(start[3:]), np.array(be.config.q0))
        st = be.reset(q0)
        model.update(st.q, st.dq)
    elif backend == "kinematic":
        robot = _KinematicRobot(start, dt)
    else:
        raise ValueError(f"unknown backend {backend!r}: expected 'pybullet' or 'kinematic'")
    pc, tt = time.perf_counter, time.thread_time
    wall0 = pc()
    try:
        for k in range(n_ticks):
            if be is not None:
                st = be.read()
                t = st.t
                pose = np.concatenate([model.p, matrix_to_quat(model.R)])
                twist, wrench = model.twist, st.wrench
            else:
                t = robot.t
                pose, twist, wrench = robot.pose, robot.twist, robot.wrench
            a, ca = pc(), tt()
            out = sched.tick(t, pose, twist, wrench)
            b, cb = pc(), tt()
            runner.poll(t)
            if be is not None:
                ctl.set_command(out.command)
                be.step(ctl.compute(t, st.q, st.dq, st.wrench))
            else:
                robot.apply(out.command)
            log[k, 0] = t
            log[k, 1:4] = pose[:3]
            log[k, 4:7] = twist[:3]
            log[k, 7:10] = wrench[:3]
            log[k, 10:13] = out.command.pose[:3]
            log[k, 13] = cb - ca
            log[k, 14] = b - a
    finally:
        if be is not None:
            be.close()
    wall = pc() - wall0
    t, p, v, f, pc_ = log[:, 0], log[:, 1:4], log[:, 4:7], log[:, 7:10], log[:, 10:13]
    d_path = np.min(np.linalg.norm(p[::10, None, :] - policy._P[None, ::5], axis=2), axis=1)
    return {
        "mode": mode,
        "backend": backend,
        "seed": seed,
        "sim_s": round(float(t[-1] + dt), 3),
        "wall_s": round(wall, 3),
        "sparc": round(sparc(np.linalg.norm(v, axis=1), 1.0 / dt), 4),
        "jerk": round(rms(motion_jerk(t, p, rate_hz=100.0)), 4),
        "force_jerk": round(rms(force_jerk(t, f, rate_hz=100.0)), 4),
        "max_step_jump_mm": round(float(1e3 * np.linalg.norm(np.diff(pc_, axis=0), axis=1).max()),
                                  4),
        "tick_overhead_ms_p99": round(float(1e3 * np.percentile(log[:, 13], 99)), 4),
        "tick_wall_ms_p99": round(float(1e3 * np.percentile(log[:, 14], 99)), 4),
        "path_error_mm": round(1e3 * rms(d_path), 4),
        "retreat_mm": round(_retreat_mm(path, t, p), 4),
        "goal_error_mm": round(float(1e3 * np.linalg.norm(p[-1] - policy._P[-1])), 4),
        "controller_rejections": 0 if ctl is None else ctl.rejected,
        "controller_fault": False if ctl is None else ctl.fault is not None,
        "stats": dict(sched.stats),
        "_log": log,
    }
