"""Action chunks: validation, resampling onto the scheduler's common 50 Hz grid, derivatives.

A policy returns an :class:`ActionChunk`: absolute TCP poses ``[x, y, z, qw, qx, qy, qz]`` (m, world)
with the times (s, episode clock) at which each pose is to be reached, and the time ``t_obs`` of the
observation it was computed from. Nothing from a policy is trusted: :func:`validate_chunk` copies,
checks and normalises it, raising :class:`ChunkError` whose ``kind`` is ``"nonfinite"``,
``"malformed"`` or ``"workspace"``.

The scheduler runs on one grid ``g_n = n * dt`` (``dt`` = 0.02 s by default) shared by every chunk:
:func:`resample_to_grid` evaluates a chunk at the grid times inside its time span. Positions use a
monotone cubic Hermite spline (PCHIP tangents: C1, exact for constant-velocity motion, no
overshoot where a chunk stops or turns back);
orientations the same spline in rotation-vector coordinates about the chunk's first orientation
(piecewise slerp if the chunk turns by more than :data:`MAX_CHART_ANGLE` from it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fp_adapter.spatial import (
    continuous_signs,
    matrix_to_quat_rows,
    matrix_to_rotvec,
    quat_slerp_rows,
    unit_quats_to_matrices,
)

__all__ = [
    "ActionChunk",
    "GridChunk",
    "ChunkError",
    "validate_chunk",
    "resample_to_grid",
    "grid_index",
    "matrices_to_quats",
    "rotvecs_to_matrices",
    "matrices_to_rotvecs",
    "pose_derivatives",
    "MAX_CHART_ANGLE",
]

MAX_CHART_ANGLE = 2.5  # rad: beyond this the rotation-vector chart is too distorted; slerp instead
_QUAT_NORM_TOL = 0.1  # a |q| outside 1 +- this is not a rounding error but a wrong output


class ChunkError(ValueError):
    """A chunk that must not reach the controller. ``kind``: ``nonfinite``, ``malformed`` or
    ``workspace``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(frozen=True)
class ActionChunk:
    """What a policy returns.

    * ``t``: (N,) s, episode time at which each pose is to be reached, strictly increasing.
    * ``poses``: (N, 7) TCP poses ``[x, y, z, qw, qx, qy, qz]`` in the world (m).
    * ``t_obs``: s, time of the observation the chunk was computed from.
    * ``gripper``: optional (N,) gripper command (the unit is the policy's; passed through).
    * ``phi``: optional global feature (conditions the local policy).
    """

    t: np.ndarray
    poses: np.ndarray
    t_obs: float
    gripper: np.ndarray | None = None
    phi: np.ndarray | None = None
    source: str = "global"


