"""Interaction-frame recovery (paper III-B, supp. I-B) on synthetic contacts whose frame is known.

Each case builds the twist and wrench of an analytic contact in a randomly oriented scene (surface
normal, sliding direction, insertion axis, TCP pose), so the checks do not depend on world axes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.frames.interaction_frame import (
    DISSIPATIVE,
    MOTION_REFERENCE,
    NO_SOURCE,
    REFERENCE_ONLY,
    STRUCTURAL,
    WRENCH_MOTION,
    WRENCH_REFERENCE,
    FrameThresholds,
    axis_angle_deg,
    build_frame,
    project_out,
    recover_interaction_frame,
    relative_to_tcp,
    task_intent,
)
from fp_adapter.spatial import axis_angle_to_matrix, matrices_to_rot6d

RNG = np.random.default_rng(7)


def random_rotation(rng: np.random.Generator = RNG) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def scene(rng=RNG):
    """A random contact geometry: unit inward normal n, tangent s, lateral n x s, TCP R."""
    G = random_rotation(rng)
    s, n = G[:, 0], G[:, 2]
    return n, s, np.cross(n, s), random_rotation(rng)


def one(a) -> np.ndarray:
    return np.asarray(a, dtype=float)[None, :]


def recover(f, v, source, R_tcp):
    return recover_interaction_frame(one(f), one(v), source, R_tcp[None])


def assert_rotation(R: np.ndarray) -> None:
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-9)


def deg(a, b) -> float:
    return float(axis_angle_deg(one(a), one(b))[0])


# -- the building blocks -----------------------------------------------------------------------
def test_project_out_removes_exactly_the_component_along_d_and_skips_negligible_d():
    a = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    d = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 1e-4]])
    out = project_out(a, d, eps=1e-3)
    assert np.allclose(out[0], [1.0, 2.0, 0.0])
    assert np.allclose(out[1], a[1])  # |d| below eps: projecting onto noise is skipped


def test_task_intent_follows_the_paper_equations_per_patch():
    n, s, _, _ = scene()
    f = 30.0 * n + 9.0 * s  # normal push plus friction along the motion
    v = 0.02 * s + 0.004 * n  # sliding plus a compliant deflection along the normal
    fs, vs = task_intent(np.stack([f, f, f]), np.stack([v, v, v]),
                         [STRUCTURAL, DISSIPATIVE, NO_SOURCE])
    # structural: W* = W, xi* = xi - Proj_W(xi)
    assert np.allclose(fs[0], f) and abs(vs[0] @ f) < 1e-12
    assert np.allclose(vs[0], v - (v @ f) / (f @ f) * f)
    # dissipative: xi* = xi, W* = W - Proj_xi(W)
    assert np.allclose(vs[1], v) and abs(fs[1] @ v) < 1e-9
    assert np.allclose(fs[1], f - (f @ v) / (v @ v) * v)
    # none: untouched
    assert np.allclose(fs[2], f) and np.allclose(vs[2], v)


def test_task_intent_rejects_unknown_power_sources_and_bad_shapes():
    with pytest.raises(ValueError, match="unknown values"):
        task_intent(np.zeros((1, 3)), np.zeros((1, 3)), "frictional")
    with pytest.raises(ValueError, match="shape"):
        task_intent(np.zeros((2, 3)), np.zeros((2, 3)), [STRUCTURAL])
    with pytest.raises(ValueError, match="non-finite"):
        task_intent(np.full((1, 3), np.nan), np.zeros((1, 3)), STRUCTURAL)


def test_thresholds_are_validated():
    with pytest.raises(ValueError):
        FrameThresholds(eps_force_n=0.0)
    with pytest.raises(ValueError):
        FrameThresholds(eps_parallel=0.5)


# -- analytic contacts -------------------------------------------------------------------------
@pytest.mark.parametrize("source", [STRUCTURAL, DISSIPATIVE])
def test_frictionless_rigid_surface_gives_normal_and_sliding_direction(source):
    """Sliding on a frictionless rigid plane: f along the normal, v in the plane, P = 0; both
    power sources recover z = n, x = s exactly."""
    n, s, lat, R_tcp = scene()
    res = recover(20.0 * n, 0.03 * s, source, R_tcp)
    assert np.allclose(res.R[0], np.column_stack([s, lat, n]), atol=1e-12)
    assert res.construction[0] == WRENCH_MOTION


@pytest.mark.parametrize("mu", [0.2, 0.45])
def test_coulomb_sliding_dissipative_is_exact_and_structural_tilts_by_atan_mu(mu):
    """Sliding with Coulomb friction: the robot's force is F n + mu F s. Orthogonalising the wrench
    against the twist recovers the normal exactly; taking the wrench as the intent (the wrench-only
    assumption) tilts z by atan(mu) toward the motion."""
    n, s, lat, R_tcp = scene()
    f, v = 40.0 * n + mu * 40.0 * s, 0.025 * s
    diss = recover(f, v, DISSIPATIVE, R_tcp)
    assert np.allclose(diss.R[0], np.column_stack([s, lat, n]), atol=1e-12)
    struct = recover(f, v, STRUCTURAL, R_tcp)
    assert deg(struct.R[0][:, 2], n) == pytest.approx(math.degrees(math.atan(mu)), abs=1e-9)
    assert struct.R[0][:, 2] @ s > 0  # tilted toward the motion
    assert_rotation(struct.R)


def test_compliant_pressing_structural_keeps_the_normal_and_takes_x_from_the_tcp():
    """Pressing a compliant surface: the TCP sinks along the force (xi_c parallel to W*). The
    structural branch removes that twist: z = n and x = the TCP x axis projected off n; the
    dissipative branch would take the deflection as the motion intent."""
    n, _, _, R_tcp = scene()
    f, v = 25.0 * n, 0.004 * n
    res = recover(f, v, STRUCTURAL, R_tcp)
    x_ref = R_tcp[:, 0] - (R_tcp[:, 0] @ n) * n
    assert np.allclose(res.R[0][:, 2], n) and np.allclose(res.R[0][:, 0], x_ref / np.linalg.norm(x_ref))
    assert res.construction[0] == WRENCH_REFERENCE
    wrong = recover(f, v, DISSIPATIVE, R_tcp)
    assert deg(wrong.R[0][:, 0], n) < 1e-6 and wrong.construction[0] == MOTION_REFERENCE


def test_peg_insertion_dissipative_gives_the_axis_as_x_and_the_wall_force_as_z():
    """Peg insertion against friction along the axis a, with a lateral wall reaction l."""
    a, _, lat, R_tcp = scene()
    f, v = 70.0 * a + 3.0 * lat, 0.01 * a
    res = recover(f, v, DISSIPATIVE, R_tcp)
    assert np.allclose(res.R[0][:, 0], a) and np.allclose(res.R[0][:, 2], lat)
    assert res.construction[0] == WRENCH_MOTION


def test_peg_insertion_without_lateral_force_and_tcp_z_on_the_axis_falls_back_to_tcp_y():
    """No lateral force: z comes from the reference; the TCP z axis is the insertion axis itself
    (collinear), so the next reference, the TCP y axis, is used."""
    a = np.array([0.0, 0.0, -1.0])
    R_tcp = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], a])  # tool z along the insertion
    res = recover(70.0 * a, 0.01 * a, DISSIPATIVE, R_tcp)
    assert np.allclose(res.R[0][:, 0], a)
    assert np.allclose(res.R[0][:, 2], R_tcp[:, 1])
    assert_rotation(res.R)


def test_screw_rotation_z_is_the_screw_axis_and_x_the_reference():
    """Driving a screw: axial push along a, rotation about a, axial advance p * omega (collinear
    with the force): z = a; the motion intent vanishes, x is the TCP x axis projected off a."""
    a, _, _, R_tcp = scene()
    omega, pitch = 4.0, 0.0008 / (2 * math.pi)
    res = recover(15.0 * a, pitch * omega * a, STRUCTURAL, R_tcp)
    x_ref = R_tcp[:, 0] - (R_tcp[:, 0] @ a) * a
    assert np.allclose(res.R[0][:, 2], a) and np.allclose(res.R[0][:, 0], x_ref / np.linalg.norm(x_ref))


# -- degenerate cases ----------------------------------------------------------------------------
@pytest.mark.parametrize("source", [STRUCTURAL, DISSIPATIVE])
def test_static_hold_keeps_the_force_axis_whatever_the_source(source):
    """Holding still against a surface: the twist is below eps_speed, the dissipative projection
    is skipped, both sources give z = n and x from the reference."""
    n, _, _, R_tcp = scene()
    res = recover(12.0 * n, 1e-5 * RNG.normal(size=3), source, R_tcp)
    assert np.allclose(res.R[0][:, 2], n) and res.construction[0] == WRENCH_REFERENCE


def test_motion_collinear_with_force_depends_on_the_power_source():
    """Pushing along the motion (a box against friction, or a spring): structural puts z along
    the push; dissipative explains the whole force as friction and puts x along it."""
    n, _, _, R_tcp = scene()
    f, v = 5.0 * n, 0.04 * n
    st = recover(f, v, STRUCTURAL, R_tcp)
    di = recover(f, v, DISSIPATIVE, R_tcp)
    assert np.allclose(st.R[0][:, 2], n) and st.construction[0] == WRENCH_REFERENCE
    assert np.allclose(di.R[0][:, 0], n) and di.construction[0] == MOTION_REFERENCE
    assert abs(di.R[0][:, 2] @ n) < 1e-12


def test_nearly_collinear_reference_is_skipped():
    """Secondary from the reference: a TCP x within eps_parallel of z falls back to TCP y."""
    z = np.array([0.0, 0.0, 1.0])
    R_tcp = axis_angle_to_matrix([0, 1.0, 0], -math.radians(89.0))  # tool x 1 deg from z
    assert abs(R_tcp[:, 0] @ z) > 0.99
    res = recover(10.0 * z, np.zeros(3), STRUCTURAL, R_tcp)
    y_ref = R_tcp[:, 1] - (R_tcp[:, 1] @ z) * z
    assert np.allclose(res.R[0][:, 0], y_ref / np.linalg.norm(y_ref))


@pytest.mark.parametrize("source", [STRUCTURAL, DISSIPATIVE, NO_SOURCE])
def test_zero_signals_give_the_tcp_frame(source):
    _, _, _, R_tcp = scene()
    res = recover(np.zeros(3), np.zeros(3), source, R_tcp)
    assert np.allclose(res.R[0], R_tcp, atol=1e-12) and res.construction[0] == REFERENCE_ONLY


def test_negligible_force_with_motion_gives_x_along_motion_z_from_tcp():
    n, s, _, R_tcp = scene()
    res = recover(0.3 * n, 0.05 * s, STRUCTURAL, R_tcp)
    assert np.allclose(res.R[0][:, 0], s) and res.construction[0] == MOTION_REFERENCE
    z_ref = R_tcp[:, 2] - (R_tcp[:, 2] @ s) * s
    assert np.allclose(res.R[0][:, 2], z_ref / np.linalg.norm(z_ref))


# -- invariants ----------------------------------------------------------------------------------
def random_patches(n: int, rng: np.random.Generator):
    f = rng.normal(size=(n, 3)) * rng.choice([0.1, 5.0, 40.0], size=(n, 1))
    v = rng.normal(size=(n, 3)) * rng.choice([1e-4, 0.01, 0.05], size=(n, 1))
    R_tcp = np.stack([random_rotation(rng) for _ in range(n)])
    src = rng.choice([STRUCTURAL, DISSIPATIVE, NO_SOURCE], size=n)
    return f, v, R_tcp, src


def test_frames_are_proper_rotations_with_physical_signs():
    f, v, R_tcp, src = random_patches(400, np.random.default_rng(1))
    res = recover_interaction_frame(f, v, src, R_tcp)
    assert_rotation(res.R)
    zp = np.linalg.norm(res.f_star, axis=1) > 1.0
    assert (np.einsum("ni,ni->n", res.R[zp, :, 2], res.f_star[zp]) > 0).all()  # z along W*
    mo = res.construction == WRENCH_MOTION
    assert (np.einsum("ni,ni->n", res.R[mo, :, 0], res.v_star[mo]) > 0).all()  # x along xi*


def test_rotating_the_scene_rotates_the_frame_the_same_way():
    """Equivariance: R(Q f, Q v, Q R_tcp) = Q R(f, v, R_tcp) for any rotation Q."""
    rng = np.random.default_rng(2)
    f, v, R_tcp, src = random_patches(300, rng)
    Q = random_rotation(rng)
    a = recover_interaction_frame(f, v, src, R_tcp)
    b = recover_interaction_frame(f @ Q.T, v @ Q.T, src, np.einsum("ij,njk->nik", Q, R_tcp))
    assert np.allclose(b.R, np.einsum("ij,njk->nik", Q, a.R), atol=1e-9)
    assert (a.construction == b.construction).all()


def test_relative_to_tcp_and_rot6d():
    rng = np.random.default_rng(3)
    Rw = np.stack([random_rotation(rng) for _ in range(5)])
    Rt = np.stack([random_rotation(rng) for _ in range(5)])
    rel = relative_to_tcp(Rw, Rt)
    assert np.allclose(np.einsum("nij,njk->nik", Rt, rel), Rw)
    r6 = matrices_to_rot6d(Rw)
    assert r6.shape == (5, 6)
    assert np.allclose(r6[:, :3], Rw[:, :, 0]) and np.allclose(r6[:, 3:], Rw[:, :, 1])


def test_axis_angle_is_sign_aware():
    z = np.array([[0.0, 0.0, 1.0]] * 3)
    b = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, math.sin(0.1), math.cos(0.1)]])
    assert np.allclose(axis_angle_deg(z, b), [180.0, 90.0, math.degrees(0.1)])


def test_build_frame_checks_shapes():
    with pytest.raises(ValueError, match="R_ref"):
        build_frame(np.zeros((2, 3)), np.zeros((2, 3)), np.eye(3)[None])
