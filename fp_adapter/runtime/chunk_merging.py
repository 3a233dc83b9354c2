"""How a new action chunk joins the execution stream: the paper's DTW waypoint dropout and the
baselines it is compared with, behind one interface (:class:`ChunkMerger`).

Every merger turns a new :class:`~fp_adapter.runtime.action_chunk.GridChunk` into the
:class:`WaypointQueue` the execution loop consumes from now on, one waypoint per execution step;
waypoint ``i`` of a queue is due at ``t[i]`` (s), the first one at the end of the current step.

* :class:`DTWMerger` (ours): enter the chunk where DTW aligns it with the executed history
  (:mod:`fp_adapter.runtime.dtw_alignment`), within the consumption cap; re-time it from now; optionally
  cross-fade from the plan being executed into it (:func:`crossfade`, ``blend_s``), so that a
  chunk's residual offset is joined smoothly rather than at the planner's limits.
* :class:`LatestOnlyMerger`: trust the timestamps: execute the new chunk from the waypoint due next
  (LeRobot's ``latest_only``; "naive asynchronous" in the real-time-chunking literature).
* :class:`WeightedAverageMerger`: LeRobot's ``weighted_average`` aggregate: where old queue and new
  chunk have a waypoint for the same time, ``0.3 old + 0.7 new``; elsewhere the new chunk.
* :class:`TemporalEnsembleMerger`: ACT's temporal ensembling: the waypoint for each time is the
  average over every chunk that predicted it, weights ``exp(-m i)``, ``i = 0`` the oldest.
* :class:`SequentialMerger`: blocking inference: execution holds while the policy runs, then plays
  the whole chunk from its start (``blocking = True`` tells the scheduler).

Pose averages use weighted positions and the normalised weighted sum of sign-aligned quaternions
(accurate for the close orientations chunks predict for one instant).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from fp_adapter.runtime.action_chunk import GridChunk, pose_derivatives
from fp_adapter.runtime.dtw_alignment import DEFAULT_WINDOW, Alignment, DTWWeights, align_chunk

__all__ = [
    "WaypointQueue",
    "MergeContext",
    "ChunkMerger",
    "DTWMerger",
    "LatestOnlyMerger",
    "WeightedAverageMerger",
    "TemporalEnsembleMerger",
    "SequentialMerger",
    "make_merger",
    "MERGERS",
]


@dataclass
class WaypointQueue:
    """Waypoints to execute, one per step: due times ``t`` (K,) s on the grid, ``poses`` (K, 7),
    ``gripper`` (K,), and the finite-difference target rates of the sequence (world axes):
    ``v``, ``a`` (m/s, m/s^2), ``w``, ``alpha`` (rad/s, rad/s^2), each (K, 3). ``head`` is the
    next waypoint; ``t_obs`` / ``source`` / ``chunk_id`` name the observation and chunk it comes
    from."""

    t: np.ndarray
    poses: np.ndarray
    gripper: np.ndarray
    v: np.ndarray
    a: np.ndarray
    w: np.ndarray
    alpha: np.ndarray
    t_obs: float
    source: str
    chunk_id: int
    head: int = 0

    @classmethod
    def build(cls, t: np.ndarray, poses: np.ndarray, gripper: np.ndarray, dt: float, t_obs: float,
              source: str, chunk_id: int, start: int = 0,
              t_first: float | None = None) -> WaypointQueue:
        """Queue of ``poses[start:]``; rates are differenced over the whole sequence so the first
        queued waypoint keeps its predecessor's information. ``t_first`` re-times the queue to
        start at that due time (s)."""
        v, a, w, al = pose_derivatives(poses, dt)
        s = slice(start, None)
        tq = t[s].copy() if t_first is None else t_first + dt * np.arange(poses.shape[0] - start)
        return cls(tq, poses[s].copy(), gripper[s].copy(), v[s], a[s], w[s], al[s], t_obs,
                   source, chunk_id)

    def __len__(self) -> int:
        return int(self.t.shape[0]) - self.head

    def remaining_s(self, dt: float) -> float:
        """Execution time (s) left in the queue."""
        return len(self) * dt

    def drop_due_before(self, t: float) -> int:
        """Skip waypoints due at or before ``t`` (s); returns how many were skipped."""
        n0 = self.head
        while self.head < self.t.shape[0] and self.t[self.head] <= t + 1e-9:
            self.head += 1
        return self.head - n0

    def upcoming(self, k: int) -> slice:
        """Index slice of the next ``k`` waypoints (fewer near the end)."""
        return slice(self.head, min(self.head + k, self.t.shape[0]))

    def future(self, t: float) -> slice:
        """Index slice of the waypoints due after ``t`` (s), from the head on."""
        i = self.head + int(np.searchsorted(self.t[self.head:], t + 1e-9, side="right"))
        return slice(i, self.t.shape[0])


@dataclass
class MergeContext:
    """What a merger may use: ``t`` the current execution step's grid time (s), ``dt`` its period,
    the executed history ``hist_t`` (M,) / ``hist_poses`` (M, 7) ending at the current planned
    state, ``consumed`` the steps executed since the chunk's observation (current one included),
    the queue being executed (or None), and ``t_dtw`` the alignment time to compensate (None:
    measure it)."""

    t: float
    dt: float
    hist_t: np.ndarray
    hist_poses: np.ndarray
    consumed: int
    queue: WaypointQueue | None = None
    t_dtw: float | None = None
    info: dict = field(default_factory=dict)


class ChunkMerger(ABC):
    """Strategy turning a new chunk into the queue to execute. ``blocking``: execution holds while
    inference runs (only the sequential baseline)."""

    name: str = "abstract"
    blocking: bool = False

    def reset(self) -> None:  # noqa: B027 - stateless mergers need nothing
        """Forget chunks of a previous episode."""

    @abstractmethod
    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        """The queue to execute from the current step on (its first waypoint due at
        ``ctx.t + ctx.dt``)."""


def _last_waypoint_queue(chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
    q = WaypointQueue.build(chunk.t, chunk.poses, chunk.gripper, ctx.dt, chunk.t_obs, chunk.source,
                            chunk.chunk_id, start=len(chunk) - 1, t_first=ctx.t + ctx.dt)
    q.v[:] = 0.0
    q.a[:] = 0.0
    q.w[:] = 0.0
    q.alpha[:] = 0.0
    return q


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def crossfade(old: WaypointQueue | None, t: np.ndarray, poses: np.ndarray, now: float,
              blend_s: float) -> np.ndarray:
    """Cross-fade from the plan being executed to a new one.

    ``poses`` (K, 7) are the new plan's waypoints due at ``t`` (K,) s, the first one step after
    ``now``; waypoint ``i`` becomes ``(1 - s) old + s new`` with ``s`` the minimum-jerk ramp of
    ``(t_i - now) / blend_s`` and ``old`` the old plan's waypoint due at the same time (its last
    one once it has ended). The stream thus continues the old plan with its velocity and
    acceleration and joins the new one ``blend_s`` later; every waypoint is a convex combination
    of the two plans, so nothing overshoots both. Returns a corrected copy.
    """
    out = poses.copy()
    if old is None or old.t.shape[0] == 0 or blend_s <= 0:
        return out
    s_new = _min_jerk((t - now) / blend_s)
    for i in np.nonzero(s_new < 1.0)[0]:
        k = min(int(np.searchsorted(old.t, t[i] - 1e-9)), old.t.shape[0] - 1)
        out[i] = _blend_poses([old.poses[k], poses[i]], [1.0 - s_new[i], s_new[i]])
    return out


class DTWMerger(ChunkMerger):
    """The paper's waypoint dropout (module docstring); ``last`` keeps the latest
    :class:`~fp_adapter.runtime.dtw_alignment.Alignment` for logging and tests. ``blend_s`` > 0 fades
    the plan being executed into the aligned chunk over that time (:func:`crossfade`) instead of
    leaving the planner to close the gap at its limits."""

    name = "dtw"

    def __init__(self, weights: DTWWeights | None = None, window: int = DEFAULT_WINDOW,
                 blend_s: float = 0.0) -> None:
        self.weights = weights or DTWWeights()
        self.window = int(window)
        self.blend_s = float(blend_s)
        self.last: Alignment | None = None

    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        al = align_chunk(chunk.t, chunk.poses, ctx.hist_t, ctx.hist_poses, t_obs=chunk.t_obs,
                         consumed=ctx.consumed, dt=ctx.dt, weights=self.weights,
                         window=self.window, t_dtw=ctx.t_dtw)
        self.last = al
        ctx.info["alignment"] = al
        q = WaypointQueue.build(chunk.t, chunk.poses, chunk.gripper, ctx.dt, chunk.t_obs,
                                chunk.source, chunk.chunk_id, start=al.entry,
                                t_first=ctx.t + ctx.dt)
        if self.blend_s > 0 and ctx.queue is not None and len(ctx.queue):
            # Cross-fade on the re-timed waypoints (plus the dropped predecessor, so that the
            # finite-difference rates of the first one see the blended stream too).
            pre = max(al.entry - 1, 0)
            tq = ctx.t + ctx.dt * (np.arange(len(chunk) - pre) + 1 - (al.entry - pre))
            old = ctx.queue
            h = max(old.head - 1, 0)  # from the waypoint being reached now
            live = WaypointQueue(old.t[h:], old.poses[h:], old.gripper[h:], old.v, old.a, old.w,
                                 old.alpha, old.t_obs, old.source, old.chunk_id)
            poses = chunk.poses.copy()
            poses[pre:] = crossfade(live, tq, chunk.poses[pre:], ctx.t, self.blend_s)
            q = WaypointQueue.build(chunk.t, poses, chunk.gripper, ctx.dt, chunk.t_obs,
                                    chunk.source, chunk.chunk_id, start=al.entry,
                                    t_first=ctx.t + ctx.dt)
        return q


class LatestOnlyMerger(ChunkMerger):
    """Execute the new chunk from the waypoint its timestamps say is due next."""

    name = "latest"

    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        future = np.nonzero(chunk.t > ctx.t + 1e-9)[0]
        if future.size == 0:
            return _last_waypoint_queue(chunk, ctx)
        return WaypointQueue.build(chunk.t, chunk.poses, chunk.gripper, ctx.dt, chunk.t_obs,
                                   chunk.source, chunk.chunk_id, start=int(future[0]))


def _blend_poses(poses: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """Weighted average of poses (7,): positions linearly, quaternions sign-aligned to the first,
    summed and normalised."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    P = np.asarray(poses)
    q = P[:, 3:].copy()
    q[(q @ q[0]) < 0.0] *= -1.0
    qm = (w[:, None] * q).sum(axis=0)
    return np.concatenate([(w[:, None] * P[:, :3]).sum(axis=0), qm / np.linalg.norm(qm)])