@dataclass(frozen=True)
class GridChunk:
    """A validated chunk on the scheduler grid: ``t[i] = (n0 + i) * dt`` exactly.

    ``poses`` (K, 7) with unit quaternions, ``gripper`` (K,) (NaN where the policy gave none),
    ``t_obs`` (s), ``chunk_id`` (a counter per source).
    """

    t: np.ndarray
    poses: np.ndarray
    gripper: np.ndarray
    t_obs: float
    dt: float
    n0: int
    source: str = "global"
    chunk_id: int = 0
    phi: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _as_array(name: str, value, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ChunkError("malformed", f"{name} is not numeric") from exc
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or a.shape[0] < 1:
        want = "(N, " + ", ".join(map(str, shape_tail)) + ")" if shape_tail else "(N,)"
        raise ChunkError("malformed", f"{name} has shape {a.shape}, expected {want} with N >= 1")
    if not np.all(np.isfinite(a)):
        raise ChunkError("nonfinite", f"{name} contains NaN or inf")
    return a


def validate_chunk(chunk: ActionChunk, workspace: tuple[tuple, tuple] | None = None,
                   max_len: int = 10_000) -> ActionChunk:
    """Return a checked copy of ``chunk`` with unit quaternions (``w >= 0`` is *not* imposed: the
    sign is made continuous along the chunk instead), or raise :class:`ChunkError`.

    ``workspace``: ``(lower, upper)`` corners (m, world) every position must lie within.
    """
    if not isinstance(chunk, ActionChunk):
        raise ChunkError("malformed", f"expected an ActionChunk, got {type(chunk).__name__}")
    t = _as_array("t", chunk.t, ())
    poses = _as_array("poses", chunk.poses, (7,))
    n = t.shape[0]
    if poses.shape[0] != n:
        raise ChunkError("malformed", f"{n} times but {poses.shape[0]} poses")
    if n > max_len:
        raise ChunkError("malformed", f"{n} waypoints, more than {max_len}")
    try:
        t_obs = float(chunk.t_obs)
    except (TypeError, ValueError) as exc:
        raise ChunkError("malformed", "t_obs is not a number") from exc
    if not math.isfinite(t_obs):
        raise ChunkError("nonfinite", "t_obs is not finite")
    if n > 1 and not np.all(np.diff(t) > 0.0):
        raise ChunkError("malformed", "times are not strictly increasing")
    if t[-1] < t_obs:
        raise ChunkError("malformed", f"chunk ends at {t[-1]:.3f} s, before its observation "
                                      f"at {t_obs:.3f} s")
    qn = np.linalg.norm(poses[:, 3:], axis=1)
    if np.any(np.abs(qn - 1.0) > _QUAT_NORM_TOL):
        raise ChunkError("malformed", f"quaternion norms {qn.min():.3f}..{qn.max():.3f} are not 1")
    poses[:, 3:] /= qn[:, None]
    # q and -q are one rotation: make the sign continuous so that interpolation takes the short way.
    continuous_signs(poses[:, 3:])
    if workspace is not None:
        lo, hi = np.asarray(workspace[0], float), np.asarray(workspace[1], float)
        if np.any(poses[:, :3] < lo) or np.any(poses[:, :3] > hi):
            raise ChunkError("workspace", f"a position lies outside {lo.tolist()}..{hi.tolist()} m")
    grip = None
    if chunk.gripper is not None:
        grip = _as_array("gripper", chunk.gripper, ())
        if grip.shape[0] != n:
            raise ChunkError("malformed", f"{n} poses but {grip.shape[0]} gripper values")
    phi = None if chunk.phi is None else np.array(chunk.phi, dtype=float)
    if phi is not None and not np.all(np.isfinite(phi)):
        raise ChunkError("nonfinite", "phi contains NaN or inf")
    return ActionChunk(t=t, poses=poses, t_obs=t_obs, gripper=grip, phi=phi,
                       source=str(chunk.source))


def grid_index(t: float, dt: float) -> int:
    """Index ``n`` of the grid time ``n * dt`` nearest to ``t`` (s)."""
    return int(round(t / dt))


def matrices_to_quats(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) unit quaternions ``[w, x, y, z]``, sign made continuous."""
    q = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=1, axis2=2)
    ok = tr > -0.9  # the trace branch of Shepperd's method is well conditioned here
    s = 2.0 * np.sqrt(np.maximum(tr[ok] + 1.0, 1e-12))
    Ro = R[ok]
    q[ok] = np.stack([0.25 * s, (Ro[:, 2, 1] - Ro[:, 1, 2]) / s, (Ro[:, 0, 2] - Ro[:, 2, 0]) / s,
                      (Ro[:, 1, 0] - Ro[:, 0, 1]) / s], axis=1)
    if not ok.all():
        q[~ok] = matrix_to_quat_rows(R[~ok])  # matrix_to_quat of each such row
    return continuous_signs(q)


def rotvecs_to_matrices(r: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors (rad) -> (N, 3, 3) matrices (Rodrigues, exact near zero)."""
    th = np.linalg.norm(r, axis=1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = np.zeros((r.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def matrices_to_rotvecs(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 3) rotation vectors (rad); vectorised, exact to pi (angles within
    1e-4 of pi go through :func:`fp_adapter.spatial.matrix_to_rotvec`)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    small = th < 1e-6
    sn = np.where(small, 1.0, np.sin(th))
    out = np.where(small[:, None], 0.5 * w, w * (th / (2.0 * sn))[:, None])
    for i in np.nonzero(np.pi - th < 1e-4)[0]:
        out[i] = matrix_to_rotvec(R[i])
    return out


class _Hermite:
    """Monotone cubic Hermite interpolation (no overshoot between waypoints: a chunk that stops
    is not continued past its stop) from the knots ``t`` (N,) to the times ``tq``; calling it
    with values ``x`` (N, D) at the knots returns them at ``tq``. The tangents are
    shape-preserving (Fritsch-Carlson, as scipy's PCHIP): zero at local extrema and plateaus, a
    weighted harmonic mean of the adjacent secants elsewhere, the secant at the ends; equal
    secants give that secant (linear data stay linear). Everything that depends on the times
    alone (intervals, tangent weights, Hermite basis) is computed once per instance, for every
    value array interpolated on the same grid."""

    def __init__(self, t: np.ndarray, tq: np.ndarray) -> None:
        self.nq = tq.shape[0]
        self.n = n = t.shape[0]
        if n == 1:
            return
        h = np.diff(t)[:, None]
        self.h = h
        if n > 2:
            hl, hr = h[:-1], h[1:]
            self.w1, self.w2 = 2 * hr + hl, hr + 2 * hl
            self.w12 = self.w1 + self.w2
        i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
        hi = t[i + 1] - t[i]
        s = np.clip((tq - t[i]) / hi, 0.0, 1.0)[:, None]
        hi = hi[:, None]
        self.i = i
        self.h00 = 2 * s**3 - 3 * s**2 + 1
        self.h10h = (s**3 - 2 * s**2 + s) * hi
        self.h01 = -2 * s**3 + 3 * s**2
        self.h11h = (s**3 - s**2) * hi

    def slopes(self, x: np.ndarray) -> np.ndarray:
        """The tangents of ``x`` (N, D) at the knots."""
        d = np.diff(x, axis=0) / self.h
        m = np.empty_like(x)
        m[0], m[-1] = d[0], d[-1]
        if x.shape[0] > 2:
            dl, dr = d[:-1], d[1:]
            same = dl * dr > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                hm = self.w12 / (self.w1 / dl + self.w2 / dr)
            m[1:-1] = np.where(same, hm, 0.0)
        return m

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.n == 1:
            return np.repeat(x, self.nq, axis=0)
        m = self.slopes(x)
        i = self.i
        return self.h00 * x[i] + self.h10h * m[i] + self.h01 * x[i + 1] + self.h11h * m[i + 1]


def _hermite(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Monotone cubic Hermite interpolation of ``x`` (N, D) at ``tq`` (:class:`_Hermite`)."""
    return _Hermite(t, tq)(x)


def _piecewise_slerp(t: np.ndarray, q: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Piecewise slerp of sign-continuous unit quaternions ``q`` (N, 4) at ``tq``."""
    n = t.shape[0]
    if n == 1:
        return np.repeat(q, tq.shape[0], axis=0)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
    s = np.clip((tq - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    return quat_slerp_rows(q[i], q[i + 1], s)


def resample_to_grid(chunk: ActionChunk, dt: float, chunk_id: int = 0) -> GridChunk:
    """Evaluate a *validated* chunk at the grid times ``n * dt`` (s) within ``[t[0], t[-1]]``.

    A chunk whose span contains no grid time becomes one waypoint, its last pose, at the next grid
    time after ``t[-1]``.
    """
    t, poses = chunk.t, chunk.poses
    eps = 1e-9
    n0 = math.ceil((t[0] - eps) / dt)
    n1 = math.floor((t[-1] + eps) / dt)
    if n1 < n0:
        n0 = n1 = math.ceil((t[-1] - eps) / dt)
        tq = np.array([n0 * dt])
        out = poses[-1:].copy()
        grip = (np.full(1, np.nan) if chunk.gripper is None else chunk.gripper[-1:].copy())
    else:
        tq = np.arange(n0, n1 + 1) * dt
        out = np.empty((tq.shape[0], 7))
        interp = _Hermite(t, tq)  # positions and rotation vectors share the time terms
        out[:, :3] = interp(poses[:, :3])
        R = unit_quats_to_matrices(poses[:, 3:])
        R0 = R[0]
        rv = matrices_to_rotvecs(R0.T @ R)
        if np.max(np.linalg.norm(rv, axis=1)) <= MAX_CHART_ANGLE:
            Rq = R0 @ rotvecs_to_matrices(interp(rv))
            out[:, 3:] = matrices_to_quats(Rq)
        else:
            out[:, 3:] = _piecewise_slerp(t, poses[:, 3:], tq)
        if chunk.gripper is None:
            grip = np.full(tq.shape[0], np.nan)
        else:
            grip = np.interp(tq, t, chunk.gripper)
    if out[0, 3:] @ poses[0, 3:] < 0.0:  # keep the policy's hemisphere
        out[:, 3:] *= -1.0
    return GridChunk(t=tq, poses=out, gripper=grip, t_obs=chunk.t_obs, dt=dt, n0=n0,
                     source=chunk.source, chunk_id=chunk_id, phi=chunk.phi)


def pose_derivatives(poses: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Finite-difference velocity and acceleration of uniformly spaced poses (spacing ``dt``, s).

    Returns ``v`` (K, 3) m/s, ``a`` (K, 3) m/s^2, ``w`` (K, 3) rad/s and ``alpha`` (K, 3) rad/s^2,
    all in world axes: central differences inside, one-sided at the ends (second differences are
    zero at the ends), zeros for a single pose. Angular rates use the world-frame rotation vectors
    of the steps, ``s_i = log(R[i+1] R[i]^T)``: ``w_i = (s_i + s_{i-1}) / (2 dt)`` and
    ``alpha_i = (s_i - s_{i-1}) / dt^2`` (exact to first order in the step angle).
    """
    k = poses.shape[0]
    v, a, w, al = (np.zeros((k, 3)) for _ in range(4))
    if k < 2:
        return v, a, w, al
    p = poses[:, :3]
    R = unit_quats_to_matrices(poses[:, 3:])
    step = matrices_to_rotvecs(R[1:] @ np.transpose(R[:-1], (0, 2, 1)))  # (k-1, 3)
    v[0] = (p[1] - p[0]) / dt
    v[-1] = (p[-1] - p[-2]) / dt
    w[0] = step[0] / dt
    w[-1] = step[-1] / dt
    if k > 2:
        v[1:-1] = (p[2:] - p[:-2]) / (2 * dt)
        w[1:-1] = (step[1:] + step[:-1]) / (2 * dt)
        a[1:-1] = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
        al[1:-1] = (step[1:] - step[:-1]) / dt**2
    return v, a, w, al
