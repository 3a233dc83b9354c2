"""Spatial maths: rotations, quaternions, poses, twists and wrenches.

Conventions (see ``shared/DESIGN.md``; they hold everywhere inside fp_adapter):

* **Quaternions are scalar-first** ``[w, x, y, z]`` (the Flexiv RDK and SAPIEN order), unit norm.
  PyBullet and pinocchio's ``coeffs()`` use ``[x, y, z, w]``: convert only at those boundaries with
  :func:`quat_from_xyzw` / :func:`quat_to_xyzw`.
* A **pose** is ``(p, R)``: position in metres and a 3x3 rotation matrix, both of a frame expressed in
  a parent frame (the world unless a name says otherwise). ``pose7`` arrays are ``[x, y, z, qw, qx,
  qy, qz]``.
* A **twist** is ``[v, w]`` (m/s, rad/s) and a **wrench** ``[f, m]`` (N, N*m); linear part first.
  A wrench is what the robot applies to the environment, with its moment about the TCP, in world
  axes, unless a name says otherwise.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "quat_normalize",
    "quat_to_matrix",
    "matrix_to_quat",
    "row_dots",
    "continuous_signs",
    "unit_quats",
    "quat_to_matrix_rows",
    "unit_quats_to_matrices",
    "quats_to_matrices",
    "matrices_to_rot6d",
    "rot6d_to_matrices",
    "quat_slerp_rows",
    "rotation_slerp",
    "matrix_to_quat_rows",
    "quat_from_xyzw",
    "quat_to_xyzw",
    "quat_multiply",
    "quat_multiply_rows",
    "quat_conjugate",
    "axis_angle_to_matrix",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "rotation_error",
    "rotation_angle",
    "skew",
    "cross3",
    "pose7_from",
    "pose7_split",
    "shift_wrench",
    "rotate6",
    "frame_with_z",
]

_I3 = np.eye(3)
_I3.setflags(write=False)  # a shared constant: every use builds a new array from it


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Return ``q`` (``[w, x, y, z]``) scaled to unit norm with ``w >= 0``.

    Raises ``ValueError`` for a zero or non-finite quaternion: a silent identity would hide a bug.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"invalid quaternion {q!r}: need 4 finite values with non-zero norm")
    return np.array(_unit_quat(q))


def _unit_quat(q: np.ndarray) -> tuple[float, float, float, float]:
    """The components of ``q`` (a float64 (4,) array) divided by its norm, negated if ``w < 0``:
    what ``quat_normalize`` returns, as Python floats (the same IEEE divisions and negations,
    without numpy's per-call overhead; the norm is ``np.linalg.norm``'s own ravel, dot and
    sqrt, so the same bits)."""
    flat = q.ravel(order="K")
    n = math.sqrt(flat.dot(flat))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"invalid quaternion {q!r}: need 4 finite values with non-zero norm")
    w, x, y, z = q.tolist()  # (flat is in memory order: reversed for a negative stride)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (-w, -x, -y, -z) if w < 0.0 else (w, x, y, z)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``[w, x, y, z]`` (normalised first)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (4,):
        quat_normalize(q)  # raises, naming the value
    w, x, y, z = _unit_quat(q)  # Python floats: the same IEEE arithmetic, faster
    return np.array((  # one flat array, reshaped: the same values as nested lists, faster
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )).reshape(3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (``w >= 0``) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return _matrix_to_quat_indexed(R)
    # Python floats instead of numpy scalars: the same IEEE arithmetic, several times faster.
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return np.array(_unit_quat(np.array(q)))


def _matrix_to_quat_indexed(R: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_quat` by element indexing (any array whose ``[:3, :3]`` is the rotation)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def row_dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[a[i] @ b[i] for i in range(N)]`` of two (N, K) float64 arrays in one call: numpy's
    matmul takes each stacked (1, K) @ (K, 1) product through the same dot routine as the 1-D
    ``a[i] @ b[i]`` (BLAS ddot on the same rows), so the same bits, without the Python loop."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def continuous_signs(q: np.ndarray) -> np.ndarray:
    """Negate rows of the quaternions ``q`` (N, 4) in place so that each has a non-negative dot
    product with the row before it, and return ``q``: what
    ``for i in range(1, N): if q[i] @ q[i - 1] < 0: q[i] = -q[i]`` does, with the dots of the
    rows as given taken in one call (:func:`row_dots`; negating a row negates its dot exactly,
    so each test sees the same value)."""
    if q.shape[0] < 2:
        return q
    flip, s = [], 1.0
    for i, d in enumerate(row_dots(q[1:], q[:-1]).tolist(), start=1):
        s = -1.0 if s * d < 0.0 else 1.0
        if s < 0.0:
            flip.append(i)
    if flip:
        q[flip] = -q[flip]
    return q


def unit_quats(q: np.ndarray) -> np.ndarray:
    """``[quat_normalize(r) for r in q]`` of (N, 4) quaternions as one (N, 4) array: the same
    per-row norm (:func:`row_dots`), divisions and negations. Raises ``ValueError`` as
    :func:`quat_normalize` does."""
    q = np.asarray(q, dtype=float)
    n = np.sqrt(row_dots(q, q))
    if not (np.isfinite(n).all() and (n >= 1e-12).all()):
        for r in q:
            quat_normalize(r)  # raises, naming the quaternion
    u = q / n[:, None]
    return np.where(u[:, :1] < 0.0, -u, u)


def quat_to_matrix_rows(q: np.ndarray) -> np.ndarray:
    """``np.array([quat_to_matrix(r) for r in q])`` of (N, 4) quaternions: (N, 3, 3), the same
    arithmetic element by element."""
    return unit_quats_to_matrices(unit_quats(q))


def unit_quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions ``[w, x, y, z]`` -> (N, 3, 3) rotation matrices (no
    normalisation)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) or (4,) quaternions ``[w, x, y, z]`` of any non-zero norm -> (N, 3, 3) rotation
    matrices: each row divided by its ``np.linalg.norm``, then :func:`unit_quats_to_matrices`.
    (:func:`quat_to_matrix_rows` instead reproduces :func:`quat_to_matrix` row by row, to the
    bit, for the 1 kHz paths that mix the two.)"""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return unit_quats_to_matrices(q / np.linalg.norm(q, axis=1, keepdims=True))


