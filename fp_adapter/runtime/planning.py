"""Acceleration-continuous Cartesian planning of the TCP between 50 Hz waypoints (ruckig), the
linear interpolation conventional pipelines use (the baselines), and time-parametrisation of a
geometric path under limits (toppra).

**RuckigPlanner.** At every execution step (period ``T`` = 0.02 s) the next waypoint becomes the
target, with the velocity and acceleration the waypoint sequence has there (finite differences), and
ruckig computes a jerk-limited trajectory from the *current* planned state (position, velocity,
acceleration) that reaches it in no less than ``T``; the trajectory is sampled every control tick
(1 ms). Position, velocity and acceleration are therefore continuous at every step, including when
the waypoint stream switches to a new chunk; jerk stays within the limits.

Orientation is planned in rotation-vector coordinates ``r`` of a chart ``R = R_a Exp(r)`` re-anchored
at every step on the current planned orientation ``R_a``. At ``r = 0`` the chart rates equal the body
angular velocity and acceleration exactly (``d/dt J_r^-1(r) w`` vanishes there), so re-anchoring
keeps the state continuous; within a step ``w = R J_r(r) r_dot`` and ``alpha ~ R J_r(r) r_ddot``
(the neglected ``J_r_dot r_dot`` is of order ``|r| |w|^2``, ~1e-2 rad/s^2 at 1 rad/s).

Limits are per axis of the world (translation) and of the chart (rotation), as ruckig takes them.
All twists are world axes, ``[v, w]`` (m/s, rad/s); accelerations ``[a, alpha]`` (m/s^2, rad/s^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig, RuckigError, Trajectory

from fp_adapter.spatial import (
    matrix_to_quat,
    matrix_to_rotvec,
    quat_to_matrix,
    rotvec_to_matrix,
    skew,
)

__all__ = [
    "PlannerLimits",
    "PlannerSample",
    "RuckigPlanner",
    "LinearInterpolator",
    "right_jacobian",
    "right_jacobian_inverse",
    "retime_path",
    "make_planner",
]

_I3 = np.eye(3)
_I3.setflags(write=False)  # a shared constant: each use builds a new array
_RUNNING = (Result.Working, Result.Finished)  # what ruckig returns while it has a trajectory


@dataclass(frozen=True)
class PlannerLimits:
    """Per-axis limits: velocity (m/s, rad/s), acceleration (m/s^2, rad/s^2), jerk (m/s^3,
    rad/s^3). Defaults suit 7-DoF arms at contact-rich task speeds (well inside the controller's
    1 m/s, 3 rad/s)."""

    v_lin: float = 0.3
    v_ang: float = 1.0
    a_lin: float = 2.0
    a_ang: float = 6.0
    j_lin: float = 20.0
    j_ang: float = 60.0

    def __post_init__(self) -> None:
        vals = (self.v_lin, self.v_ang, self.a_lin, self.a_ang, self.j_lin, self.j_ang)
        if not all(math.isfinite(x) and x > 0 for x in vals):
            raise ValueError(f"planner limits must be finite and > 0: {vals}")

    def vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """6-vectors (translation x3, rotation x3) of the velocity, acceleration and jerk limits."""
        six = lambda a, b: np.array([a] * 3 + [b] * 3)  # noqa: E731
        return (six(self.v_lin, self.v_ang), six(self.a_lin, self.a_ang),
                six(self.j_lin, self.j_ang))


@dataclass(frozen=True)
class PlannerSample:
    """The planned TCP state at one tick: ``pose`` ``[x, y, z, qw, qx, qy, qz]`` (m), ``twist``
    ``[v, w]`` and ``accel`` ``[a, alpha]`` (world axes), ``R`` the rotation matrix."""

    pose: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    R: np.ndarray


def right_jacobian(r: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): ``Exp(r + d) ~ Exp(r) Exp(J_r(r) d)``; body rate ``w = J_r(r) r_dot``.

    ``J_r = I - (1 - cos t)/t^2 [r]x + (t - sin t)/t^3 [r]x^2`` with ``t = |r|`` (series near 0).
    """
    r = np.asarray(r, dtype=float)
    t2 = float(r @ r)
    K = skew(r)
    if t2 < 1e-10:
        return _I3 - 0.5 * K + (1.0 / 6.0) * K @ K
    t = math.sqrt(t2)
    return _I3 - (1.0 - math.cos(t)) / t2 * K + (t - math.sin(t)) / (t2 * t) * K @ K


