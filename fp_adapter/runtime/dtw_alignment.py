"""DTW chunk alignment: where in a new action chunk is the robot now? (supplementary of the paper,
"Chunk Alignment with DTW").

A chunk ``P = p_0..p_{N-1}`` (50 Hz grid) computed from an observation at ``t_obs`` arrives while the
robot keeps moving. Its first ``window`` (<= 20) waypoints are aligned with the tail of the executed
history ``H = h_{-M+1}..h_0`` (any rate, timestamped; ``h_0`` is the current state) by dynamic time
warping with the frame cost

    c(p_i, h_j) = w_pos |p_i - h_j| + w_ori angle(q_i, q_j) + w_vel |v_i - v_j| + w_angvel |w_i - w_j|

(m, rad, m/s, rad/s; velocities by finite differences of each sequence against its own timestamps,
so the two rates need not agree). The warping path is *open* at both places where the sequences do
not correspond: it may begin at any ``h_j`` (the chunk starts somewhere in the history, not at its
oldest sample) and it ends at ``(k, h_0)`` for any ``k`` (the rest of the chunk lies in the future).
The entry ``k*`` is the end with the least mean cost per path cell (a raw sum would favour short
paths, i.e. dropping too little). Then, as in the paper, ``k* <- k* + ceil(t_DTW / dt)`` for the
alignment's own compute time, and two guards apply:

* **consumption cap**: the entry never passes the waypoint due at ``t_obs + consumed * dt``, where
  ``consumed`` counts the execution steps the robot actually took since the observation (the
  current one included); a latency estimate alone drops too much when execution stalled;
* **fallbacks**: fewer than 2 history samples -> enter at the cap; an entry beyond the chunk ->
  enter at its last waypoint (``reason`` says which).

The kernel is compiled with numba (``_dtw_entry.py_func`` is the pure-Python reference used in the
tests); one 20 x 100 alignment costs tens of microseconds (the paper's took ~20 ms).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["DTWWeights", "Alignment", "align_chunk", "consumption_cap", "dtw_entry",
           "DEFAULT_WINDOW"]

DEFAULT_WINDOW = 20  # waypoints of the new chunk that take part in the alignment


@dataclass(frozen=True)
class DTWWeights:
    """Weights of the frame cost: ``pos`` per m, ``ori`` per rad, ``vel`` per m/s, ``angvel`` per
    rad/s. Defaults are the authors' (1, 0.1, 0.1); ``angvel`` = ``vel * ori / pos`` keeps the
    angular term on the same length scale (0.1 m per rad) as the orientation term."""

    pos: float = 1.0
    ori: float = 0.1
    vel: float = 0.1
    angvel: float = 0.01

    def __post_init__(self) -> None:
        w = np.array([self.pos, self.ori, self.vel, self.angvel], dtype=float)
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"DTW weights must be finite, >= 0 and not all zero: {w.tolist()}")
        w.setflags(write=False)
        object.__setattr__(self, "_w", w)

    def as_array(self) -> np.ndarray:
        """``[pos, ori, vel, angvel]`` (read-only)."""
        return self._w


@dataclass(frozen=True)
class Alignment:
    """Result of :func:`align_chunk`.

    ``k_star``: DTW index of the chunk waypoint matching ``h_0`` (-1 without alignment);
    ``latency_steps``: ``ceil(t_dtw / dt)``; ``cap``: the consumption cap; ``entry``: the first
    waypoint to execute (waypoints before it are dropped); ``t_dtw``: s; ``cost``: mean frame cost
    along the path (NaN without alignment); ``reason``: ``dtw``, ``capped``, ``no_history`` or
    ``chunk_exhausted``.
    """

    k_star: int
    latency_steps: int
    cap: int
    entry: int
    t_dtw: float
    cost: float
    reason: str


@njit(cache=True)
def _features(t, poses, vel, angvel):  # pragma: no cover - compiled
    """Finite-difference linear (m/s) and angular (rad/s, world axes) velocities of timestamped
    poses; central inside, one-sided at the ends, zero for one pose. The angular rate is
    ``2 vec(q_b q_a^*) / dt`` with the sign making the scalar part positive (small-angle form of
    the relative rotation vector; relative error ~ angle^2 / 24 per step)."""
    n = t.shape[0]
    for i in range(n):
        a = i - 1 if i > 0 else 0
        b = i + 1 if i < n - 1 else n - 1
        if b == a or not t[b] > t[a]:
            for k in range(3):
                vel[i, k] = 0.0
                angvel[i, k] = 0.0
            continue
        h = t[b] - t[a]
        for k in range(3):
            vel[i, k] = (poses[b, k] - poses[a, k]) / h
        # q_rel = q_b * conj(q_a)
        aw, ax, ay, az = poses[a, 3], -poses[a, 4], -poses[a, 5], -poses[a, 6]
        bw, bx, by, bz = poses[b, 3], poses[b, 4], poses[b, 5], poses[b, 6]
        rw = bw * aw - bx * ax - by * ay - bz * az
        rx = bw * ax + bx * aw + by * az - bz * ay
        ry = bw * ay - bx * az + by * aw + bz * ax
        rz = bw * az + bx * ay - by * ax + bz * aw
        s = 2.0 / h if rw >= 0.0 else -2.0 / h
        angvel[i, 0] = s * rx
        angvel[i, 1] = s * ry
        angvel[i, 2] = s * rz


# Abramowitz & Stegun 4.4.46: acos(x) = sqrt(1 - x) * sum(a_k x^k) on [0, 1], |error| <= 2e-8 rad.
# A polynomial vectorises where the libm call does not; it halves the cost of an alignment.
_ACOS_A = (1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
           -0.0170881256, 0.0066700901, -0.0012624911)


@njit(cache=True, fastmath=True)
def _acos01(x):  # pragma: no cover - compiled
    """acos of ``x`` in [0, 1] (A&S 4.4.46, |error| <= 2e-8 rad); inputs are clipped."""
    x = min(max(x, 0.0), 1.0)
    a = _ACOS_A
    p = a[7]
    p = p * x + a[6]
    p = p * x + a[5]
    p = p * x + a[4]
    p = p * x + a[3]
    p = p * x + a[2]
    p = p * x + a[1]
    p = p * x + a[0]
    return math.sqrt(1.0 - x) * p


@njit(cache=True, fastmath=True)
def _cost_matrix(P, vP, wP, H, vH, wH, w, C):  # pragma: no cover - compiled
    """Frame cost ``C[i, j] = c(p_i, h_j)`` of the module docstring (inner loop vectorised)."""
    n, m = C.shape
    hx = H[:, 0].copy()
    hy = H[:, 1].copy()
    hz = H[:, 2].copy()
    hw = H[:, 3].copy()
    hqx = H[:, 4].copy()
    hqy = H[:, 5].copy()
    hqz = H[:, 6].copy()
    vx = vH[:, 0].copy()
    vy = vH[:, 1].copy()
    vz = vH[:, 2].copy()
    ox = wH[:, 0].copy()
    oy = wH[:, 1].copy()
    oz = wH[:, 2].copy()
    for i in range(n):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        qw, qx, qy, qz = P[i, 3], P[i, 4], P[i, 5], P[i, 6]
        ax, ay, az = vP[i, 0], vP[i, 1], vP[i, 2]
        bx, by, bz = wP[i, 0], wP[i, 1], wP[i, 2]
        for j in range(m):
            dx = px - hx[j]
            dy = py - hy[j]
            dz = pz - hz[j]
            c = w[0] * math.sqrt(dx * dx + dy * dy + dz * dz)
            d = abs(qw * hw[j] + qx * hqx[j] + qy * hqy[j] + qz * hqz[j])
            c += w[1] * 2.0 * _acos01(d)
            dx = ax - vx[j]
            dy = ay - vy[j]
            dz = az - vz[j]
            c += w[2] * math.sqrt(dx * dx + dy * dy + dz * dz)
            dx = bx - ox[j]
            dy = by - oy[j]
            dz = bz - oz[j]
            c += w[3] * math.sqrt(dx * dx + dy * dy + dz * dz)
            C[i, j] = c


@njit(cache=True)
def _dtw_entry(tP, P, tH, H, n_use, w):  # pragma: no cover - compiled
    """Open-begin (in H), open-end (in P) DTW of ``P[:n_use]`` against all of ``H``.

    Returns ``(k*, mean cost)``: the chunk index whose cell ``(k, M-1)`` ends the path of least mean
    cost per cell. Step pattern: (i-1, j-1), (i-1, j), (i, j-1); ties prefer the diagonal.
    """
    n = n_use
    m = tH.shape[0]
    vP = np.empty((n, 3))
    wP = np.empty((n, 3))
    vH = np.empty((m, 3))
    wH = np.empty((m, 3))
    _features(tP[:n], P[:n], vP, wP)
    _features(tH, H, vH, wH)
    C = np.empty((n, m))
    _cost_matrix(P, vP, wP, H, vH, wH, w, C)
    # Rolling rows: D = accumulated cost, L = cells on the best path to each cell.
    Dp = C[0].copy()  # open begin: P[0] may start at any history sample
    Lp = np.ones(m)
    Dc = np.empty(m)
    Lc = np.empty(m)
    k_best = 0
    c_best = Dp[m - 1] / Lp[m - 1]
    for i in range(1, n):
        Dc[0] = Dp[0] + C[i, 0]
        Lc[0] = Lp[0] + 1.0
        for j in range(1, m):
            best = Dp[j - 1]
            lb = Lp[j - 1]
            if Dp[j] < best:
                best = Dp[j]
                lb = Lp[j]
            if Dc[j - 1] < best:
                best = Dc[j - 1]
                lb = Lc[j - 1]
            Dc[j] = best + C[i, j]
            Lc[j] = lb + 1.0
        ck = Dc[m - 1] / Lc[m - 1]
        if ck < c_best:
            c_best = ck
            k_best = i
        Dp, Dc = Dc, Dp
        Lp, Lc = Lc, Lp
    return k_best, c_best


def dtw_entry(chunk_t: np.ndarray, chunk_poses: np.ndarray, hist_t: np.ndarray,
              hist_poses: np.ndarray, weights: DTWWeights = DTWWeights(),
              window: int = DEFAULT_WINDOW) -> tuple[int, float]:
    """``(k*, mean cost)`` of the open-end DTW of the first ``window`` chunk waypoints against the
    history. Poses are (N, 7) ``[x, y, z, qw, qx, qy, qz]``; both need >= 1 sample."""
    n_use = int(min(window, chunk_t.shape[0]))
    return _dtw_entry(chunk_t, chunk_poses, hist_t, hist_poses, n_use, weights.as_array())


def consumption_cap(chunk_t: np.ndarray, t_obs: float, consumed: int, dt: float) -> int:
    """Largest chunk index whose time is at most ``t_obs + consumed * dt`` (s), or 0.

    ``consumed``: execution steps the robot actually took since the observation, counting the
    current step (each step consumes one period ``dt`` of the plan).
    """
    limit = t_obs + consumed * dt + 1e-9
    return max(int(np.searchsorted(chunk_t, limit, side="right")) - 1, 0)


def align_chunk(chunk_t: np.ndarray, chunk_poses: np.ndarray, hist_t: np.ndarray,
                hist_poses: np.ndarray, *, t_obs: float, consumed: int, dt: float,
                weights: DTWWeights = DTWWeights(), window: int = DEFAULT_WINDOW,
                t_dtw: float | None = None) -> Alignment:
    """Entry index of a new chunk (module docstring): DTW ``k*``, plus ``ceil(t_dtw / dt)``, within
    the consumption cap and the chunk.

    ``chunk_t`` (N,) s and ``chunk_poses`` (N, 7): the chunk on the grid of period ``dt`` (s);
    ``hist_t`` (M,) s and ``hist_poses`` (M, 7): the executed history, oldest first, ending at the
    current state. ``t_dtw``: the alignment time to compensate (s); ``None`` measures it (wall
    clock); a simulated clock passes its own figure so that replays are reproducible.
    """
    n = int(chunk_t.shape[0])
    if n == 0:
        raise ValueError("empty chunk")
    cap = consumption_cap(chunk_t, t_obs, consumed, dt)
    if hist_t.shape[0] < 2:
        entry = min(cap, n - 1)
        return Alignment(-1, 0, cap, entry, 0.0, float("nan"),
                         "no_history" if entry == cap else "chunk_exhausted")
    t0 = time.perf_counter()
    k_star, cost = dtw_entry(chunk_t, chunk_poses, hist_t, hist_poses, weights, window)
    measured = time.perf_counter() - t0
    t_dtw = measured if t_dtw is None else float(t_dtw)
    lat = math.ceil(t_dtw / dt - 1e-12) if t_dtw > 0 else 0
    raw = int(k_star) + lat
    entry = min(raw, cap, n - 1)
    if entry == raw:
        reason = "dtw"
    elif raw > n - 1 and entry == n - 1:
        reason = "chunk_exhausted"  # the whole chunk is behind the robot: enter at its end
    else:
        reason = "capped"
    return Alignment(int(k_star), lat, cap, entry, t_dtw, float(cost), reason)