def matrices_to_rot6d(R: np.ndarray) -> np.ndarray:
    """Continuous 6D rotation representation (Zhou et al. 2019) of rotations (..., 3, 3): the
    first two columns ``[R[..., :, 0], R[..., :, 1]]`` (..., 6)."""
    R = np.asarray(R, dtype=float)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrices(r6: np.ndarray) -> np.ndarray:
    """(..., 6) ``[x; y]`` column pairs -> (..., 3, 3) rotations by Gram-Schmidt (columns x, y,
    z); the numpy twin of :func:`fp_adapter.learning.local_network.rot6d_to_matrix` (torch, for
    training)."""
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-8)
    a2 = a2 - (b1 * a2).sum(axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-8)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def quat_slerp_rows(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Slerp of unit quaternion pairs ``a[i]`` -> ``b[i]`` (N, 4, ``[w, x, y, z]``) at fractions
    ``s`` (N,) in [0, 1], renormalised (N, 4). No sign flip: give sign-continuous pairs for the
    short way; nearly equal pairs are interpolated linearly."""
    c = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
    th = np.arccos(c)
    sn = np.sin(th)
    lin = sn < 1e-9
    sn = np.where(lin, 1.0, sn)
    wa = np.where(lin, 1.0 - s, np.sin((1.0 - s) * th) / sn)
    wb = np.where(lin, s, np.sin(s * th) / sn)
    out = wa[:, None] * a + wb[:, None] * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def rotation_slerp(R0: np.ndarray, R1: np.ndarray, frac: float) -> np.ndarray:
    """Rotation ``frac`` (clipped to 0..1) of the way from ``R0`` to ``R1`` along the geodesic
    (rotation matrices, same parent frame)."""
    return R0 @ rotvec_to_matrix(min(max(frac, 0.0), 1.0) * matrix_to_rotvec(R0.T @ R1))


def matrix_to_quat_rows(R: np.ndarray) -> np.ndarray:
    """``np.array([matrix_to_quat(r) for r in R])`` of (N, 3, 3) rotations: each row takes the
    branch of Shepperd's method it takes there, with the same arithmetic element by element and
    the same normalisation (:func:`unit_quats`)."""
    R = np.asarray(R, dtype=float)
    q = np.empty((R.shape[0], 4))
    r00, r01, r02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    r10, r11, r12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    r20, r21, r22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    tr = r00 + r11 + r22
    b0 = tr > 0.0
    b1 = ~b0 & (r00 > r11) & (r00 > r22)
    b2 = ~b0 & ~b1 & (r11 > r22)
    b3 = ~(b0 | b1 | b2)
    if b0.any():
        s = 2.0 * np.sqrt(tr[b0] + 1.0)
        q[b0] = np.stack([0.25 * s, (r21[b0] - r12[b0]) / s, (r02[b0] - r20[b0]) / s,
                          (r10[b0] - r01[b0]) / s], axis=1)
    if b1.any():
        s = 2.0 * np.sqrt(1.0 + r00[b1] - r11[b1] - r22[b1])
        q[b1] = np.stack([(r21[b1] - r12[b1]) / s, 0.25 * s, (r01[b1] + r10[b1]) / s,
                          (r02[b1] + r20[b1]) / s], axis=1)
    if b2.any():
        s = 2.0 * np.sqrt(1.0 + r11[b2] - r00[b2] - r22[b2])
        q[b2] = np.stack([(r02[b2] - r20[b2]) / s, (r01[b2] + r10[b2]) / s, 0.25 * s,
                          (r12[b2] + r21[b2]) / s], axis=1)
    if b3.any():
        s = 2.0 * np.sqrt(1.0 + r22[b3] - r00[b3] - r11[b3])
        q[b3] = np.stack([(r10[b3] - r01[b3]) / s, (r02[b3] + r20[b3]) / s,
                          (r12[b3] + r21[b3]) / s, 0.25 * s], axis=1)
    return unit_quats(q)


def quat_from_xyzw(q_xyzw) -> np.ndarray:
    """Boundary conversion: PyBullet / pinocchio ``[x, y, z, w]`` -> library ``[w, x, y, z]``."""
    x, y, z, w = q_xyzw
    return quat_normalize(np.array([w, x, y, z], dtype=float))


def quat_to_xyzw(q_wxyz) -> list[float]:
    """Boundary conversion: library ``[w, x, y, z]`` -> PyBullet / pinocchio ``[x, y, z, w]``."""
    w, x, y, z = quat_normalize(q_wxyz)
    return [float(x), float(y), float(z), float(w)]


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``[w, x, y, z]`` quaternions (rotation ``b`` then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_multiply_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``quat_multiply(a, b[i])`` for every row of ``b`` (N, 4): the same products and sums, in
    the same order, element by element (so the same bits), without a Python loop."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    out = np.empty((b.shape[0], 4))
    out[:, 0] = aw * bw - ax * bx - ay * by - az * bz
    out[:, 1] = aw * bx + ax * bw + ay * bz - az * by
    out[:, 2] = aw * by - ax * bz + ay * bw + az * bx
    out[:, 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion ``[w, x, y, z]``."""
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


def skew(v: np.ndarray) -> np.ndarray:
    """3x3 matrix ``[v]x`` with ``skew(a) @ b == cross(a, b)``."""
    if isinstance(v, np.ndarray) and v.shape == (3,) and v.dtype == np.float64:
        a, b, c = v.tolist()  # the 1 kHz path: Python floats, one flat array (same values)
        return np.array((0.0, -c, b, c, 0.0, -a, -b, a, 0.0)).reshape(3, 3)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def cross3(a, b) -> np.ndarray:
    """Cross product of two 3-vectors; ~20x faster than ``np.cross`` for this size."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def axis_angle_to_matrix(axis, angle: float) -> np.ndarray:
    """Rotation of ``angle`` radians about ``axis`` (normalised; must be non-zero)."""
    axis = np.asarray(axis, dtype=float)
    n = float(np.linalg.norm(axis))
    if n < 1e-12:
        raise ValueError("rotation axis must be non-zero")
    return rotvec_to_matrix(axis / n * angle)


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (axis * angle, rad) -> rotation matrix; exact near zero."""
    rv = np.asarray(rv, dtype=float)
    th = math.sqrt(float(rv @ rv))
    K = skew(rv)
    if th < 1e-8:
        return _I3 + K + 0.5 * K @ K
    return _I3 + math.sin(th) / th * K + (1.0 - math.cos(th)) / (th * th) * K @ K


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> rotation vector (rad), robust at 0 and at pi."""
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5))
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * w
    if math.pi - th < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-12))
        axis /= np.linalg.norm(axis)
        if axis @ w < 0.0:
            axis = -axis
        return axis * th
    return w * (th / (2.0 * math.sin(th)))


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (world axes, rad) that turns ``R`` into ``R_target``: ``log(Rt R^T)``."""
    return matrix_to_rotvec(R_target @ R.T)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, in radians (0..pi)."""
    c = (np.trace(R_a.T @ R_b) - 1.0) * 0.5
    return math.acos(max(-1.0, min(1.0, float(c))))


def pose7_from(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``[x, y, z, qw, qx, qy, qz]`` from a position (m) and a rotation matrix."""
    return np.concatenate([np.asarray(p, dtype=float), matrix_to_quat(R)])


def pose7_split(pose7) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose7_from`: position (m) and rotation matrix."""
    pose7 = np.asarray(pose7, dtype=float)
    if pose7.shape != (7,):
        raise ValueError(f"pose must be [x, y, z, qw, qx, qy, qz], got shape {pose7.shape}")
    return pose7[:3].copy(), quat_to_matrix(pose7[3:])


def shift_wrench(wrench: np.ndarray, from_point: np.ndarray, to_point: np.ndarray) -> np.ndarray:
    """Move the reference point of a wrench ``[f, m]`` (same axes): ``m' = m + (a - b) x f``.

    ``from_point`` is the point the moment is currently about, ``to_point`` the new one; both in the
    wrench's axes and metres.
    """
    f = wrench[:3]
    return np.concatenate([f, wrench[3:] + cross3(np.asarray(from_point) - to_point, f)])


def rotate6(R: np.ndarray, x6: np.ndarray) -> np.ndarray:
    """Rotate both halves of a twist or wrench: ``[R a, R b]`` (reference point unchanged)."""
    return np.concatenate([R @ x6[:3], R @ x6[3:]])


def frame_with_z(z_axis, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Right-handed rotation whose z column is ``z_axis``; x from ``x_hint`` projected off z.

    Falls back to another hint when ``x_hint`` is (nearly) parallel to ``z_axis``.
    """
    z = np.asarray(z_axis, dtype=float)
    nz = float(np.linalg.norm(z))
    if nz < 1e-12:
        raise ValueError("z axis must be non-zero")
    z = z / nz
    for hint in (np.asarray(x_hint, dtype=float), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        x = hint - (hint @ z) * z
        nx = float(np.linalg.norm(x))
        if nx > 1e-6:
            x /= nx
            return np.column_stack([x, cross3(z, x), z])
    raise AssertionError("unreachable: two orthogonal hints cannot both be parallel to z")