def right_jacobian_inverse(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`right_jacobian`: ``r_dot = J_r^-1(r) w_body``.

    ``J_r^-1 = I + 1/2 [r]x + (1/t^2 - (1 + cos t) / (2 t sin t)) [r]x^2`` (series near 0).
    """
    r = np.asarray(r, dtype=float)
    t2 = float(r @ r)
    K = skew(r)
    if t2 < 1e-10:
        return _I3 + 0.5 * K + (1.0 / 12.0) * K @ K
    t = math.sqrt(t2)
    return _I3 + 0.5 * K + (1.0 / t2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))) * K @ K


def _exp_and_right_jacobian(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotvec_to_matrix(r), right_jacobian(r))`` of a float64 (3,) rotation vector, computed
    together: the two share the skew matrix, the squared norm and the sine and cosine, so this
    is the same arithmetic on the same values with half the small-array overhead (the planner
    needs both at every 1 kHz tick)."""
    t2 = float(r @ r)
    K = skew(r)
    th = math.sqrt(t2)
    if th < 1e-8:  # then t2 < 1e-16: both series
        return _I3 + K + 0.5 * K @ K, _I3 - 0.5 * K + (1.0 / 6.0) * K @ K
    s, c = math.sin(th), math.cos(th)
    R = _I3 + s / th * K + (1.0 - c) / (th * th) * K @ K
    if t2 < 1e-10:
        return R, _I3 - 0.5 * K + (1.0 / 6.0) * K @ K
    return R, _I3 - (1.0 - c) / t2 * K + (th - s) / (t2 * th) * K @ K


def _clip_norm(x: np.ndarray, limit: np.ndarray, frac: float) -> np.ndarray:
    """Scale ``x`` uniformly so that every ``|x_i| <= frac * limit_i`` (keeps its direction)."""
    ratio = float(np.max(np.abs(x) / (frac * limit)))
    return x / ratio if ratio > 1.0 else x


class RuckigPlanner:
    """Jerk-limited planner of the module docstring: :meth:`reset`, then per execution step
    :meth:`set_target` and per control tick :meth:`step`.

    ``dt``: control tick (s); ``period``: minimum duration of each segment (s), the execution
    period. ``failures`` counts targets ruckig refused (the planner then brakes to a stop, the
    safe outcome, and reports it).
    """

    name = "ruckig"

    def __init__(self, limits: PlannerLimits = PlannerLimits(), dt: float = 1e-3,
                 period: float = 0.02) -> None:
        self.limits = limits
        self.dt = float(dt)
        self.period = float(period)
        self._vmax, self._amax, self._jmax = limits.vectors()
        self._otg = Ruckig(6, self.dt)
        self._inp = InputParameter(6)
        self._out = OutputParameter(6)
        self._inp.max_velocity = self._vmax.tolist()
        self._inp.max_acceleration = self._amax.tolist()
        self._inp.max_jerk = self._jmax.tolist()
        self._traj = Trajectory(6)
        self.failures = 0
        self.reset(np.zeros(3), np.eye(3))

    # -- state ---------------------------------------------------------------------------------
    def reset(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray | None = None,
              accel: np.ndarray | None = None) -> None:
        """Start at position ``p`` (m), rotation ``R`` with ``twist`` / ``accel`` (world axes)."""
        self.p = np.array(p, dtype=float)
        self.R = np.array(R, dtype=float)
        self.v = np.zeros(3) if twist is None else np.array(twist[:3], dtype=float)
        self.w = np.zeros(3) if twist is None else np.array(twist[3:], dtype=float)
        self.a = np.zeros(3) if accel is None else np.array(accel[:3], dtype=float)
        self.al = np.zeros(3) if accel is None else np.array(accel[3:], dtype=float)
        self._Ra = self.R.copy()
        self._target = None
        self._load_current()
        self._set_ruckig_target(np.r_[self.p, 0, 0, 0], np.zeros(6), np.zeros(6))

    def sample(self) -> PlannerSample:
        """The current planned state."""
        return PlannerSample(np.concatenate([self.p, matrix_to_quat(self.R)]),
                             np.concatenate([self.v, self.w]), np.concatenate([self.a, self.al]),
                             self.R.copy())

    def _load_current(self) -> None:
        """Re-anchor the chart on the current orientation and hand the state to ruckig."""
        self._Ra = self.R.copy()
        inp = self._inp
        inp.current_position = [*self.p, 0.0, 0.0, 0.0]
        inp.current_velocity = [*self.v, *(self.R.T @ self.w)]
        inp.current_acceleration = [*self.a, *(self.R.T @ self.al)]

    def _set_ruckig_target(self, x: np.ndarray, xd: np.ndarray, xdd: np.ndarray) -> None:
        inp = self._inp
        inp.target_position = x.tolist()
        inp.target_velocity = xd.tolist()
        inp.target_acceleration = xdd.tolist()
        inp.minimum_duration = self.period

    # -- targets -------------------------------------------------------------------------------
    def set_target(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray | None = None,
                   accel: np.ndarray | None = None) -> None:
        """Head for pose ``(p, R)`` with ``twist`` / ``accel`` (world axes; ``None``: come to rest)
        there, in at least one period. Target rates are scaled into the limits."""
        tw = np.zeros((1, 6)) if twist is None else np.asarray(twist, float)[None]
        ac = np.zeros((1, 6)) if accel is None else np.asarray(accel, float)[None]
        self.set_targets(np.asarray(p, float)[None], np.asarray(R, float)[None], tw, ac)

    def set_targets(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray,
                    accel: np.ndarray) -> int:
        """Head for the next of the upcoming waypoints ``p`` (K, 3), ``R`` (K, 3, 3), ``twist`` and
        ``accel`` (K, 6), waypoint ``j`` being due ``(j + 1) * period`` from now.

        Normally that is waypoint 0, reached in exactly one period. When the planned state lags
        (after a start from rest or a jump of the waypoint stream) and waypoint 0 needs longer
        than its due time, the target becomes the waypoint due when the trajectory would arrive
        (up to 3 refinements): aiming at a stale point of a moving stream makes the lag decay far
        more slowly. Returns the index chosen.
        """
        self._load_current()
        k = int(p.shape[0])
        j = 0
        for _ in range(4):
            self._set_ruckig_target(*self._chart_target(p[j], R[j], twist[j], accel[j]))
            self._inp.minimum_duration = (j + 1) * self.period
            if k == 1:
                break
            try:
                res = self._otg.calculate(self._inp, self._traj)
            except (RuckigError, RuntimeError):
                break
            if res not in (Result.Working, Result.Finished):
                break
            jn = min(math.ceil(self._traj.duration / self.period - 1e-6) - 1, k - 1)
            if jn <= j:
                break
            j = jn
        return j

    def _chart_target(self, p, R, twist, accel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Target position, velocity and acceleration in the chart of the current anchor, with
        the rates scaled into the limits (ruckig refuses target states it cannot hold)."""
        RT = np.asarray(R, dtype=float)
        rT = matrix_to_rotvec(self._Ra.T @ RT)
        Jinv = right_jacobian_inverse(rT)
        xd = np.empty(6)
        xdd = np.empty(6)
        xd[:3] = _clip_norm(np.asarray(twist[:3], float), self._vmax[:3], 0.9)
        xd[3:] = _clip_norm(Jinv @ (RT.T @ np.asarray(twist[3:], float)), self._vmax[3:], 0.9)
        xdd[:3] = _clip_norm(np.asarray(accel[:3], float), self._amax[:3], 0.5)
        xdd[3:] = _clip_norm(Jinv @ (RT.T @ np.asarray(accel[3:], float)), self._amax[3:], 0.5)
        return np.concatenate((np.asarray(p, dtype=float), rT)), xd, xdd

    def project(self, P_lin: np.ndarray, P_ang: np.ndarray, p_meas: np.ndarray,
                R_meas: np.ndarray, twist_meas: np.ndarray) -> None:
        """Move the planned state onto the measured one inside the subspaces ``P_lin`` / ``P_ang``
        (3x3 world-axes projectors, e.g. the force-controlled axes), zeroing the planned
        acceleration there. The controller ignores pose targets on force axes; doing this while they
        are force-controlled makes the hand-over back to motion control start where the robot is."""
        self.p = self.p + P_lin @ (np.asarray(p_meas, float) - self.p)
        dR = matrix_to_rotvec(np.asarray(R_meas, float) @ self.R.T)
        self.R = rotvec_to_matrix(P_ang @ dR) @ self.R
        self.v = self.v + P_lin @ (np.asarray(twist_meas[:3], float) - self.v)
        self.w = self.w + P_ang @ (np.asarray(twist_meas[3:], float) - self.w)
        self.a = self.a - P_lin @ self.a
        self.al = self.al - P_ang @ self.al
        # The pending target keeps its chart coordinates: call set_target() next (the scheduler
        # does, at every execution step).
        self._load_current()

    def step(self) -> PlannerSample:
        """Advance one control tick and return the planned state at its end."""
        try:
            res = self._otg.update(self._inp, self._out)
        except (RuckigError, RuntimeError):
            res = Result.Error
        if res not in _RUNNING:
            self.failures += 1
            self._brake()
            res = self._otg.update(self._inp, self._out)
        out = self._out
        x, xd, xdd = out.new_position, out.new_velocity, out.new_acceleration
        out.pass_to_input(self._inp)
        Rr, Jr = _exp_and_right_jacobian(np.array(x[3:]))
        self.p = np.array(x[:3])
        self.R = R = self._Ra @ Rr
        self.v = np.array(xd[:3])
        self.w = R @ (Jr @ np.array(xd[3:]))
        self.a = np.array(xdd[:3])
        self.al = R @ (Jr @ np.array(xdd[3:]))
        return PlannerSample(np.concatenate((self.p, matrix_to_quat(R))),
                             np.concatenate((self.v, self.w)), np.concatenate((self.a, self.al)), R)

    def _brake(self) -> None:
        """Target: rest at the current position (always feasible from a state within limits)."""
        self._load_current()
        self._set_ruckig_target(np.r_[self.p, 0, 0, 0], np.zeros(6), np.zeros(6))


class LinearInterpolator:
    """What conventional pipelines do with 50 Hz actions: move the target along a straight line
    (slerp for orientation) from the previous waypoint to the next in one period. Position is
    continuous; velocity jumps at every waypoint; the feed-forward acceleration is zero."""

    name = "linear"

    def __init__(self, limits: PlannerLimits = PlannerLimits(), dt: float = 1e-3,
                 period: float = 0.02) -> None:
        self.limits = limits
        self.dt = float(dt)
        self.period = float(period)
        self.failures = 0
        self.reset(np.zeros(3), np.eye(3))

    def reset(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray | None = None,
              accel: np.ndarray | None = None) -> None:
        self.p = np.array(p, dtype=float)
        self.R = np.array(R, dtype=float)
        self.v = np.zeros(3)
        self.w = np.zeros(3)
        self._p0, self._R0 = self.p.copy(), self.R.copy()
        self._dp, self._rv = np.zeros(3), np.zeros(3)
        self._k, self._n = 0, 1

    def sample(self) -> PlannerSample:
        return PlannerSample(np.concatenate([self.p, matrix_to_quat(self.R)]),
                             np.concatenate([self.v, self.w]), np.zeros(6), self.R.copy())

    def set_target(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray | None = None,
                   accel: np.ndarray | None = None) -> None:
        self._p0, self._R0 = self.p.copy(), self.R.copy()
        self._dp = np.asarray(p, dtype=float) - self._p0
        self._rv = matrix_to_rotvec(self._R0.T @ np.asarray(R, dtype=float))
        self._k = 0
        self._n = max(int(round(self.period / self.dt)), 1)

    def set_targets(self, p: np.ndarray, R: np.ndarray, twist: np.ndarray,
                    accel: np.ndarray) -> int:
        """Interpolate towards the first of the upcoming waypoints (no look-ahead)."""
        self.set_target(p[0], R[0])
        return 0

    def project(self, P_lin, P_ang, p_meas, R_meas, twist_meas) -> None:
        self.p = self.p + P_lin @ (np.asarray(p_meas, float) - self.p)
        dR = matrix_to_rotvec(np.asarray(R_meas, float) @ self.R.T)
        self.R = rotvec_to_matrix(P_ang @ dR) @ self.R

    def step(self) -> PlannerSample:
        if self._k < self._n:
            self._k += 1
            s = self._k / self._n
            self.p = self._p0 + s * self._dp
            self.R = self._R0 @ rotvec_to_matrix(s * self._rv)
            self.v = self._dp / self.period
            self.w = self._R0 @ self._rv / self.period
        else:
            self.v = np.zeros(3)
            self.w = np.zeros(3)
        return PlannerSample(np.concatenate([self.p, matrix_to_quat(self.R)]),
                             np.concatenate([self.v, self.w]), np.zeros(6), self.R)


def make_planner(kind: str, limits: PlannerLimits = PlannerLimits(), dt: float = 1e-3,
                 period: float = 0.02):
    """``"ruckig"`` -> :class:`RuckigPlanner`, ``"linear"`` -> :class:`LinearInterpolator`."""
    if kind == "ruckig":
        return RuckigPlanner(limits, dt, period)
    if kind == "linear":
        return LinearInterpolator(limits, dt, period)
    raise ValueError(f"unknown interpolation {kind!r}: expected 'ruckig' or 'linear'")


def retime_path(poses: np.ndarray, limits: PlannerLimits, dt: float,
                length_scale: float = 0.1, gridpoints: int = 100,
                start_speed: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Time-optimal timing (toppra) of the geometric path through ``poses`` (N, 7) under the
    velocity and acceleration limits, sampled every ``dt`` s; returns times (from 0; the last one is
    the end of the path, off the grid unless the duration is a multiple of ``dt``) and poses.

    The path is a cubic spline in ``[p, r]`` (``r``: rotation vector about the first orientation)
    over a path parameter proportional to arc length, rotation counted ``length_scale`` m per rad.
    It ends at rest; ``start_speed`` is the initial path speed (m/s of that arc length), reduced to
    what the limits allow. Raises ``RuntimeError`` when toppra finds no feasible timing.
    """
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7 or poses.shape[0] < 2:
        raise ValueError(f"retime_path needs (N >= 2, 7) poses, got {poses.shape}")
    R0 = quat_to_matrix(poses[0, 3:])
    x = np.empty((poses.shape[0], 6))
    x[:, :3] = poses[:, :3]
    x[:, 3:] = [matrix_to_rotvec(R0.T @ quat_to_matrix(q)) for q in poses[:, 3:]]
    seg = np.hypot(np.linalg.norm(np.diff(x[:, :3], axis=0), axis=1),
                   length_scale * np.linalg.norm(np.diff(x[:, 3:], axis=0), axis=1))
    keep = np.r_[True, seg > 1e-9]
    x = x[keep]
    if x.shape[0] < 2:
        return np.zeros(1), poses[:1].copy()
    s = np.r_[0.0, np.cumsum(seg[seg > 1e-9])]
    vmax, amax, _ = limits.vectors()
    path = ta.SplineInterpolator(s, x)
    cons = [constraint.JointVelocityConstraint(np.stack([-vmax, vmax], axis=1)),
            constraint.JointAccelerationConstraint(np.stack([-amax, amax], axis=1))]
    inst = algo.TOPPRA(cons, path, parametrizer="ParametrizeConstAccel",
                       gridpoints=np.linspace(0.0, s[-1], gridpoints + 1))
    traj = None
    for sd0 in (float(start_speed), 0.0) if start_speed > 0 else (0.0,):
        traj = inst.compute_trajectory(sd_start=sd0, sd_end=0.0)
        if traj is not None:
            break
    if traj is None:
        raise RuntimeError("toppra found no feasible time-parametrisation of the path")
    n = int(math.floor(traj.duration / dt + 1e-9))
    ts = np.arange(n + 1) * dt
    if ts[-1] < traj.duration - 1e-9:
        ts = np.r_[ts, traj.duration]
    xs = traj(ts)
    out = np.empty((ts.shape[0], 7))
    out[:, :3] = xs[:, :3]
    for i, r in enumerate(xs[:, 3:]):
        out[i, 3:] = matrix_to_quat(R0 @ rotvec_to_matrix(r))
    return ts, out