class WeightedAverageMerger(ChunkMerger):
    """LeRobot's ``weighted_average``: ``w_old * old + w_new * new`` on overlapping times."""

    name = "weighted_average"

    def __init__(self, w_old: float = 0.3, w_new: float = 0.7) -> None:
        if not (w_old >= 0 and w_new > 0):
            raise ValueError("weights must be w_old >= 0, w_new > 0")
        self.w_old, self.w_new = float(w_old), float(w_new)

    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        future = np.nonzero(chunk.t > ctx.t + 1e-9)[0]
        if future.size == 0:
            return _last_waypoint_queue(chunk, ctx)
        i0 = int(future[0])
        poses = chunk.poses.copy()
        grip = chunk.gripper.copy()
        old = ctx.queue
        if old is not None and len(old):
            sl = old.future(ctx.t)
            old_n = np.rint(old.t[sl] / ctx.dt).astype(np.int64)
            lookup = {int(n): k for n, k in zip(old_n, range(sl.start, sl.stop), strict=True)}
            for i in range(i0, len(chunk)):
                k = lookup.get(chunk.n0 + i)
                if k is None:
                    continue
                poses[i] = _blend_poses([old.poses[k], chunk.poses[i]], [self.w_old, self.w_new])
                if np.isfinite(old.gripper[k]) and np.isfinite(grip[i]):
                    grip[i] = (self.w_old * old.gripper[k] + self.w_new * grip[i]) / (
                        self.w_old + self.w_new)
        return WaypointQueue.build(chunk.t, poses, grip, ctx.dt, chunk.t_obs, chunk.source,
                                   chunk.chunk_id, start=i0)


