"""What the trial speed-ups rely on: the fast spatial helpers give the *same bits* as the
straightforward numpy versions they replaced, so a seeded closed-loop trial keeps its traces.

Issue 12, item 7: the 1 kHz loop spends most of its time in small numpy calls (``np.linalg.norm``
on a quaternion, numpy-scalar arithmetic, ``np.eye``). The replacements do the same IEEE
operations in the same order (``np.linalg.norm`` is ``sqrt(x.ravel().dot(x))``; Python floats and
numpy float64 scalars round alike), which these tests pin: element-wise on random and edge-case
inputs, and end to end on a short seeded force-policy rollout run once with the reference helpers
patched in and once with the shipped ones.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from fp_adapter import spatial
from fp_adapter.runtime import planning

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "plugins" / "checkpoints" / "local_force_push-and-flip"


# -- the reference implementations (the versions before the speed-up) ------------------------
def ref_quat_normalize(q):
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if q.shape != (4,) or not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"invalid quaternion {q!r}: need 4 finite values with non-zero norm")
    q = q / n
    return -q if q[0] < 0.0 else q


def ref_quat_to_matrix(q):
    w, x, y, z = ref_quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def ref_matrix_to_quat(R):
    R = np.asarray(R, dtype=float)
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
    return ref_quat_normalize(np.array(q))


def ref_skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def ref_rotvec_to_matrix(rv):
    rv = np.asarray(rv, dtype=float)
    th = math.sqrt(float(rv @ rv))
    K = ref_skew(rv)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / (th * th) * K @ K


def ref_right_jacobian(r):
    r = np.asarray(r, dtype=float)
    t2 = float(r @ r)
    K = ref_skew(r)
    if t2 < 1e-10:
        return np.eye(3) - 0.5 * K + (1.0 / 6.0) * K @ K
    t = math.sqrt(t2)
    return np.eye(3) - (1.0 - math.cos(t)) / t2 * K + (t - math.sin(t)) / (t2 * t) * K @ K


def ref_right_jacobian_inverse(r):
    r = np.asarray(r, dtype=float)
    t2 = float(r @ r)
    K = ref_skew(r)
    if t2 < 1e-10:
        return np.eye(3) + 0.5 * K + (1.0 / 12.0) * K @ K
    t = math.sqrt(t2)
    return np.eye(3) + 0.5 * K + (1.0 / t2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))) * K @ K


REFERENCE = {  # module attribute name -> (module, reference)
    "quat_normalize": (spatial, ref_quat_normalize),
    "quat_to_matrix": (spatial, ref_quat_to_matrix),
    "matrix_to_quat": (spatial, ref_matrix_to_quat),
    "skew": (spatial, ref_skew),
    "rotvec_to_matrix": (spatial, ref_rotvec_to_matrix),
    "right_jacobian": (planning, ref_right_jacobian),
    "right_jacobian_inverse": (planning, ref_right_jacobian_inverse),
}


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _rotations(rng, n):
    q = rng.normal(size=(n, 4))
    R = [ref_quat_to_matrix(x) for x in q]
    # every branch of Shepperd's method: traces near -1 (rotations by ~pi about each axis)
    for axis in np.eye(3):
        for ang in (math.pi, math.pi - 1e-7, math.pi - 0.3, 2.5):
            R.append(ref_rotvec_to_matrix(axis * ang))
            R.append(ref_rotvec_to_matrix((axis + 1e-3 * rng.normal(size=3)) * ang))
    R.append(np.eye(3))
    return R


# -- element-wise ------------------------------------------------------------------------------
def test_quaternion_helpers_are_bitwise_the_reference():
    rng = np.random.default_rng(7)
    quats = list(rng.normal(size=(3000, 4))) + [np.array([1e-6, 0, 0, 0]), np.array([-1.0, 0, 0, 0]),
                                                np.array([0.0, 0, 0, -2.0]), [1, 0, 0, 0]]
    big = rng.normal(size=(50, 8))
    quats += [big[i, ::2] for i in range(50)]  # non-contiguous views
    for q in quats:
        assert _same(spatial.quat_normalize(q), ref_quat_normalize(q))
        assert _same(spatial.quat_to_matrix(q), ref_quat_to_matrix(q))
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 1, 0, 0], [1.0, 0.0, 0.0], np.ones((2, 2))):
        with pytest.raises(ValueError):
            spatial.quat_normalize(bad)
        with pytest.raises(ValueError):
            ref_quat_normalize(bad)


def test_rotation_helpers_are_bitwise_the_reference():
    rng = np.random.default_rng(11)
    for R in _rotations(rng, 2000):
        assert _same(spatial.matrix_to_quat(R), ref_matrix_to_quat(R))
        assert _same(spatial.matrix_to_quat(np.asfortranarray(R)), ref_matrix_to_quat(R))
        T = np.eye(4)
        T[:3, :3] = R  # a homogeneous transform: the rotation is its top-left block
        assert _same(spatial.matrix_to_quat(T), ref_matrix_to_quat(T))
    vs = list(rng.normal(size=(2000, 3)) * rng.choice([1e-9, 1e-5, 1e-2, 1.0, 3.0], (2000, 1)))
    vs += [np.zeros(3), np.full(3, 1e-12), np.array([math.pi, 0, 0])]
    for v in vs:
        assert _same(spatial.skew(v), ref_skew(v))
        assert _same(spatial.skew(list(v)), ref_skew(list(v)))
        assert _same(spatial.rotvec_to_matrix(v), ref_rotvec_to_matrix(v))
        assert _same(planning.right_jacobian(v), ref_right_jacobian(v))
        if np.linalg.norm(v) < 3.0:
            assert _same(planning.right_jacobian_inverse(v), ref_right_jacobian_inverse(v))


# -- end to end ---------------------------------------------------------------------------------
def _patched(monkeypatch) -> int:
    """Put the reference helpers into every loaded fp_adapter / sims module that imported the
    shipped ones (``from fp_adapter.spatial import ...`` binds at import time)."""
    n = 0
    shipped = {name: getattr(mod, name) for name, (mod, _) in REFERENCE.items()}
    for modname, mod in list(sys.modules.items()):
        if mod is None or not modname.startswith((
                "fp_adapter", "fp_adapter_sims", "fp_adapter_plugins")):
            continue
        for name, fn in shipped.items():
            if getattr(mod, name, None) is fn:
                monkeypatch.setattr(mod, name, REFERENCE[name][1])
                n += 1
    return n


@pytest.fixture(scope="module")
def worker():
    """The issue's reference trial (push-and-flip, vision-global + the shipped local force
    policy, injected latencies, seed 20000) through the evaluation worker, cut to 0.6 s."""
    from fp_adapter.evaluation.eval_runs import EvalSpec, _Worker

    spec = EvalSpec(task="push-and-flip", policy="vision-global", method="force-policy",
                    local=str(CKPT), trials=1, seed=20000, latency_s=0.1, local_latency_s=0.005,
                    max_seconds=0.6)
    w = _Worker(spec)
    yield w
    w.close()


@pytest.mark.slow  # ~25 s: builds an evaluation worker (the local policy, the env)
def test_seeded_trial_trace_is_bitwise_the_reference_helpers_trace(worker, monkeypatch):
    fast = worker.run(20000)
    with monkeypatch.context() as m:
        assert _patched(m) > 0
        assert spatial.quat_normalize is ref_quat_normalize
        ref = worker.run(20000)
    assert fast.sim_s == ref.sim_s == 0.6
    assert fast.scheduler == ref.scheduler
    assert fast.local == ref.local and fast.local["calls"] > 20
    ft, rt = fast.trace, ref.trace
    assert ft["t"].shape[0] == rt["t"].shape[0] == 30
    for key in ("t", "wrench", "tcp_pose", "authority"):
        assert _same(ft[key], rt[key]), key
