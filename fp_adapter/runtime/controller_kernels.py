"""Compiled (numba) kernels of the hybrid controller: small linear algebra without BLAS calls,
rotations, and the bounded reference (``fp_adapter.runtime.hybrid_controller``'s module docstring gives
the law; the layouts of the packed arrays ``P``, ``G``, ``Z`` are documented there).

Every function here is ``@njit(cache=True)``; ``f.py_func`` is the pure-Python original.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__: list[str] = []


@njit(cache=True)
def _mv(A, x):  # pragma: no cover - compiled
    """A @ x with loops: numba's ``@`` calls BLAS, whose per-call cost dominates at this size."""
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        s = 0.0
        for j in range(A.shape[1]):
            s += A[i, j] * x[j]
        out[i] = s
    return out


@njit(cache=True)
def _mtv(A, x):  # pragma: no cover - compiled
    """A.T @ x with loops."""
    out = np.zeros(A.shape[1])
    for j in range(A.shape[0]):
        xj = x[j]
        for i in range(A.shape[1]):
            out[i] += A[j, i] * xj
    return out


@njit(cache=True)
def _mm3(A, B):  # pragma: no cover - compiled
    """A @ B for 3x3 matrices with loops (no BLAS call)."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True)
def _mmt3(A, B):  # pragma: no cover - compiled
    """A @ B.T for 3x3 matrices with loops."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[j, 0] + A[i, 1] * B[j, 1] + A[i, 2] * B[j, 2]
    return out


@njit(cache=True)
def _clip_norm3(x, limit):  # pragma: no cover - compiled
    """Scale the 3-vector ``x`` in place so that its norm is at most ``limit``."""
    n = np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    if n > limit:
        f = limit / n
        for i in range(3):
            x[i] *= f


@njit(cache=True)
def _ref_accel(e, ev, vd, ad, v, vset, vmax, amax, kp, kv, brake, dt, out):  # pragma: no cover
    """Acceleration of one 3-D block of the bounded reference (module docstring), into ``out``.

    ``e`` = reference - target (m or rad), ``ev`` = reference velocity - target velocity, ``vd`` /
    ``ad`` the target's velocity and acceleration, ``v`` the reference velocity; limits are norms:
    ``vset`` of the speed target (the governed limit), ``vmax`` of the next tick's velocity
    ``v + out * dt``. Scalar code: no arrays are allocated."""
    n = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    ab = brake * amax
    lin = ab / (kp * kp)
    sp = kp * n if n <= lin else np.sqrt(2.0 * ab * (n - 0.5 * lin))
    g = sp / n if n > 0.0 else 0.0
    v0, v1, v2 = vd[0] - g * e[0], vd[1] - g * e[1], vd[2] - g * e[2]  # speed target
    nv = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if nv > vset:
        f = vset / nv
        v0, v1, v2 = v0 * f, v1 * f, v2 * f
    a0 = ad[0] + kv * (v0 - vd[0] - ev[0])
    a1 = ad[1] + kv * (v1 - vd[1] - ev[1])
    a2 = ad[2] + kv * (v2 - vd[2] - ev[2])
    na = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if na > amax:
        f = amax / na
        a0, a1, a2 = a0 * f, a1 * f, a2 * f
    n0, n1, n2 = v[0] + a0 * dt, v[1] + a1 * dt, v[2] + a2 * dt  # next tick's velocity
    nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if nn > vmax:
        f = vmax / nn
        out[0], out[1], out[2] = (n0 * f - v[0]) / dt, (n1 * f - v[1]) / dt, (n2 * f - v[2]) / dt
    else:
        out[0], out[1], out[2] = a0, a1, a2