class TemporalEnsembleMerger(ChunkMerger):
    """ACT's temporal ensembling over every chunk still covering a future time; ``m`` is ACT's
    ``k`` (0.01), per position in the arrival order of the chunks covering that time."""

    name = "temporal_ensemble"

    def __init__(self, m: float = 0.01) -> None:
        if not (m >= 0 and math.isfinite(m)):
            raise ValueError("m must be finite and >= 0")
        self.m = float(m)
        self.reset()

    def reset(self) -> None:
        self._chunks: list[GridChunk] = []

    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        known = any(c.chunk_id == chunk.chunk_id and c.source == chunk.source
                    for c in self._chunks)  # re-merging a chunk (hand-over) must not count it twice
        self._chunks = [c for c in self._chunks if c.t[-1] > ctx.t + 1e-9]
        if not known:
            self._chunks.append(chunk)
        if not self._chunks:
            return _last_waypoint_queue(chunk, ctx)
        n_now = int(round(ctx.t / ctx.dt))
        n_end = max(c.n0 + len(c) - 1 for c in self._chunks)
        if n_end <= n_now:
            return _last_waypoint_queue(chunk, ctx)
        ns = np.arange(n_now + 1, n_end + 1)
        poses = np.empty((ns.shape[0], 7))
        grip = np.full(ns.shape[0], np.nan)
        last_pose = None
        for r, n in enumerate(ns):
            members = [(c, n - c.n0) for c in self._chunks if 0 <= n - c.n0 < len(c)]
            if not members:  # a gap between chunks: hold the previous ensemble waypoint
                poses[r] = last_pose
                continue
            wts = [math.exp(-self.m * i) for i in range(len(members))]  # oldest first
            poses[r] = _blend_poses([c.poses[i] for c, i in members], wts)
            g = [(w, c.gripper[i]) for w, (c, i) in zip(wts, members, strict=True)
                 if np.isfinite(c.gripper[i])]
            if g:
                grip[r] = sum(w * x for w, x in g) / sum(w for w, _ in g)
            last_pose = poses[r]
        return WaypointQueue.build(ns * ctx.dt, poses, grip, ctx.dt, chunk.t_obs, chunk.source,
                                   chunk.chunk_id)


class SequentialMerger(ChunkMerger):
    """Blocking inference: the robot held still while the policy ran, so the chunk is played from
    its first waypoint, starting now."""

    name = "sequential"
    blocking = True

    def merge(self, chunk: GridChunk, ctx: MergeContext) -> WaypointQueue:
        return WaypointQueue.build(chunk.t, chunk.poses, chunk.gripper, ctx.dt, chunk.t_obs,
                                   chunk.source, chunk.chunk_id, start=0, t_first=ctx.t + ctx.dt)


MERGERS = {
    "dtw": DTWMerger,
    "latest": LatestOnlyMerger,
    "weighted_average": WeightedAverageMerger,
    "temporal_ensemble": TemporalEnsembleMerger,
    "sequential": SequentialMerger,
}


def make_merger(name: str, **kw) -> ChunkMerger:
    """A merger by name: ``dtw``, ``latest``, ``weighted_average``, ``temporal_ensemble`` or
    ``sequential``."""
    try:
        return MERGERS[name](**kw)
    except KeyError:
        raise ValueError(f"unknown merge mode {name!r}: expected one of {sorted(MERGERS)}") from None
