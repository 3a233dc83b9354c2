"""The five IF-recovery methods behind one signature, on synthetic patches with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.frames.frame_baselines import (
    FRAME_RECOVERY,
    FrameParams,
    PatchSignals,
    _chordal_mean,
    recover_frames,
    super_fibonacci_quaternions,
)
from fp_adapter.frames.interaction_frame import (
    DISSIPATIVE,
    FUSED,
    OPTIMISED,
    REFERENCE_ONLY,
    STRUCTURAL,
    axis_angle_deg,
)
from fp_adapter.methods import FRAME_METHODS
from fp_adapter.spatial import quat_to_matrix, quats_to_matrices


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return quats_to_matrices(rng.normal(size=(1, 4)))[0]


def signals(f_samples, v_samples, R_tcp, source=STRUCTURAL) -> PatchSignals:
    """One or more patches from per-sample forces (N) and velocities (m/s), (P, n, 3)."""
    fs, vs = np.asarray(f_samples, float), np.asarray(v_samples, float)
    p = len(fs)
    return PatchSignals(f=fs.mean(axis=1), m=np.zeros((p, 3)), v=vs.mean(axis=1),
                        w=np.zeros((p, 3)), R_tcp=np.broadcast_to(R_tcp, (p, 3, 3)),
                        power_source=source, f_samples=fs, v_samples=vs)


def z_error(R: np.ndarray, z: np.ndarray) -> float:
    return float(axis_angle_deg(R[:, :, 2], np.broadcast_to(z, (len(R), 3)))[0])


@pytest.fixture
def geometry():
    rng = np.random.default_rng(11)
    G = random_rotation(rng)
    return G[:, 2], G[:, 0], G[:, 1], random_rotation(rng), rng


def test_methods_share_one_signature_and_are_the_papers_five():
    assert tuple(FRAME_RECOVERY) == FRAME_METHODS == ("adaptive", "wrench", "twist", "power",
                                                      "analytic")
    with pytest.raises(ValueError, match="unknown frame-recovery method"):
        recover_frames("vlm", signals(np.ones((1, 1, 3)), np.ones((1, 1, 3)), np.eye(3)))


def test_coulomb_sliding_orders_the_methods_as_the_paper_explains(geometry):
    """Scraping with Coulomb friction mu = 0.4 over a patch of 20 samples (normal force and speed
    wobbling): twist-only (and adaptive with a dissipative prior) is exact, wrench-only tilts by
    atan(mu), analytic fusion lands strictly in between."""
    n, s, _, R_tcp, rng = geometry
    mu, k = 0.4, np.arange(20)
    F = 40.0 + 2.0 * np.sin(k / 3.0)
    V = 0.02 + 0.003 * np.cos(k / 4.0)
    fs = (F[:, None] * (n + mu * s))[None]
    vs = (V[:, None] * s)[None]
    tilt = math.degrees(math.atan(mu))
    sig = signals(fs, vs, R_tcp, DISSIPATIVE)
    assert z_error(recover_frames("adaptive", sig).R, n) < 1e-4
    assert z_error(recover_frames("twist", sig).R, n) < 1e-4
    assert z_error(recover_frames("wrench", sig).R, n) == pytest.approx(tilt, abs=1e-6)
    ana = recover_frames("analytic", sig)
    assert 1.0 < z_error(ana.R, n) < tilt - 1.0 and ana.construction[0] == FUSED


def test_adaptive_uses_each_patchs_own_power_source(geometry):
    n, s, _, R_tcp, _ = geometry
    f = 30.0 * n + 12.0 * s
    fs = np.stack([f[None], f[None]])
    vs = np.stack([(0.02 * s)[None]] * 2)
    sig = PatchSignals(f=fs[:, 0], m=np.zeros((2, 3)), v=vs[:, 0], w=np.zeros((2, 3)),
                       R_tcp=np.stack([R_tcp, R_tcp]), power_source=[DISSIPATIVE, STRUCTURAL],
                       f_samples=fs, v_samples=vs)
    est = recover_frames("adaptive", sig)
    assert z_error(est.R[:1], n) < 1e-4
    assert z_error(est.R[1:], n) == pytest.approx(math.degrees(math.atan(12.0 / 30.0)), abs=1e-6)
    assert est.power_source.tolist() == [DISSIPATIVE, STRUCTURAL]
    assert recover_frames("wrench", sig).power_source.tolist() == [STRUCTURAL] * 2
    assert recover_frames("twist", sig).power_source.tolist() == [DISSIPATIVE] * 2
    assert recover_frames("power", sig).power_source.tolist() == ["none"] * 2


def test_power_based_finds_the_normal_when_the_motion_spans_the_plane(geometry):
    """Frictionless sliding in changing directions: J(R) = 0 only if one axis is the normal
    (any other axis would couple with some motion direction), so the optimum's z is n."""
    n, s, lat, R_tcp, _ = geometry
    ang = np.linspace(0.0, math.pi, 24)
    vs = 0.03 * (np.cos(ang)[:, None] * s + np.sin(ang)[:, None] * lat)
    fs = (20.0 + 3.0 * np.sin(ang))[:, None] * n
    est = recover_frames("power", signals(fs[None], vs[None], R_tcp))
    assert z_error(est.R, n) < 0.5 and est.construction[0] == OPTIMISED
    assert np.allclose(est.R[0].T @ est.R[0], np.eye(3)) and np.linalg.det(est.R[0]) > 0.999


