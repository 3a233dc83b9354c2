"""The dual-policy asynchronous scheduler (section IV-C of the paper and its supplementary).

Three activities share one :class:`Scheduler`:

* **global inference** (a worker): launched pre-emptively when less than ``launch_queue_s`` of plan
  is left or ``launch_interval_s`` has passed since the last launch; its chunk is validated,
  re-timed with toppra if it breaks the planner's limits, resampled on the 50 Hz grid and posted;
* **local inference** (a worker, 50 Hz): mask probabilities, interaction frame, reference wrench
  and a motion chunk, validated and posted the same way;
* **execution** (:meth:`Scheduler.tick`, called by the 1 kHz control loop): at every 50 Hz grid time
  it takes the newest posted results, lets the router decide the authority, merges a new chunk into
  the waypoint queue (DTW alignment by default, or a baseline of
  :mod:`fp_adapter.runtime.chunk_merging`), pops the next waypoint and gives the planner its targets; at
  every tick it samples the acceleration-continuous plan and returns one atomic
  :class:`~fp_adapter.runtime.controller_types.MotionForceCommand` (pose, twist and acceleration
  feed-forward, force frame, force axes and reference wrench together).

The execution step runs inside the control thread (not in a thread of its own) so that the planner
is never shared between threads; the DTW alignment therefore also runs there, ~20-50 us, and its
``ceil(t_DTW / dt)`` term is the one-step look-ahead of a target due at the end of the step.

Inference never blocks execution: workers only swap results into slots under a lock held for
microseconds. The same logic runs under two drivers (:mod:`fp_adapter.runtime.runners`):
:class:`~fp_adapter.runtime.runners.ThreadedRunner` (real threads, wall clock; deployment) and
:class:`~fp_adapter.runtime.runners.SimulatedRunner` (a simulated clock: each call runs synchronously at
its launch time and its result is released ``latency`` seconds later; replays, benchmarks, tests).

**Faults.** An inference exception, a malformed or non-finite output, a chunk outside the
workspace or a result later than its deadline never reaches the controller: it is counted in
:attr:`Scheduler.stats` (per kind: ``global_failed`` / ``local_failed`` for raised or rejected
outputs, ``global_late`` / ``local_late`` for deadline misses), logged (``logging`` and
:attr:`Scheduler.events`), and execution continues on the last valid plan, then holds its final
pose. A result both late and malformed is reported as malformed (the malformation is the bug to
fix). After ``n`` consecutive failures of a policy its next launch waits
``min(retry_s * 2**(n-1), retry_max_s)`` (exponential back-off, so that a failing policy server is
not hammered; the normal launch rules apply on top); a late result adds no wait (its call already
took longer than the deadline) but counts in the streak. A policy that has produced nothing valid for
``fail_stop_s`` since its first failure in a row (or whose call has not returned for that long)
sets :attr:`Scheduler.stop_reason`: nothing more is launched, execution holds the last valid plan
and the caller ends the run (the rollout stops the trial and records the reason).

Times are float64 seconds of the episode clock; poses ``[x, y, z, qw, qx, qy, qz]`` in the world;
twists ``[v, w]`` and wrenches ``[f, m]`` (robot on environment, about the TCP) in world axes unless
a name says otherwise.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fp_adapter.runtime.action_chunk import (
    ActionChunk,
    ChunkError,
    GridChunk,
    pose_derivatives,
    resample_to_grid,
    validate_chunk,
)
from fp_adapter.runtime.chunk_merging import (
    ChunkMerger,
    DTWMerger,
    MergeContext,
    WaypointQueue,
    make_merger,
)
from fp_adapter.runtime.controller_types import (
    DEFAULT_MAX_CONTACT_WRENCH,
    DEFAULT_STIFFNESS,
    CommandRejected,
    ControllerLimits,
    MotionForceCommand,
)
from fp_adapter.runtime.dtw_alignment import DEFAULT_WINDOW, DTWWeights
from fp_adapter.runtime.planning import PlannerLimits, make_planner, retime_path
from fp_adapter.runtime.policies import (
    GlobalPolicy,
    LocalPolicy,
    Observation,
    validate_local_action,
)
from fp_adapter.runtime.router import LOCAL, Router, RouterConfig
from fp_adapter.spatial import (
    continuous_signs,
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    quat_to_matrix_rows,
    rotation_angle,
)

__all__ = [
    "SchedulerConfig",
    "ScheduledCommand",
    "Scheduler",
    "Request",
]

log = logging.getLogger("fp_adapter.scheduler")


# -- configuration and outputs ------------------------------------------------------------------
@dataclass(frozen=True)
class SchedulerConfig:
    """Rates (s), launch rules, the merge mode and the execution layer.

    ``mode``: chunk merge strategy (``dtw``, ``latest``, ``weighted_average``,
    ``temporal_ensemble``, ``sequential``); ``interpolation``: ``ruckig`` (acceleration-continuous)
    or ``linear`` (what conventional pipelines do). ``dtw_time``: the alignment time to compensate
    (s); None measures it on the wall clock, a simulated replay fixes it for reproducibility.
    ``blend_s``: the DTW mode cross-fades from the plan being executed into each aligned global
    chunk over this time (s; 0: the paper's dropout alone); about the typical interval between
    chunks, so that a chunk is fully joined before the next one arrives. ``lookahead``:
    waypoints the planner may aim at when it lags. ``retry_s`` / ``retry_max_s``: first and
    largest back-off (s) after a failed inference; ``fail_stop_s``: how long (s) a policy may keep
    failing before :attr:`Scheduler.stop_reason` stops the run. ``frame_tolerance``: rad; the
    force frame sent to the controller changes only beyond it (each change restarts the
    controller's force loop from the measured wrench). ``command``: extra
    :class:`MotionForceCommand` fields (impedance, max contact wrench, ...).
    """

    dt_exec: float = 0.02
    dt_control: float = 1e-3
    mode: str = "dtw"
    interpolation: str = "ruckig"
    limits: PlannerLimits = field(default_factory=PlannerLimits)
    launch_queue_s: float = 0.2
    launch_interval_s: float = 0.5
    global_deadline_s: float = 1.0
    local_deadline_s: float = 0.06
    local_timeout_s: float = 0.1
    retry_s: float = 0.1
    retry_max_s: float = 2.0
    fail_stop_s: float = 3.0
    history_hz: float = 200.0
    history_s: float = 0.5
    dtw_weights: DTWWeights = field(default_factory=DTWWeights)
    dtw_window: int = DEFAULT_WINDOW
    dtw_time: float | None = None
    blend_s: float = 0.3
    lookahead: int = 5
    workspace: tuple[tuple[float, ...], tuple[float, ...]] = (
        ControllerLimits().workspace_min, ControllerLimits().workspace_max)
    router: RouterConfig = field(default_factory=RouterConfig)
    frame_tolerance: float = 0.035
    max_wrench: tuple[float, ...] = DEFAULT_MAX_CONTACT_WRENCH
    command: dict = field(default_factory=lambda: {
        "stiffness": np.array(DEFAULT_STIFFNESS),
        "max_contact_wrench": np.array(DEFAULT_MAX_CONTACT_WRENCH)})
    max_events: int = 2000

    def __post_init__(self) -> None:
        if not (self.dt_exec > 0 and self.dt_control > 0):
            raise ValueError("dt_exec and dt_control must be > 0 s")
        ratio = self.dt_exec / self.dt_control
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"dt_exec {self.dt_exec} s is not a multiple of dt_control "
                             f"{self.dt_control} s")
        if not (0 < self.retry_s <= self.retry_max_s and self.fail_stop_s > 0):
            raise ValueError(f"need 0 < retry_s <= retry_max_s and fail_stop_s > 0 (s), got "
                             f"retry_s={self.retry_s}, retry_max_s={self.retry_max_s}, "
                             f"fail_stop_s={self.fail_stop_s}")


@dataclass(frozen=True)
class ScheduledCommand:
    """One 1 kHz output: the atomic ``command`` for the controller, with the tick time ``t``, the
    time ``t_obs`` of the observation its plan came from (NaN while holding the start pose), the
    ``source`` (``global``/``local``/``hold``), the ``authority`` and the ``gripper`` target (NaN:
    none given)."""

    t: float
    command: MotionForceCommand
    t_obs: float
    source: str
    authority: str
    gripper: float


@dataclass
class Request:
    """An inference in flight: ``kind`` (``global``/``local``), ``rid`` (a counter), the launch time
    ``t_launch`` and the observation handed to the policy."""

    kind: str
    rid: int
    t_launch: float
    obs: Observation
    missed: bool = False


@dataclass
class _LocalResult:
    t_obs: float
    mask_prob: np.ndarray
    wrench: np.ndarray
    frame_world: np.ndarray  # quaternion, world
    chunk: GridChunk


_STAT_KEYS = (
    "global_launched", "global_received", "global_applied", "local_launched", "local_received",
    "local_applied", "inference_errors", "malformed", "nonfinite", "workspace", "deadline_misses",
    "retimed", "infeasible", "superseded", "hold_steps", "command_errors", "planner_failures",
    "router_switches", "global_valid", "local_valid", "global_failed", "local_failed",
    "global_late", "local_late")


class Scheduler:
    """The execution-side state machine of the module docstring.

    ``global_policy`` / ``local_policy`` are only stored for the runners; ``obs_fn(t)`` adds the
    user's sensor data (images) to every :class:`Observation`.
    """

    def __init__(self, global_policy: GlobalPolicy | None = None,
                 local_policy: LocalPolicy | None = None,
                 config: SchedulerConfig | None = None,
                 obs_fn: Callable[[float], Any] | None = None,
                 merger: ChunkMerger | None = None) -> None:
        self.global_policy = global_policy
        self.local_policy = local_policy
        self.config = c = config or SchedulerConfig()
        self.obs_fn = obs_fn
        self.merger = merger or (DTWMerger(c.dtw_weights, c.dtw_window, c.blend_s)
                                 if c.mode == "dtw" else make_merger(c.mode))
        self._local_merger = DTWMerger(c.dtw_weights, c.dtw_window)
        self.planner = make_planner(c.interpolation, c.limits, c.dt_control, c.dt_exec)
        self.router = Router(c.router)
        self._lock = threading.Lock()
        self._n_hist = int(math.ceil(c.history_s * c.history_hz)) + 1
        self._pops: collections.deque = collections.deque(
            maxlen=int(math.ceil((c.global_deadline_s + 1.0) / c.dt_exec)))
        self.events: collections.deque = collections.deque(maxlen=c.max_events)
        self._cmd_kw = dict(c.command)
        self._max_wrench = np.asarray(c.max_wrench, float)
        self.reset()

    # -- life cycle ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode (call before the first tick of a new one)."""
        with self._lock:
            self.stats = dict.fromkeys(_STAT_KEYS, 0)
            self._pending_global: GridChunk | None = None
            self._pending_local: _LocalResult | None = None
            self._inflight: dict[str, Request | None] = {"global": None, "local": None}
            self._rid = {"global": 0, "local": 0}
            self._last_launch = {"global": -math.inf, "local": -math.inf}
            self._next_allowed = {"global": -math.inf, "local": -math.inf}
            self._fb: tuple | None = None
            self._phi = None
            self._global_end = -math.inf
            self._streak = {"global": 0, "local": 0}
            self._fail_since: dict[str, float | None] = {"global": None, "local": None}
            self.stop_reason: str | None = None
        self.events.clear()
        self.merger.reset()
        self._local_merger.reset()
        self.router.reset()
        self._started = False
        self._next_exec = 0.0
        self._next_hist = 0.0
        self._hist_t = np.zeros(self._n_hist)
        self._hist_p = np.zeros((self._n_hist, 7))
        self._hist_n = 0
        self._hist_i = 0
        self._pops.clear()
        self._queue: WaypointQueue | None = None
        self._latest_global: GridChunk | None = None
        self._local: _LocalResult | None = None
        self._t_local_seen = -math.inf
        self._force_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._force_axes = (False,) * 6
        self._wrench = np.zeros(6)
        self._src = ("hold", math.nan)
        self._holding = False
        self._gripper = math.nan
        self._last_cmd: MotionForceCommand | None = None
        # what _last_cmd was built from (the arrays are replaced, never changed in place)
        self._cmd_settings: tuple = (None, None, None)
        self._t = -math.inf
        self._t_step = -math.inf

    def now(self) -> float:
        """Time (s) of the latest tick."""
        return self._t

    def _event(self, t: float, kind: str, msg: str, level: int = logging.WARNING) -> None:
        self.events.append((t, kind, msg))
        log.log(level, "t=%.3f %s: %s", t, kind, msg)

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.stats[key] += n

    # -- inference side (any thread) -----------------------------------------------------------
    def launch_due(self, kind: str, t: float) -> bool:
        """Whether a ``kind`` (``global``/``local``) inference should start at time ``t`` (s)."""
        c = self.config
        with self._lock:
            if (self._inflight[kind] is not None or t < self._next_allowed[kind]
                    or self._fb is None or self.stop_reason is not None):
                return False
            if kind == "local":
                return t - self._last_launch["local"] >= c.dt_exec - 1e-9
            if self.merger.blocking:
                q = self._queue
                return self._pending_global is None and (q is None or len(q) == 0)
            if self._last_launch["global"] == -math.inf:
                return True
            return (self._global_end - t < c.launch_queue_s
                    or t - self._last_launch["global"] >= c.launch_interval_s - 1e-9)

    def begin(self, kind: str, t: float) -> Request:
        """Mark a ``kind`` inference as started at ``t`` (s) and build its observation."""
        extra = self.obs_fn(t) if self.obs_fn is not None else None
        with self._lock:
            if self._inflight[kind] is not None:
                raise RuntimeError(f"a {kind} inference is already in flight")
            fb_t, pose, twist, wrench = self._fb
            obs = Observation(fb_t, pose.copy(), twist.copy(), wrench.copy(), self._phi, extra)
            self._rid[kind] += 1
            req = Request(kind, self._rid[kind], t, obs)
            self._inflight[kind] = req
            self._last_launch[kind] = t
            self.stats[f"{kind}_launched"] += 1
        return req

    def finish(self, req: Request, result: Any, t_done: float,
               error: BaseException | None = None) -> bool:
        """Hand in the result (or the exception) of ``req`` at ``t_done`` (s). Returns whether it
        was posted for execution; every rejection is counted and logged."""
        c = self.config
        deadline = c.global_deadline_s if req.kind == "global" else c.local_deadline_s
        with self._lock:
            if self._inflight[req.kind] is req:
                self._inflight[req.kind] = None
            missed = req.missed
        kind = req.kind
        if error is not None:
            self._count("inference_errors")
            msg = f"{kind} policy raised {type(error).__name__}: {error}"
            self._event(t_done, "inference_error", msg)
            self._failed(kind, t_done, f"{kind}_failed", msg)
            return False
        if missed or t_done - req.t_launch > deadline + 1e-9:
            if not missed:
                self._count("deadline_misses")
            bad = self._malformation(req, result)
            if bad is not None:  # late and malformed: the malformation is what to report
                self._count(bad.kind)
                msg = f"{kind} output rejected: {bad} (and {t_done - req.t_launch:.3f} s late)"
                self._event(t_done, f"{bad.kind}_output", msg)
                self._failed(kind, t_done, f"{kind}_failed", msg)
                return False
            msg = (f"{kind} result {t_done - req.t_launch:.3f} s after launch (deadline "
                   f"{deadline:.3f} s): dropped")
            self._event(t_done, "deadline_miss", msg)
            self._failed(kind, t_done, f"{kind}_late", msg, backoff=False)
            return False
        self._count(f"{kind}_received")
        try:
            if kind == "global":
                grid = self._prepare_chunk(result, req, t_done)
                with self._lock:
                    if self._pending_global is not None:
                        self.stats["superseded"] += 1
                    self._pending_global = grid
            else:
                loc = self._prepare_local(result, req, t_done)
                with self._lock:
                    self._pending_local = loc
        except ChunkError as exc:
            self._count(exc.kind)
            msg = f"{kind} output rejected: {exc}"
            self._event(t_done, f"{exc.kind}_output", msg)
            self._failed(kind, t_done, f"{kind}_failed", msg)
            return False
        with self._lock:
            self.stats[f"{kind}_valid"] += 1
            self._streak[kind] = 0
            self._fail_since[kind] = None
        return True

    def _malformation(self, req: Request, result: Any) -> ChunkError | None:
        """What is malformed in ``result`` (cheap checks only, no re-timing), or None."""
        try:
            if req.kind == "local":
                validate_local_action(result, self._max_wrench)
                result = result.motion
            validate_chunk(result, workspace=self.config.workspace)
        except ChunkError as exc:
            return exc
        return None

    def _failed(self, kind: str, t: float, stat: str, msg: str, backoff: bool = True) -> None:
        """Count a failed ``kind`` inference at ``t`` (s), back off its next launch (not after a
        late result: that call already took longer than its deadline) and stop the run once the
        policy has been failing for ``fail_stop_s`` (module docstring)."""
        c = self.config
        with self._lock:
            self.stats[stat] += 1
            self._streak[kind] += 1
            n = self._streak[kind]
            since = self._fail_since[kind]
            if since is None:
                since = self._fail_since[kind] = t
            if backoff:
                wait = min(c.retry_s * 2.0 ** (n - 1), c.retry_max_s)
                self._next_allowed[kind] = max(self._next_allowed[kind], t + wait)
            stop = self.stop_reason is None and t - since >= c.fail_stop_s - 1e-9
            if stop:
                self.stop_reason = (f"the {kind} policy kept failing for {t - since:.2f} s "
                                    f"({n} failures in a row, limit fail_stop_s = "
                                    f"{c.fail_stop_s:g} s); last: {msg}")
        if stop:
            self._event(t, "policy_failing", self.stop_reason, logging.ERROR)

    def check_deadlines(self, t: float) -> None:
        """Count (once) every inference still running past its deadline at ``t`` (s); its result
        will be dropped when it comes."""
        c = self.config
        for kind, dl in (("global", c.global_deadline_s), ("local", c.local_deadline_s)):
            with self._lock:
                req = self._inflight[kind]
                late = req is not None and not req.missed and t - req.t_launch > dl + 1e-9
                if late:
                    req.missed = True
                    self.stats["deadline_misses"] += 1
                hung = (req is not None and self.stop_reason is None
                        and t - req.t_launch >= c.fail_stop_s - 1e-9)
                if hung:
                    self.stop_reason = (f"the {kind} inference launched at {req.t_launch:.3f} s "
                                        f"has not returned for {t - req.t_launch:.2f} s (limit "
                                        f"fail_stop_s = {c.fail_stop_s:g} s)")
            if late:
                self._event(t, "deadline_miss", f"{kind} inference launched at "
                                                f"{req.t_launch:.3f} s exceeded {dl:.3f} s")
            if hung:
                self._event(t, "policy_failing", self.stop_reason, logging.ERROR)

    def _prepare_chunk(self, chunk: Any, req: Request, t_done: float) -> GridChunk:
        c = self.config
        ch = validate_chunk(chunk, workspace=c.workspace)
        if ch.t_obs > t_done + 1e-9 or ch.t_obs > req.obs.t + 1e-6:
            raise ChunkError("malformed", f"t_obs {ch.t_obs:.4f} s is later than the observation "
                                          f"handed to the policy ({req.obs.t:.4f} s)")
        grid = resample_to_grid(ch, c.dt_exec, chunk_id=req.rid)
        v, _, w, _ = pose_derivatives(grid.poses, c.dt_exec)
        lim = c.limits
        if len(grid) > 1 and (np.abs(v).max() > lim.v_lin or np.abs(w).max() > lim.v_ang):
            # The policy asks for more speed than the planner may give: keep its path, re-time it.
            # toppra's profile has acceleration steps; half the acceleration leaves the
            # jerk-limited planner the margin to follow it without overshoot.
            slow = replace(lim, a_lin=0.5 * lim.a_lin, a_ang=0.5 * lim.a_ang)
            try:
                ts, poses = retime_path(ch.poses, slow, c.dt_exec)
            except RuntimeError as exc:
                raise ChunkError("infeasible", str(exc)) from exc
            grip = None
            if ch.gripper is not None:  # stretched with the chunk: start to start, end to end
                span = ch.t[-1] - ch.t[0]
                grip = np.interp(ts * (span / max(ts[-1], 1e-9)), ch.t - ch.t[0], ch.gripper)
            ch = ActionChunk(t=ch.t[0] + ts, poses=poses, t_obs=ch.t_obs, gripper=grip,
                             phi=ch.phi, source=ch.source)
            grid = resample_to_grid(ch, c.dt_exec, chunk_id=req.rid)
            self._count("retimed")
            self._event(t_done, "retimed", f"chunk {req.rid} exceeds the planner limits: re-timed "
                                           f"to {ts[-1]:.2f} s with toppra", logging.INFO)
        if ch.phi is not None:
            with self._lock:
                self._phi = ch.phi
        return grid

    def _prepare_local(self, act: Any, req: Request, t_done: float) -> _LocalResult:
        vals = validate_local_action(act, self._max_wrench)
        chunk = self._prepare_chunk(act.motion, req, t_done)
        frame_world = quat_normalize(quat_multiply(req.obs.tcp_pose[3:], vals["frame"]))
        return _LocalResult(float(act.t_obs), vals["mask_prob"], vals["wrench"], frame_world, chunk)

    # -- execution side (the control thread) ---------------------------------------------------
    def tick(self, t: float, tcp_pose: np.ndarray, tcp_twist: np.ndarray,
             wrench: np.ndarray) -> ScheduledCommand:
        """One control tick at ``t`` (s) with the measured TCP pose (7,), twist (6,) and wrench
        (6,). Runs the execution step at grid times; returns the command for this tick."""
        c = self.config
        pose = np.asarray(tcp_pose, dtype=float)
        with self._lock:
            self._fb = (t, pose, np.asarray(tcp_twist, float), np.asarray(wrench, float))
        self._t = t
        if not self._started:
            self.planner.reset(pose[:3], quat_to_matrix(pose[3:]))
            self._started = True
            self._next_exec = math.ceil(t / c.dt_exec - 1e-9) * c.dt_exec
            self._next_hist = t
        if t >= self._next_exec - 1e-9:
            g = self._next_exec
            self._exec_step(g)
            self._next_exec = (math.floor(t / c.dt_exec + 1e-9) + 1) * c.dt_exec
        s = self.planner.step()
        self._t_step = t
        if t >= self._next_hist - 1e-9:
            self._record_history(t)
            self._next_hist += 1.0 / c.history_hz
        force = self._force_axes
        try:
            wrench, quat, last = self._wrench, self._force_quat, self._cmd_settings
            base = self._last_cmd
            if base is not None and wrench is last[0] and quat is last[1] and force is last[2]:
                # The force settings of the last command: only the motion target is new.
                cmd = base.with_motion(s.pose, s.twist, s.accel)
            else:
                cmd = MotionForceCommand(pose=s.pose, twist=s.twist, accel=s.accel,
                                         wrench=self._wrench, force_frame=self._force_quat,
                                         force_axes=force, **self._cmd_kw)
                self._cmd_settings = (wrench, quat, force)
            self._last_cmd = cmd
        except CommandRejected as exc:
            self._count("command_errors")
            self._event(t, "command_error", f"planned command rejected ({exc}); repeating the last")
            cmd = self._last_cmd or MotionForceCommand(pose=pose)
        return ScheduledCommand(t, cmd, self._src[1], self._src[0], self.router.authority,
                                self._gripper)

    def _record_history(self, t: float) -> None:
        i = self._hist_i
        self._hist_t[i] = t
        self._hist_p[i, :3] = self.planner.p
        self._hist_p[i, 3:] = matrix_to_quat(self.planner.R)
        self._hist_i = (i + 1) % self._n_hist
        self._hist_n = min(self._hist_n + 1, self._n_hist)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """Executed (planned) TCP history, oldest first: times (M,) s and poses (M, 7)."""
        n, i = self._hist_n, self._hist_i
        idx = (np.arange(i - n, i)) % self._n_hist
        p = self._hist_p[idx].copy()
        continuous_signs(p[:, 3:])  # sign-continuous quaternions for the DTW angle term
        return self._hist_t[idx].copy(), p

    def _consumed_since(self, t_obs: float) -> int:
        """Execution steps taken since ``t_obs`` (s), the current one included."""
        return sum(1 for g in self._pops if g >= t_obs - 1e-9) + 1

    def _context(self, g: float, t_obs: float) -> MergeContext:
        ht, hp = self.history()
        if ht.shape[0] and self._t_step - ht[-1] > 1e-9:  # end at the current planned state
            ht = np.concatenate((ht, [self._t_step]))
            cur = np.concatenate((self.planner.p, matrix_to_quat(self.planner.R)))
            if hp.shape[0] and cur[3:] @ hp[-1, 3:] < 0:
                cur[3:] *= -1.0
            hp = np.vstack([hp, cur])
        return MergeContext(g, self.config.dt_exec, ht, hp, self._consumed_since(t_obs),
                            self._queue, self.config.dtw_time)

    def _install(self, merger: ChunkMerger, chunk: GridChunk, g: float) -> None:
        ctx = self._context(g, chunk.t_obs)
        self._queue = merger.merge(chunk, ctx)
        al = ctx.info.get("alignment")
        if al is not None and al.reason in ("no_history", "chunk_exhausted"):
            self._event(g, "alignment_fallback", f"{chunk.source} chunk {chunk.chunk_id}: "
                                                 f"{al.reason}, entry {al.entry}", logging.INFO)
        if chunk.source == "global":
            self._global_end = self._queue.t[-1] if len(self._queue) else g
        self._holding = False

    def _exec_step(self, g: float) -> None:
        c = self.config
        self.check_deadlines(g)
        with self._lock:
            new_global, self._pending_global = self._pending_global, None
            new_local, self._pending_local = self._pending_local, None
        if new_local is not None:
            self._local = new_local
            self._t_local_seen = g
        fresh = self._local is not None and g - self._t_local_seen <= c.local_timeout_s + 1e-9
        prev_axes = self.router.force_axes
        with self._lock:
            f_meas = None if self._fb is None else float(np.linalg.norm(self._fb[3][:3]))
        dec = self.router.update(g, self._local.mask_prob if fresh else None, f_meas)
        if dec.switched is not None:
            self._count("router_switches")
            self._event(g, "router", f"{dec.switched}: authority {dec.authority}, force axes "
                                     f"{[int(a) for a in dec.force_axes]}", logging.INFO)
        if new_global is not None:
            self._latest_global = new_global
            self._global_end = new_global.t[-1]
        if dec.authority == LOCAL:
            if c.router.motion == "global":  # the local policy sets frame, mask and wrench only
                if new_global is not None:
                    self._install(self.merger, new_global, g)
                    self._count("global_applied")
            elif dec.switched == "engage" or new_local is not None:
                self._install(self._local_merger, self._local.chunk, g)
                self._count("local_applied")
            self._set_force(self._local, dec.force_axes)
            self._project_force_axes()
        else:
            if dec.switched == "release":
                self._project_force_axes(prev_axes)  # start motion control where the robot is
                self._force_axes = (False,) * 6
                self._wrench = np.zeros(6)
                with self._lock:
                    self._last_launch["global"] = -math.inf  # ask for a fresh chunk now
                if self._latest_global is not None and new_global is None:
                    self._install(self.merger, self._latest_global, g)
            if new_global is not None:
                self._install(self.merger, new_global, g)
                self._count("global_applied")
        self._advance(g)

    def _set_force(self, loc: _LocalResult, axes: tuple[bool, ...]) -> None:
        old = quat_to_matrix(self._force_quat)
        new = quat_to_matrix(loc.frame_world)
        if self._force_axes != axes or rotation_angle(old, new) > self.config.frame_tolerance:
            self._force_quat = loc.frame_world
        self._force_axes = axes
        self._wrench = loc.wrench * np.array(axes, dtype=float)

    def _project_force_axes(self, axes: tuple[bool, ...] | None = None) -> None:
        axes = self._force_axes if axes is None else axes
        if not any(axes):
            return
        with self._lock:
            _, pose, twist, _ = self._fb
        RF = quat_to_matrix(self._force_quat)
        S = np.array(axes, dtype=float)
        P_lin = RF @ np.diag(S[:3]) @ RF.T
        P_ang = RF @ np.diag(S[3:]) @ RF.T
        self.planner.project(P_lin, P_ang, pose[:3], quat_to_matrix(pose[3:]), twist)

    def _advance(self, g: float) -> None:
        """Pop the waypoint due at the end of this step and give the planner its targets."""
        c = self.config
        q = self._queue
        with self._lock:
            blocked = self.merger.blocking and self._inflight["global"] is not None
        if q is not None and not blocked:
            q.drop_due_before(g)
        if q is None or blocked or len(q) == 0:
            self._count("hold_steps")
            if not self._holding:
                self._holding = True
                p, R = self.planner.p.copy(), self.planner.R.copy()
                if q is not None and q.poses.shape[0]:
                    p, R = q.poses[-1, :3], quat_to_matrix(q.poses[-1, 3:])
                self._hold_pose = (p, R)
                if q is not None and not blocked:
                    self._event(g, "queue_empty", "no valid plan left: holding the last pose",
                                logging.INFO)
            self.planner.set_target(*self._hold_pose)
            return
        self._holding = False
        sl = q.upcoming(max(c.lookahead, 1))
        R = quat_to_matrix_rows(q.poses[sl, 3:])
        self.planner.set_targets(q.poses[sl, :3], R, np.hstack([q.v[sl], q.w[sl]]),
                                 np.hstack([q.a[sl], q.alpha[sl]]))
        self._src = (q.source, q.t_obs)
        self._gripper = float(q.gripper[q.head])
        q.head += 1
        self._pops.append(g)
        with self._lock:
            self.stats["planner_failures"] = self.planner.failures
