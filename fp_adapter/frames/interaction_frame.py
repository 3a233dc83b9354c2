"""Interaction-frame (IF) recovery from observed twist and wrench (paper III-A/B, supp. I-B).

The maths, as the paper states it and as implemented here (vectorised over patches):

1. **Task intent** (paper III-B, eqs. 3-4). The observed wrench ``W`` and twist ``xi`` of a patch
   are the intent plus a parasitic part: ``W = W* + W_c``, ``xi = xi* + xi_c``. Which parasitic
   term dominates the power ``P = W^T xi`` (the *power source*) is given from outside (a prior, a
   VLM; see :mod:`fp_adapter.frames.power_source`):

   * ``"structural"`` (the wrench pushes against a compliant constraint): ``W* = W`` and
     ``xi* = xi - Proj_W(xi)``;
   * ``"dissipative"`` (friction or viscous losses along the motion): ``xi* = xi`` and
     ``W* = W - Proj_xi(W)``;
   * ``"none"``: no orthogonalisation (``W* = W``, ``xi* = xi``).

   ``Proj_d(a) = (a . d / |d|^2) d``. A projection onto a *negligible* vector is skipped (the
   static hold: ``|xi| <= eps_speed`` leaves ``W* = W`` even when dissipative; ``|W| <= eps_force``
   leaves ``xi* = xi``), because projecting onto noise would remove a random component.

2. **Frame construction** (supp. I-B, "prioritized scheme"). Screw-axis directions are taken from
   the *translational* parts, as the paper does for its three tasks: ``n_W* = f*/|f*|`` (force,
   N) and ``n_xi* = v*/|v*|`` (linear velocity of the TCP, m/s). Then

   * primary axis: if ``|f*| > eps_force`` then ``z = n_W*`` (the constraint axis); otherwise
     ``x = n_xi*`` if ``|v*| > eps_speed`` (the motion axis); otherwise nothing is known and the
     reference frame is used as it is;
   * secondary axis: the other intent projected onto the plane orthogonal to the primary axis,
     ``p = (I - a a^T) n``, used when the intent is non-negligible and ``|a . n| < 1 - eps_parallel``;
     otherwise the **reference fallback**: the same projection of a reference vector, the current
     TCP x axis for a secondary x and the TCP z axis for a secondary z (if that one is itself within
     ``eps_parallel`` of the primary, the next TCP axis: x, y, z for x; z, y, x for z);
   * completion: ``y = z x x`` (right-handed).

   Signs are physical, not arbitrary: ``z`` points along the wrench the robot applies to the
   environment (into a surface), ``x`` along the motion. A rotation of the whole scene (signals and
   TCP pose) rotates the recovered frame the same way (every step is a rotation-equivariant
   vector operation).

   Rotation-dominated tasks (screwing) need no extra axis rule: their force is along the screw
   axis, so ``z`` is the screw axis and the motion along it is collinear or negligible, which is
   the degenerate case the paper resolves with the reference vector; the angular velocity enters
   only the mode classification (:mod:`fp_adapter.frames.task_modes`).

Frames and units: every input vector is in world axes (forces in N, robot on environment, TCP
point; linear velocities in m/s of the TCP point); rotations are 3x3 with columns = the frame's
x, y, z axes in world axes. The IF origin is the TCP (the paper does not estimate the contact
point); :func:`relative_to_tcp` expresses it relative to the TCP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "FrameThresholds",
    "FrameResult",
    "STRUCTURAL",
    "DISSIPATIVE",
    "NO_SOURCE",
    "WRENCH_MOTION",
    "WRENCH_REFERENCE",
    "MOTION_REFERENCE",
    "REFERENCE_ONLY",
    "OPTIMISED",
    "FUSED",
    "CONSTRUCTION_NAMES",
    "project_out",
    "task_intent",
    "build_frame",
    "recover_interaction_frame",
    "relative_to_tcp",
    "axis_angle_deg",
]

STRUCTURAL = "structural"
DISSIPATIVE = "dissipative"
NO_SOURCE = "none"

#: How a frame was built (stored with the labels as ``construction``).
WRENCH_MOTION = 0  # z from the wrench intent, x from the motion intent
WRENCH_REFERENCE = 1  # z from the wrench intent, x from the reference fallback
MOTION_REFERENCE = 2  # x from the motion intent, z from the reference fallback
REFERENCE_ONLY = 3  # both intents negligible: the reference (TCP) frame
OPTIMISED = 4  # a baseline's optimum over rotations (power-based)
FUSED = 5  # a baseline's statistical fusion of candidate frames (analytic)
CONSTRUCTION_NAMES = ("wrench+motion", "wrench+reference", "motion+reference", "reference",
                      "optimised", "fused")


@dataclass(frozen=True)
class FrameThresholds:
    """Negligibility thresholds of the frame construction.

    ``eps_force_n`` (N): a force (intent) at or below it is negligible; 1 N, twice the contact
    threshold of the simulated tasks' ground truth and 20x the F/T noise (0.05 N per sample).
    ``eps_speed_mps`` (m/s): a linear velocity (intent) at or below it is negligible; 1 mm/s, about
    3 % of the demonstrations' working speeds (1.5-5 cm/s) and 10x the drift seen in static holds.
    ``eps_parallel`` (-): an intent or reference within ``arccos(1 - eps_parallel)`` (14 deg for
    0.03) of the primary axis is collinear with it and falls back to the next reference.
    """

    eps_force_n: float = 1.0
    eps_speed_mps: float = 1e-3
    eps_parallel: float = 0.03

    def __post_init__(self) -> None:
        if not (self.eps_force_n > 0 and self.eps_speed_mps > 0 and 0 < self.eps_parallel < 0.4):
            raise ValueError(f"invalid frame thresholds {self}: need eps_force_n > 0, "
                             "eps_speed_mps > 0 and 0 < eps_parallel < 0.4")


@dataclass
class FrameResult:
    """Recovered frames of N patches: ``R`` (N,3,3) world, columns x, y, z; ``construction`` (N,)
    uint8 codes (:data:`CONSTRUCTION_NAMES`); ``f_star`` (N,3) N and ``v_star`` (N,3) m/s: the
    intents, world axes."""

    R: np.ndarray
    construction: np.ndarray
    f_star: np.ndarray
    v_star: np.ndarray


def _rows(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: non-finite values")
    return a


def _norm(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ni,ni->n", a, a))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", a, b)


def _safe_unit(a: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``a / n`` row-wise, 0 where ``n`` is 0."""
    out = np.zeros_like(a)
    ok = n > 0.0
    out[ok] = a[ok] / n[ok, None]
    return out