def test_power_based_is_degenerate_for_collinear_force_and_motion(geometry):
    """The paper's warning: pushing along the motion, sum_i (r_i . a)^4 is least with the axis a
    on the frame's diagonal, so every axis sits arccos(1/sqrt(3)) = 54.7 deg from the push."""
    n, _, _, R_tcp, _ = geometry
    est = recover_frames("power", signals((8.0 * n)[None, None], (0.04 * n)[None, None], R_tcp))
    assert z_error(est.R, n) == pytest.approx(math.degrees(math.acos(1 / math.sqrt(3))), abs=0.5)


def test_chordal_mean_of_equal_rotations_is_that_rotation_and_weights_pull():
    rng = np.random.default_rng(4)
    R = random_rotation(rng)
    same = np.broadcast_to(R, (1, 3, 3, 3)).copy()
    assert np.allclose(_chordal_mean(same, np.array([[1.0, 2.0, 0.5]])), R)
    Rz = quats_to_matrices(np.array([[math.cos(0.25), 0, 0, math.sin(0.25)]]))[0]  # 30 deg
    pair = np.stack([np.eye(3), Rz])[None]
    mid = _chordal_mean(pair, np.array([[1.0, 1.0]]))[0]
    assert math.degrees(math.acos((np.trace(mid) - 1) / 2)) == pytest.approx(14.3239, abs=1e-3)
    heavy = _chordal_mean(pair, np.array([[1.0, 9.0]]))[0]
    assert np.trace(heavy @ Rz.T) > np.trace(mid @ Rz.T)  # closer to the heavier one


@pytest.mark.parametrize("method", FRAME_METHODS)
def test_zero_signals_give_the_tcp_frame_for_every_method(method, geometry):
    *_, R_tcp, _ = geometry
    est = recover_frames(method, signals(np.zeros((1, 5, 3)), np.zeros((1, 5, 3)), R_tcp))
    assert np.allclose(est.R[0], R_tcp, atol=1e-9) and est.construction[0] == REFERENCE_ONLY


@pytest.mark.parametrize("method", FRAME_METHODS)
def test_rotating_the_scene_rotates_every_methods_frame(method):
    """Equivariance; exact for the closed-form methods, within the grid search's tolerance
    (well-determined patches: motion spanning the plane, friction, compliant sink) for power."""
    rng = np.random.default_rng(5)
    patches = []
    for _ in range(6):
        G = random_rotation(rng)
        n, s, lat = G[:, 2], G[:, 0], G[:, 1]
        ang = np.linspace(0.0, 2.0, 12) + rng.uniform(0, 3)
        dirs = np.cos(ang)[:, None] * s + np.sin(ang)[:, None] * lat
        F = 10.0 + 30.0 * rng.random()
        fs = F * (n + 0.3 * dirs)
        vs = 0.02 * dirs + 0.002 * n
        patches.append((fs, vs, random_rotation(rng)))
    fs = np.stack([p[0] for p in patches])
    vs = np.stack([p[1] for p in patches])
    R_tcp = np.stack([p[2] for p in patches])
    src = rng.choice([STRUCTURAL, DISSIPATIVE], size=len(patches))

    def run(Q):
        sig = PatchSignals(f=fs.mean(1) @ Q.T, m=np.zeros((6, 3)), v=vs.mean(1) @ Q.T,
                           w=np.zeros((6, 3)), R_tcp=np.einsum("ij,njk->nik", Q, R_tcp),
                           power_source=src, f_samples=fs @ Q.T, v_samples=vs @ Q.T)
        return recover_frames(method, sig, FrameParams()).R

    Q = random_rotation(rng)
    a, b = run(np.eye(3)), run(Q)
    QA = np.einsum("ij,njk->nik", Q, a)
    if method != "power":
        assert np.abs(QA - b).max() < 1e-9
    angle = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", QA, b) - 1) / 2, -1, 1)))
    assert angle.max() < 0.5


def test_super_fibonacci_grid_and_quaternion_conversion():
    q = super_fibonacci_quaternions(500)
    assert q.shape == (500, 4) and np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert len(np.unique(np.round(q, 9), axis=0)) == 500
    R = quats_to_matrices(q[:20])
    for qi, Ri in zip(q[:20], R, strict=True):
        assert np.allclose(Ri, quat_to_matrix(qi))
    # near-uniform on S^3: w has density (2 / pi) sqrt(1 - w^2), so E|w| = 4 / (3 pi)
    assert np.mean(np.abs(q[:, 0])) == pytest.approx(4 / (3 * math.pi), abs=0.01)


def test_patch_signals_validate_shapes():
    with pytest.raises(ValueError, match="R_tcp"):
        PatchSignals(f=np.zeros((2, 3)), m=np.zeros((2, 3)), v=np.zeros((2, 3)),
                     w=np.zeros((2, 3)), R_tcp=np.eye(3)[None], power_source=STRUCTURAL)
    with pytest.raises(ValueError, match="f_samples"):
        PatchSignals(f=np.zeros((1, 3)), m=np.zeros((1, 3)), v=np.zeros((1, 3)),
                     w=np.zeros((1, 3)), R_tcp=np.eye(3)[None], power_source=STRUCTURAL,
                     f_samples=np.zeros((1, 4, 3)), v_samples=np.zeros((1, 5, 3)))
