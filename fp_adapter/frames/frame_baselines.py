"""Interaction-frame recovery methods behind one signature: the paper's adaptive method and the
four baselines of its IF-recovery evaluation (paper VI-B Q4, "IF Recovery Evaluation").

Every method is a function ``(signals: PatchSignals, params: FrameParams) -> FrameEstimate``
registered in :data:`FRAME_RECOVERY` under its CLI name (:data:`fp_adapter.methods.FRAME_METHODS`)
and called through :func:`recover_frames`:

* ``adaptive`` (the paper, III-B / IV-A): the power source of each patch comes from outside (the
  ``fp_classify_power_source`` hook; :mod:`fp_adapter.frames.power_source`), then the matching
  orthogonalisation and the prioritised frame construction (:mod:`fp_adapter.frames.interaction_frame`).
* ``wrench`` (wrench-only; ForceMimic, Liu et al., ICRA 2025; Conkey & Hermans, "Learning Task
  Constraints from Demonstration for Hybrid Force/Position Control", Humanoids 2019): the measured
  force is the force-control axis, ``z = f / |f|``, i.e. structural dominance everywhere.
* ``twist`` (twist-only, the paper's evaluation): the twist is the intent everywhere, ``x = v/|v|``
  and ``z`` from the force orthogonalised against it, i.e. dissipative dominance everywhere.
* ``power`` (power-based; Overbeek, van der Kooij, Dresscher & Vlutters, "Identifying Physical
  Interactions in Contact-Based Robot Manipulation for Learning from Demonstration", Advanced
  Robotics Research 2025): the rotation that minimises the power exchanged *per IF axis*. The
  total power ``f . v`` does not depend on the frame, so the objective is the per-axis one,
  ``J(R) = sum_t sum_i ((r_i . f_t)(r_i . v_t))^2`` over the patch's samples (squared for a
  smooth objective). ``(r . f)(r . v) = r^T S r`` with ``S = sym(f v^T)``, so ``J`` is a quadratic
  form in the 6 unique entries of ``r r^T`` and a patch is summarised by one 6x6 moment matrix
  ``C``; ``J`` is evaluated for a fixed **grid** of rotations (super-Fibonacci, Alexa CVPR 2022;
  ``J`` is invariant under the 24 axis permutations and sign changes, so the grid is 24x denser
  in effect) as one matrix product, then refined by a pattern search (rotations about the frame's
  axes by steps halving from 4 deg to 0.25 deg). The optimum only says which directions carry
  force or motion: z is the optimal axis most aligned with the mean force (sign: along it), x
  the remaining one most aligned with the mean velocity (sign: along it), y = z x x; with
  negligible force (velocity) the TCP z (x) axis takes that role. As the paper warns, the optimum
  is degenerate (e.g. any rotation about the force of a single sample keeps ``J = 0``).
* ``analytic`` (statistical fusion of model fits; Mousavi Mohammadi, Vochten, Aertbelien & De
  Schutter, "A Generic Task Model and Control Strategy ..." (RAS 2024) and "Automatic Derivation
  of an Optimal Task Frame ..." (arXiv 2404.01900)): four model fits per patch, each a frame
  candidate that decouples the data under one contact model: force direction (contact normal),
  motion direction (sliding), principal axis of the force samples and principal axis of the
  velocity samples (second-moment eigenvectors); each candidate's fit residual is its normalised
  coupling ``e = sum_t sum_i |f_i v_i| / sum_t |f_t| |v_t|`` (0: force and motion on disjoint
  axes); the fused frame is the weighted chordal mean of the candidates (the rotation nearest to
  ``sum_k w_k R_k``, by SVD) with weights ``1 / (e_k + 0.05)``. This is a reimplementation from
  the published descriptions, not the authors' code; where they work with screws and full 6D
  data, this one uses the translational parts like every other method here.

All signals are patch aggregates in world axes at the TCP (forces N, robot on environment;
velocities m/s; angular velocities rad/s); frames are (N,3,3) world rotations, columns x, y, z.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fp_adapter.frames.interaction_frame import (
    DISSIPATIVE,
    FUSED,
    NO_SOURCE,
    OPTIMISED,
    STRUCTURAL,
    FrameThresholds,
    build_frame,
    recover_interaction_frame,
)
from fp_adapter.spatial import quats_to_matrices

__all__ = [
    "PatchSignals",
    "FrameParams",
    "FrameEstimate",
    "FrameMethod",
    "FRAME_RECOVERY",
    "recover_frames",
    "adaptive_frames",
    "wrench_only_frames",
    "twist_only_frames",
    "power_based_frames",
    "analytic_frames",
    "super_fibonacci_quaternions",
]


@dataclass
class PatchSignals:
    """Signals of N patches (world axes, at the TCP).

    ``f``, ``m``: mean force (N) and moment (N*m) over the patch; ``v``, ``w``: mean linear (m/s)
    and angular (rad/s) velocity; ``R_tcp`` (N,3,3): TCP rotation at the patch centre (the
    reference of the fallbacks); ``power_source`` (N,) str: the dominant power source the adaptive
    method uses (``"structural"`` / ``"dissipative"``); ``f_samples``, ``v_samples`` (N,n,3): the
    patch's samples, for the baselines that fit models to them (default: the means, n = 1).
    """

    f: np.ndarray
    m: np.ndarray
    v: np.ndarray
    w: np.ndarray
    R_tcp: np.ndarray
    power_source: np.ndarray
    f_samples: np.ndarray | None = None
    v_samples: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.f)
        for name in ("f", "m", "v", "w"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != (n, 3) or not np.isfinite(a).all():
                raise ValueError(f"PatchSignals.{name}: expected finite (N, 3) = ({n}, 3), "
                                 f"got {a.shape}")
            setattr(self, name, a)
        self.R_tcp = np.asarray(self.R_tcp, dtype=float)
        if self.R_tcp.shape != (n, 3, 3):
            raise ValueError(f"PatchSignals.R_tcp: expected ({n}, 3, 3), got {self.R_tcp.shape}")
        ps = np.asarray(self.power_source, dtype=str)
        self.power_source = np.full(n, str(ps)) if ps.ndim == 0 else ps
        if self.f_samples is None:
            self.f_samples = self.f[:, None, :]
        if self.v_samples is None:
            self.v_samples = self.v[:, None, :]
        self.f_samples = np.asarray(self.f_samples, dtype=float)
        self.v_samples = np.asarray(self.v_samples, dtype=float)
        if (self.f_samples.shape != self.v_samples.shape or self.f_samples.ndim != 3
                or self.f_samples.shape[0] != n or self.f_samples.shape[2] != 3):
            raise ValueError("PatchSignals: f_samples and v_samples must both be (N, n, 3)")

    def __len__(self) -> int:
        return len(self.f)


@dataclass(frozen=True)
class FrameParams:
    """Parameters shared by the methods: the frame construction's thresholds and the power-based
    grid size (number of rotations; the pattern search refines from there)."""

    thresholds: FrameThresholds = field(default_factory=FrameThresholds)
    power_grid: int = 4096


@dataclass
class FrameEstimate:
    """A method's frames: ``R`` (N,3,3) world; ``construction`` (N,) uint8
    (:data:`fp_adapter.frames.interaction_frame.CONSTRUCTION_NAMES`); ``power_source`` (N,) str, the
    power source the method used (``"none"`` for the methods that use none)."""

    R: np.ndarray
    construction: np.ndarray
    power_source: np.ndarray


FrameMethod = Callable[[PatchSignals, FrameParams], FrameEstimate]


# -- the orthogonalisation family --------------------------------------------------------------
def adaptive_frames(s: PatchSignals, p: FrameParams) -> FrameEstimate:
    """The paper's adaptive recovery: each patch's own power source (``s.power_source``)."""
    res = recover_interaction_frame(s.f, s.v, s.power_source, s.R_tcp, p.thresholds)
    return FrameEstimate(res.R, res.construction, s.power_source.astype("<U11"))


def wrench_only_frames(s: PatchSignals, p: FrameParams) -> FrameEstimate:
    """Wrench-only (ForceMimic; Conkey & Hermans 2019): structural everywhere, z along the
    measured force."""
    res = recover_interaction_frame(s.f, s.v, STRUCTURAL, s.R_tcp, p.thresholds)
    return FrameEstimate(res.R, res.construction, np.full(len(s), STRUCTURAL, dtype="<U11"))


def twist_only_frames(s: PatchSignals, p: FrameParams) -> FrameEstimate:
    """Twist-only (the paper's evaluation): dissipative everywhere, x along the motion and z
    from the force orthogonalised against it."""
    res = recover_interaction_frame(s.f, s.v, DISSIPATIVE, s.R_tcp, p.thresholds)
    return FrameEstimate(res.R, res.construction, np.full(len(s), DISSIPATIVE, dtype="<U11"))


# -- power-based ---------------------------------------------------------------------------------
def super_fibonacci_quaternions(n: int) -> np.ndarray:
    """``n`` near-uniform unit quaternions ``[w, x, y, z]`` (Alexa, "Super-Fibonacci Spirals",
    CVPR 2022), deterministic."""
    if n < 1:
        raise ValueError("need at least one rotation")
    phi, psi = math.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2.0 * math.pi * s / phi, 2.0 * math.pi * s / psi
    return np.stack([r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)], axis=1)


def _sym6(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unique entries ``[S11, S22, S33, S12, S13, S23]`` of ``S = sym(a b^T)`` (..., 6)."""
    return np.stack([a[..., 0] * b[..., 0], a[..., 1] * b[..., 1], a[..., 2] * b[..., 2],
                     0.5 * (a[..., 0] * b[..., 1] + a[..., 1] * b[..., 0]),
                     0.5 * (a[..., 0] * b[..., 2] + a[..., 2] * b[..., 0]),
                     0.5 * (a[..., 1] * b[..., 2] + a[..., 2] * b[..., 1])], axis=-1)


def _axis_features(r: np.ndarray) -> np.ndarray:
    """``p(r)`` with ``r^T S r = p(r) . s``: ``[r1^2, r2^2, r3^2, 2 r1 r2, 2 r1 r3, 2 r2 r3]``."""
    return np.stack([r[..., 0] ** 2, r[..., 1] ** 2, r[..., 2] ** 2, 2 * r[..., 0] * r[..., 1],
                     2 * r[..., 0] * r[..., 2], 2 * r[..., 1] * r[..., 2]], axis=-1)


def _frame_quadrics(R: np.ndarray) -> np.ndarray:
    """``Q = sum_i p(r_i) p(r_i)^T`` (..., 36) of rotations (..., 3, 3): ``J(R) = <C, Q>``."""
    p = _axis_features(np.swapaxes(R, -1, -2))  # (..., 3 axes, 6)
    return np.einsum("...ik,...il->...kl", p, p).reshape(*R.shape[:-2], 36)


def _rotations_about_axes(angle: float) -> np.ndarray:
    """The 6 rotations by +-angle (rad) about x, y, z (6,3,3), applied on the right."""
    out = []
    c, s = math.cos(angle), math.sin(angle)
    for sign in (1.0, -1.0):
        ss = sign * s
        out += [np.array([[1, 0, 0], [0, c, -ss], [0, ss, c]]),
                np.array([[c, 0, ss], [0, 1, 0], [-ss, 0, c]]),
                np.array([[c, -ss, 0], [ss, c, 0], [0, 0, 1]])]
    return np.array(out)


_GRID_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    if n not in _GRID_CACHE:
        R = quats_to_matrices(super_fibonacci_quaternions(n))
        _GRID_CACHE[n] = (R, _frame_quadrics(R))
    return _GRID_CACHE[n]


def _min_power_rotations(C: np.ndarray, grid: int) -> np.ndarray:
    """Per patch, the rotation minimising ``J = <C, Q(R)>`` (C: (N,36)): grid, then a pattern
    search with steps 4, 2, 1, 0.5, 0.25 deg."""
    G, QG = _grid(grid)
    best = np.empty((len(C), 3, 3))
    for lo in range(0, len(C), 512):  # bounded memory: 512 x grid values at a time
        J = C[lo:lo + 512] @ QG.T
        best[lo:lo + 512] = G[np.argmin(J, axis=1)]
    rows = np.arange(len(C))
    for deg in (4.0, 2.0, 1.0, 0.5, 0.25):
        steps = _rotations_about_axes(math.radians(deg))
        for _ in range(3):
            cand = np.concatenate([best[:, None], np.einsum("nij,kjl->nkil", best, steps)], axis=1)
            J = np.einsum("nq,nkq->nk", C, _frame_quadrics(cand))
            best = cand[rows, np.argmin(J, axis=1)]
    return best


def _assign_axes(B: np.ndarray, f: np.ndarray, v: np.ndarray, R_tcp: np.ndarray,
                 thr: FrameThresholds) -> np.ndarray:
    """Name the axes of unnamed orthonormal frames ``B`` (N,3,3): z the column most aligned with
    the mean force (TCP z when it is negligible), x the remaining one most aligned with the mean
    velocity (TCP x when negligible); signs along them; y = z x x."""
    n = len(B)
    rows = np.arange(n)
    f_ok = np.linalg.norm(f, axis=1) > thr.eps_force_n
    v_ok = np.linalg.norm(v, axis=1) > thr.eps_speed_mps
    dz = np.where(f_ok[:, None], f, R_tcp[:, :, 2])
    dx = np.where(v_ok[:, None], v, R_tcp[:, :, 0])
    cz = np.einsum("nij,ni->nj", B, dz)  # (N,3): column j . dz
    iz = np.argmax(np.abs(cz), axis=1)
    cx = np.abs(np.einsum("nij,ni->nj", B, dx))
    cx[rows, iz] = -1.0
    ix = np.argmax(cx, axis=1)
    z = B[rows, :, iz] * np.sign(cz[rows, iz] + (cz[rows, iz] == 0))[:, None]
    x = B[rows, :, ix]
    sx = np.einsum("ni,ni->n", x, dx)
    x = x * np.where(sx < 0, -1.0, 1.0)[:, None]
    return np.stack([x, np.cross(z, x), z], axis=2)


def power_based_frames(s: PatchSignals, p: FrameParams) -> FrameEstimate:
    """Power-based (Overbeek et al. 2025): per-axis power minimised over rotations (module
    docstring); degenerate patches (negligible force and motion) keep the TCP frame."""
    q = _sym6(s.f_samples, s.v_samples)  # (N, n, 6)
    C = np.einsum("nti,ntj->nij", q, q).reshape(len(s), 36)
    scale = np.abs(C).max(axis=1, keepdims=True)
    C = C / np.where(scale > 0, scale, 1.0)  # conditioning only: the argmin does not change
    B = _min_power_rotations(C, p.power_grid)
    R = _assign_axes(B, s.f, s.v, s.R_tcp, p.thresholds)
    thr = p.thresholds
    idle = ((np.linalg.norm(s.f, axis=1) <= thr.eps_force_n)
            & (np.linalg.norm(s.v, axis=1) <= thr.eps_speed_mps))
    code = np.full(len(s), OPTIMISED, dtype=np.uint8)
    if idle.any():
        R[idle], code[idle] = build_frame(s.f[idle], s.v[idle], s.R_tcp[idle], thr)
    return FrameEstimate(R, code, np.full(len(s), NO_SOURCE, dtype="<U11"))


# -- analytic --------------------------------------------------------------------------------------
def _principal(samples: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Principal axis of the second moment of ``samples`` (N,n,3), signed along ``mean``."""
    M = np.einsum("nti,ntj->nij", samples, samples)
    _, vecs = np.linalg.eigh(M)
    a = vecs[:, :, -1]
    sign = np.where(np.einsum("ni,ni->n", a, mean) < 0, -1.0, 1.0)
    return a * sign[:, None]


def _coupling(R: np.ndarray, f_samples: np.ndarray, v_samples: np.ndarray) -> np.ndarray:
    """Normalised per-axis coupling ``sum |f_i v_i| / sum |f||v|`` of the samples in frames R."""
    fi = np.einsum("nji,ntj->nti", R, f_samples)
    vi = np.einsum("nji,ntj->nti", R, v_samples)
    num = np.abs(fi * vi).sum(axis=(1, 2))
    den = (np.linalg.norm(f_samples, axis=2) * np.linalg.norm(v_samples, axis=2)).sum(axis=1)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def _chordal_mean(Rs: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted chordal L2 mean of rotations Rs (N,K,3,3), weights w (N,K): the rotation nearest
    (Frobenius) to ``sum_k w_k R_k``."""
    M = np.einsum("nk,nkij->nij", w, Rs)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros((len(M), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    return U @ D @ Vt


def analytic_frames(s: PatchSignals, p: FrameParams) -> FrameEstimate:
    """Analytic (Mousavi Mohammadi et al.): inverse-residual chordal fusion of four model fits."""
    thr = p.thresholds
    f_pc = _principal(s.f_samples, s.f)
    v_pc = _principal(s.v_samples, s.v)
    f_scale = np.linalg.norm(s.f, axis=1, keepdims=True)
    v_scale = np.linalg.norm(s.v, axis=1, keepdims=True)
    candidates = [
        recover_interaction_frame(s.f, s.v, STRUCTURAL, s.R_tcp, thr).R,  # contact normal
        recover_interaction_frame(s.f, s.v, DISSIPATIVE, s.R_tcp, thr).R,  # sliding
        recover_interaction_frame(f_pc * f_scale, s.v, STRUCTURAL, s.R_tcp, thr).R,  # force PCA
        recover_interaction_frame(s.f, v_pc * v_scale, DISSIPATIVE, s.R_tcp, thr).R,  # motion PCA
    ]
    Rs = np.stack(candidates, axis=1)
    e = np.stack([_coupling(R, s.f_samples, s.v_samples) for R in candidates], axis=1)
    R = _chordal_mean(Rs, 1.0 / (e + 0.05))
    idle = ((np.linalg.norm(s.f, axis=1) <= thr.eps_force_n)
            & (np.linalg.norm(s.v, axis=1) <= thr.eps_speed_mps))
    code = np.full(len(s), FUSED, dtype=np.uint8)
    if idle.any():
        R[idle], code[idle] = build_frame(s.f[idle], s.v[idle], s.R_tcp[idle], thr)
    return FrameEstimate(R, code, np.full(len(s), NO_SOURCE, dtype="<U11"))


#: The frame-recovery functions by CLI name (``fp-adapter label --method``), in the order of
#: :data:`fp_adapter.methods.FRAME_METHODS` (the paper's first).
FRAME_RECOVERY: dict[str, FrameMethod] = {
    "adaptive": adaptive_frames,
    "wrench": wrench_only_frames,
    "twist": twist_only_frames,
    "power": power_based_frames,
    "analytic": analytic_frames,
}


def recover_frames(method: str, signals: PatchSignals,
                   params: FrameParams = FrameParams()) -> FrameEstimate:
    """Frames of ``signals`` by ``method`` (a key of :data:`FRAME_RECOVERY`)."""
    try:
        fn = FRAME_RECOVERY[method]
    except KeyError:
        raise ValueError(f"unknown frame-recovery method {method!r}; methods are "
                         f"{list(FRAME_RECOVERY)}") from None
    return fn(signals, params)