def project_out(a: np.ndarray, d: np.ndarray, eps: float) -> np.ndarray:
    """``a - Proj_d(a)`` row-wise for rows with ``|d| > eps``; ``a`` unchanged elsewhere.

    ``a``, ``d``: (N,3), any units (only the direction of ``d`` matters).
    """
    a, d = _rows(a, "a"), _rows(d, "d")
    nd = _norm(d)
    u = _safe_unit(d, np.where(nd > eps, nd, 0.0))
    return a - _dot(a, u)[:, None] * u


def _sources(power_source, n: int) -> np.ndarray:
    ps = np.asarray(power_source, dtype=str)
    if ps.ndim == 0:
        ps = np.full(n, str(ps))
    if ps.shape != (n,):
        raise ValueError(f"power_source: expected one value or {n}, got shape {ps.shape}")
    bad = set(ps.tolist()) - {STRUCTURAL, DISSIPATIVE, NO_SOURCE}
    if bad:
        raise ValueError(f"power_source: unknown values {sorted(bad)}; use 'structural', "
                         "'dissipative' or 'none'")
    return ps


def task_intent(f: np.ndarray, v: np.ndarray, power_source,
                thr: FrameThresholds = FrameThresholds()) -> tuple[np.ndarray, np.ndarray]:
    """Intents ``(f*, v*)`` (N,3) from observed force ``f`` (N, world) and TCP velocity ``v``
    (m/s, world) per patch, by the power source of each patch (one value or (N,) of
    ``"structural"`` / ``"dissipative"`` / ``"none"``): paper eqs. 3 and 4."""
    f, v = _rows(f, "f"), _rows(v, "v")
    if f.shape != v.shape:
        raise ValueError(f"f and v differ in shape: {f.shape} vs {v.shape}")
    ps = _sources(power_source, len(f))
    structural, dissipative = ps == STRUCTURAL, ps == DISSIPATIVE
    f_star, v_star = f.copy(), v.copy()
    v_star[structural] = project_out(v[structural], f[structural], thr.eps_force_n)
    f_star[dissipative] = project_out(f[dissipative], v[dissipative], thr.eps_speed_mps)
    return f_star, v_star


def _reference_axis(primary: np.ndarray, candidates: np.ndarray, eps_parallel: float) -> np.ndarray:
    """Per row, the first of ``candidates`` (N,k,3 unit vectors) not within ``eps_parallel`` of
    ``primary`` (N,3 unit), projected onto the plane orthogonal to it and normalised."""
    cos = np.abs(np.einsum("ni,nki->nk", primary, candidates))
    ok = cos < 1.0 - eps_parallel
    # Three orthonormal candidates: at least one has |cos| <= 1/sqrt(3) < 1 - eps_parallel.
    first = np.argmax(ok, axis=1)
    c = candidates[np.arange(len(primary)), first]
    p = c - _dot(c, primary)[:, None] * primary
    return p / _norm(p)[:, None]