@njit(cache=True)
def _reference_step(p, R, xi, dq, P, G, Z):  # pragma: no cover - compiled
    """Advance the bounded reference (Z[24:48]) one tick towards the command target in P.

    The acceleration chosen on the previous tick is integrated over the tick; then force axes are
    put back on the measured pose ``(p, R)`` and twist ``xi`` and the next acceleration is chosen,
    its speed target scaled down by the joint speed governor (joint velocities ``dq``).
    An unlive reference (Z[48] == 0) starts at the measured pose and (speed-clipped) twist."""
    dt = G[64]
    gov = 1.0  # 1 below the onset, falling linearly to 0 at a joint's velocity limit
    for i in range(7):
        lim = G[49 + i]
        gov = min(gov, (lim - abs(dq[i])) / ((1.0 - G[56]) * lim))
    gov = max(gov, 0.0)
    pr = Z[24:27]
    Rr = Z[27:36].reshape(3, 3)
    vr = Z[36:42]
    ar = Z[42:48]
    if Z[48] < 0.5:
        pr[:] = p
        Rr[:, :] = R
        for i in range(6):
            vr[i] = xi[i]
            ar[i] = 0.0
        _clip_norm3(vr[0:3], G[58])
        _clip_norm3(vr[3:6], G[59])
        Z[48] = 1.0
    else:
        for i in range(3):
            pr[i] += (vr[i] + 0.5 * ar[i] * dt) * dt
        w = np.empty(3)
        for i in range(3):
            w[i] = (vr[3 + i] + 0.5 * ar[3 + i] * dt) * dt
        Rr[:, :] = _mm3(_rotvec_matrix(w), Rr)
        for i in range(6):
            vr[i] += ar[i] * dt
    T = P[36:72].reshape(6, 6)
    S = P[72:78]
    if S[0] + S[1] + S[2] > 0.5:  # force axes follow the measurement: x_r += R_F S R_F^T (x - x_r)
        dpos = _mtv(T[0:3, 0:3], p - pr)
        dvel = _mtv(T[0:3, 0:3], xi[0:3] - vr[0:3])
        for i in range(3):
            dpos[i] *= S[i]
            dvel[i] *= S[i]
        pr += _mv(T[0:3, 0:3], dpos)
        vr[0:3] += _mv(T[0:3, 0:3], dvel)
    if S[3] + S[4] + S[5] > 0.5:
        drot = _mtv(T[0:3, 0:3], _rotvec(_mmt3(R, Rr)))
        dvel = _mtv(T[0:3, 0:3], xi[3:6] - vr[3:6])
        for i in range(3):
            drot[i] *= S[3 + i]
            dvel[i] *= S[3 + i]
        Rr[:, :] = _mm3(_rotvec_matrix(_mv(T[0:3, 0:3], drot)), Rr)
        vr[3:6] += _mv(T[0:3, 0:3], dvel)
    Rd = P[3:12].reshape(3, 3)
    e = np.empty(6)
    e[0:3] = pr - P[0:3]
    e[3:6] = _rotvec(_mmt3(Rr, Rd))
    ev = vr - P[12:18]
    for blk in range(2):
        o = 3 * blk
        # The governor scales the speed target; the hard clip of the next velocity stays v_max.
        _ref_accel(e[o:o + 3], ev[o:o + 3], P[12 + o:15 + o], P[18 + o:21 + o], vr[o:o + 3],
                   gov * G[58 + blk], G[58 + blk], G[60 + blk], G[62], G[63], G[65], dt,
                   ar[o:o + 3])
    # None of it along force axes: a_r -= R_F S R_F^T a_r, per block.
    for blk in range(2):
        o = 3 * blk
        if S[o] + S[o + 1] + S[o + 2] > 0.5:
            aF = _mtv(T[0:3, 0:3], ar[o:o + 3])
            for i in range(3):
                aF[i] *= S[o + i]
            ar[o:o + 3] -= _mv(T[0:3, 0:3], aF)


@njit(cache=True)
def _spd_inverse(A):  # pragma: no cover - compiled
    """Inverse of a symmetric positive-definite matrix by Cholesky (no LAPACK round trip)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(max(s, 1e-12))
            else:
                L[i, j] = s / L[j, j]
    Li = np.zeros((n, n))  # L^-1, lower triangular
    for i in range(n):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    out = np.zeros((n, n))  # Li^T Li
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(j, n):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
            out[j, i] = s
    return out


@njit(cache=True)
def _rotvec(Rm):  # pragma: no cover - compiled
    """Rotation vector of a rotation matrix; mirrors ``spatial.matrix_to_rotvec``."""
    c = min(1.0, max(-1.0, (Rm[0, 0] + Rm[1, 1] + Rm[2, 2] - 1.0) * 0.5))
    th = np.arccos(c)
    w = np.array([Rm[2, 1] - Rm[1, 2], Rm[0, 2] - Rm[2, 0], Rm[1, 0] - Rm[0, 1]])
    if th < 1e-6:
        return 0.5 * w
    if np.pi - th < 1e-4:
        k = 0
        for i in range(1, 3):
            if Rm[i, i] > Rm[k, k]:
                k = i
        axis = 0.5 * (Rm[:, k] + np.eye(3)[:, k]) / np.sqrt(max(0.5 * (Rm[k, k] + 1.0), 1e-12))
        axis = axis / np.sqrt(axis @ axis)
        if axis @ w < 0.0:
            axis = -axis
        return axis * th
    return w * (th / (2.0 * np.sin(th)))


@njit(cache=True)
def _rotvec_matrix(r):  # pragma: no cover - compiled
    """Rotation matrix of a rotation vector (Rodrigues); mirrors ``spatial.rotvec_to_matrix``."""
    t2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if t2 < 1e-16:
        a, b = 1.0, 0.5  # sin(t)/t and (1 - cos t)/t^2 near 0
    else:
        t = np.sqrt(t2)
        a, b = np.sin(t) / t, (1.0 - np.cos(t)) / t2
    out = np.empty((3, 3))
    out[0, 0] = 1.0 - b * (r[1] * r[1] + r[2] * r[2])
    out[1, 1] = 1.0 - b * (r[0] * r[0] + r[2] * r[2])
    out[2, 2] = 1.0 - b * (r[0] * r[0] + r[1] * r[1])
    out[0, 1] = -a * r[2] + b * r[0] * r[1]
    out[1, 0] = a * r[2] + b * r[0] * r[1]
    out[0, 2] = a * r[1] + b * r[0] * r[2]
    out[2, 0] = -a * r[1] + b * r[0] * r[2]
    out[1, 2] = -a * r[0] + b * r[1] * r[2]
    out[2, 1] = a * r[0] + b * r[1] * r[2]
    return out
