"""DTW chunk alignment: known lags, the entry rule, the consumption cap and the fallbacks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime import dtw_alignment as da
from fp_adapter.runtime.dtw_alignment import DTWWeights, align_chunk, consumption_cap, dtw_entry
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

DT = 0.02
DOWN = np.diag([1.0, -1.0, -1.0])


def curve(t: np.ndarray, rotate: bool = True, translate: bool = True) -> np.ndarray:
    """A movement with varying speed and turning: poses (N, 7) at times t (s)."""
    t = np.asarray(t, float)
    poses = np.empty((t.size, 7))
    k = 1.0 if translate else 0.0
    poses[:, 0] = 0.5 + k * (0.06 * t + 0.01 * np.sin(3 * t))
    poses[:, 1] = k * 0.03 * np.sin(1.7 * t)
    poses[:, 2] = 0.3 + k * 0.01 * t**2
    for i, ti in enumerate(t):
        ang = (0.4 * ti + 0.1 * np.sin(2 * ti)) if rotate else 0.0
        poses[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0.3, 0.2, 1.0], ang) @ DOWN)
    return poses


def case(lag: float, hist_hz: float = 200.0, t_obs: float = 1.0, n: int = 50,
         offset=(0.0, 0.0, 0.0), **kw):
    """Chunk predicted at t_obs (50 Hz, P[0] at t_obs); history up to t_obs + lag."""
    tp = t_obs + DT * np.arange(n)
    P = curve(tp, **kw)
    P[:, :3] += offset
    th = np.arange(t_obs + lag - 0.5, t_obs + lag + 1e-9, 1.0 / hist_hz)
    return tp, P, th, curve(th, **kw)


@pytest.mark.parametrize("hist_hz", [50.0, 200.0, 1000.0])
@pytest.mark.parametrize("lag", [0.0, 0.06, 0.2, 0.34])
def test_dtw_recovers_a_known_lag_within_one_step(lag, hist_hz):
    tp, P, th, H = case(lag, hist_hz)
    k, cost = dtw_entry(tp, P, th, H)
    assert abs(k - lag / DT) <= 1.0, (k, lag / DT)
    assert cost >= 0.0


@pytest.mark.parametrize("lag", [0.1, 0.3])
def test_known_lag_with_an_inconsistent_chunk_and_rotation_only(lag):
    tp, P, th, H = case(lag, offset=(0.0005, -0.0004, 0.0003))  # a 0.7 mm chunk offset
    assert abs(dtw_entry(tp, P, th, H)[0] - lag / DT) <= 1.0
    tp, P, th, H = case(lag, translate=False)  # the orientation terms alone carry the match
    assert abs(dtw_entry(tp, P, th, H)[0] - lag / DT) <= 1.0


def test_identical_sequences_have_zero_cost_at_the_matching_index():
    t = DT * np.arange(6)
    X = curve(t)
    k, cost = dtw_entry(t, X, t[:4], X[:4])  # history ends at chunk waypoint 3
    # Only the one-sided velocity at the history's end differs from the chunk's central one.
    assert k == 3 and cost < 1e-5


def test_a_static_robot_and_chunk_drop_nothing():
    t = DT * np.arange(20)
    X = np.tile(curve([0.0]), (20, 1))
    k, cost = dtw_entry(t, X, 0.005 * np.arange(100), np.tile(X[0], (100, 1)))
    assert k == 0 and cost == pytest.approx(0.0, abs=1e-7)


def brute_force(tP, P, tH, H, n_use, w):
    """Independent pure-Python reference: the recurrences written out on full matrices."""
    def feats(t, X):
        n = len(t)
        v, om = np.zeros((n, 3)), np.zeros((n, 3))
        for i in range(n):
            a, b = max(i - 1, 0), min(i + 1, n - 1)
            if b == a:
                continue
            v[i] = (X[b, :3] - X[a, :3]) / (t[b] - t[a])
            qa, qb = X[a, 3:] * [1, -1, -1, -1], X[b, 3:]
            r = np.array([qb[0] * qa[0] - qb[1:] @ qa[1:],
                          *(qb[0] * qa[1:] + qa[0] * qb[1:] + np.cross(qb[1:], qa[1:]))])
            om[i] = (2.0 if r[0] >= 0 else -2.0) * r[1:] / (t[b] - t[a])
        return v, om
    vP, oP = feats(tP[:n_use], P[:n_use])
    vH, oH = feats(tH, H)
    n, m = n_use, len(tH)
    C = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            d = min(abs(P[i, 3:] @ H[j, 3:]), 1.0)
            C[i, j] = (w[0] * np.linalg.norm(P[i, :3] - H[j, :3]) + w[1] * 2 * math.acos(d)
                       + w[2] * np.linalg.norm(vP[i] - vH[j]) + w[3] * np.linalg.norm(oP[i] - oH[j]))
    D, L = np.zeros((n, m)), np.zeros((n, m))
    D[0], L[0] = C[0], 1
    for i in range(1, n):
        D[i, 0], L[i, 0] = D[i - 1, 0] + C[i, 0], L[i - 1, 0] + 1
        for j in range(1, m):
            cands = [(D[i - 1, j - 1], L[i - 1, j - 1]), (D[i - 1, j], L[i - 1, j]),
                     (D[i, j - 1], L[i, j - 1])]
            best = cands[0]
            for c in cands[1:]:
                if c[0] < best[0]:
                    best = c
            D[i, j], L[i, j] = best[0] + C[i, j], best[1] + 1
    ratio = D[:, -1] / L[:, -1]
    return int(np.argmin(ratio)), float(ratio.min())


def test_compiled_kernel_matches_python_reference_and_brute_force():
    rng = np.random.default_rng(3)
    w = DTWWeights().as_array()
    for trial in range(5):
        lag = rng.uniform(0, 0.3)
        tp, P, th, H = case(lag, hist_hz=100.0, n=12, offset=rng.normal(0, 5e-4, 3))
        k_c, c_c = da._dtw_entry(tp, P, th, H, 12, w)
        k_p, c_p = da._dtw_entry.py_func(tp, P, th, H, 12, w)
        k_b, c_b = brute_force(tp, P, th, H, 12, w)
        assert k_c == k_p == k_b, trial
        assert c_c == pytest.approx(c_b, rel=1e-6) and c_p == pytest.approx(c_b, rel=1e-6)


def test_polynomial_acos_accuracy():
    x = np.linspace(0.0, 1.0, 20001)
    err = max(abs(da._acos01(xi) - math.acos(xi)) for xi in x)
    assert err < 3e-8
    assert da._acos01(1.2) == 0.0 and da._acos01(-0.1) == pytest.approx(math.pi / 2, abs=1e-7)


def test_entry_adds_the_alignment_time_as_whole_steps():
    tp, P, th, H = case(0.2)
    k, _ = dtw_entry(tp, P, th, H)
    for t_dtw, extra in ((0.0, 0), (1e-6, 1), (0.02, 1), (0.021, 2), (0.045, 3)):
        al = align_chunk(tp, P, th, H, t_obs=1.0, consumed=40, dt=DT, t_dtw=t_dtw)
        assert al.k_star == k and al.latency_steps == extra and al.entry == k + extra
        assert al.reason == "dtw"
    al = align_chunk(tp, P, th, H, t_obs=1.0, consumed=40, dt=DT)  # measured: tens of us
    assert al.latency_steps == 1 and 0.0 < al.t_dtw < 0.02


def test_consumption_cap_known_cases():
    t = 1.0 + DT * np.arange(30)
    assert consumption_cap(t, 1.0, 0, DT) == 0
    assert consumption_cap(t, 1.0, 7, DT) == 7
    assert consumption_cap(t + DT, 1.0, 7, DT) == 6  # a chunk whose first action is one step on
    assert consumption_cap(t + 1.0, 1.0, 7, DT) == 0  # nothing due yet: drop nothing
    assert consumption_cap(t, 1.0, 100, DT) == 29


def test_drop_never_exceeds_what_the_robot_consumed():
    rng = np.random.default_rng(0)
    for _ in range(200):
        lag = rng.uniform(0.0, 0.38)
        consumed = int(rng.integers(0, 25))
        tp, P, th, H = case(lag, offset=rng.normal(0, 1e-3, 3), n=int(rng.integers(2, 50)))
        al = align_chunk(tp, P, th, H, t_obs=1.0, consumed=consumed, dt=DT,
                         t_dtw=float(rng.uniform(0, 0.05)))
        assert al.entry <= al.cap == consumption_cap(tp, 1.0, consumed, DT)
        assert tp[al.entry] <= 1.0 + consumed * DT + 1e-9 or al.entry == 0
        assert 0 <= al.entry < len(tp)
        if al.reason == "dtw":
            assert al.entry == al.k_star + al.latency_steps


def test_a_stalled_robot_caps_a_large_lag():
    # The history says the robot moved 0.3 s along the chunk, but only 4 steps were executed.
    tp, P, th, H = case(0.3)
    al = align_chunk(tp, P, th, H, t_obs=1.0, consumed=4, dt=DT, t_dtw=1e-3)
    assert al.k_star >= 14 and al.entry == 4 and al.reason == "capped"


def test_fallbacks_for_empty_history_and_short_chunks():
    tp, P, th, H = case(0.2)
    for n_hist in (0, 1):
        al = align_chunk(tp, P, th[:n_hist], H[:n_hist], t_obs=1.0, consumed=9, dt=DT)
        assert al.reason == "no_history" and al.entry == 9 and al.k_star == -1
    al = align_chunk(tp[:3], P[:3], th, H, t_obs=1.0, consumed=12, dt=DT, t_dtw=1e-3)
    assert al.reason == "chunk_exhausted" and al.entry == 2
    al = align_chunk(tp[:3], P[:3], th[:0], H[:0], t_obs=1.0, consumed=12, dt=DT)
    assert al.reason == "no_history" and al.entry == 2
    with pytest.raises(ValueError):
        align_chunk(tp[:0], P[:0], th, H, t_obs=1.0, consumed=1, dt=DT)


def test_weights_are_validated():
    with pytest.raises(ValueError):
        DTWWeights(pos=-1.0)
    with pytest.raises(ValueError):
        DTWWeights(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        DTWWeights(pos=float("nan"))