def build_frame(f_star: np.ndarray, v_star: np.ndarray, R_ref: np.ndarray,
                thr: FrameThresholds = FrameThresholds()) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N,3,3) and construction codes (N,) from the intents (module docstring, 2).

    ``f_star`` (N,3) N and ``v_star`` (N,3) m/s in world axes; ``R_ref`` (N,3,3): the reference
    frame (the TCP rotation in the world), whose x and z columns are the fallback references.
    """
    f_star, v_star = _rows(f_star, "f_star"), _rows(v_star, "v_star")
    R_ref = np.asarray(R_ref, dtype=float)
    n = len(f_star)
    if R_ref.shape != (n, 3, 3):
        raise ValueError(f"R_ref: expected shape ({n}, 3, 3), got {R_ref.shape}")
    fn, vn = _norm(f_star), _norm(v_star)
    fu, vu = _safe_unit(f_star, fn), _safe_unit(v_star, vn)
    rx, ry, rz = R_ref[:, :, 0], R_ref[:, :, 1], R_ref[:, :, 2]
    R = np.empty((n, 3, 3))
    code = np.empty(n, dtype=np.uint8)

    zp = fn > thr.eps_force_n  # wrench intent is the primary axis (z)
    if zp.any():
        z = fu[zp]
        motion = (vn[zp] > thr.eps_speed_mps) & (np.abs(_dot(z, vu[zp])) < 1.0 - thr.eps_parallel)
        x = _reference_axis(z, np.stack([rx[zp], ry[zp], rz[zp]], axis=1), thr.eps_parallel)
        p = vu[zp][motion] - _dot(vu[zp][motion], z[motion])[:, None] * z[motion]
        x[motion] = p / _norm(p)[:, None]
        R[zp] = np.stack([x, np.cross(z, x), z], axis=2)
        code[zp] = np.where(motion, WRENCH_MOTION, WRENCH_REFERENCE)

    xp = ~zp & (vn > thr.eps_speed_mps)  # motion intent is the primary axis (x)
    if xp.any():
        x = vu[xp]
        # The wrench intent is negligible here (else z would be primary): z from the reference.
        z = _reference_axis(x, np.stack([rz[xp], ry[xp], rx[xp]], axis=1), thr.eps_parallel)
        R[xp] = np.stack([x, np.cross(z, x), z], axis=2)
        code[xp] = MOTION_REFERENCE

    none = ~zp & ~xp
    if none.any():
        x = rx[none] / _norm(rx[none])[:, None]
        z = rz[none] - _dot(rz[none], x)[:, None] * x
        z /= _norm(z)[:, None]
        R[none] = np.stack([x, np.cross(z, x), z], axis=2)
        code[none] = REFERENCE_ONLY
    return R, code


def recover_interaction_frame(f: np.ndarray, v: np.ndarray, power_source, R_ref: np.ndarray,
                              thr: FrameThresholds = FrameThresholds()) -> FrameResult:
    """The paper's IF recovery for N patches: :func:`task_intent` then :func:`build_frame`.

    ``f`` (N,3) N and ``v`` (N,3) m/s: patch signals in world axes at the TCP; ``power_source``:
    one value or (N,); ``R_ref`` (N,3,3): TCP rotations in the world (fallback references).
    """
    f_star, v_star = task_intent(f, v, power_source, thr)
    R, code = build_frame(f_star, v_star, R_ref, thr)
    return FrameResult(R, code, f_star, v_star)


def relative_to_tcp(R_world: np.ndarray, R_tcp: np.ndarray) -> np.ndarray:
    """IF rotations relative to the TCP: ``R_tcp^T R_world`` (N,3,3); both inputs in world."""
    return np.einsum("nji,njk->nik", np.asarray(R_tcp, float), np.asarray(R_world, float))


def axis_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sign-aware angle (deg, 0..180) between the rows of two arrays of unit vectors (N,3).

    Sign-aware on purpose: an IF axis carries a direction (z: where the robot pushes, so the
    reference force ``f_z`` of Table I is positive; x: the direction of motion); a frame with z
    flipped would command pulling off the surface, which an unsigned error would score as perfect.
    """
    c = np.clip(np.einsum("ni,ni->n", np.asarray(a, float), np.asarray(b, float)), -1.0, 1.0)
    return np.degrees(np.arccos(c))
