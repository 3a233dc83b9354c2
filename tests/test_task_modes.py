"""Task modes from IF-aligned signals and Table I's control structure (paper IV-A)."""

from __future__ import annotations

import numpy as np
import pytest

from fp_adapter.data.schema import TASK_MODES
from fp_adapter.frames.task_modes import (
    FREE,
    INSERTION,
    MODES,
    PHASE_MODES,
    ROTATION,
    SURFACE,
    TABLE_I,
    ModeThresholds,
    classify_modes,
    control_structure,
    expected_mode,
)


def classify(f, w=(0.0, 0.0, 0.0), thr: ModeThresholds | None = None) -> str:
    args = (np.array([f], dtype=float), np.array([w], dtype=float))
    return str(classify_modes(*args, thr or ModeThresholds())[0])


def test_mode_vocabulary_matches_the_demo_format():
    assert MODES == TASK_MODES and set(TABLE_I) == set(MODES)


@pytest.mark.parametrize("f, w, mode", [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), FREE),  # no contact
    ((0.3, 0.2, 0.5), (0.0, 0.0, 2.0), FREE),  # spinning in the air is still free
    ((0.0, 0.0, 30.0), (0.0, 0.0, 0.0), SURFACE),  # pressing a surface
    ((9.0, 0.0, 35.0), (0.0, 0.0, 0.0), SURFACE),  # scraping with friction along x
    ((75.0, 0.5, 0.3), (0.0, 0.0, 0.0), INSERTION),  # insertion: resistance along the axis
    ((0.0, 0.0, 15.0), (0.01, 0.0, 4.0), ROTATION),  # screwing: push along and turn about z
])
def test_the_four_modes(f, w, mode):
    assert classify(f, w) == mode


def test_thresholds_set_the_boundaries():
    thr = ModeThresholds(free_force_n=1.0, insertion_ratio=2.0, rotation_speed_rad_s=0.3,
                         rotation_ratio=2.0)
    assert classify((0.99, 0, 0), thr=thr) == FREE and classify((1.0, 0, 0), thr=thr) == INSERTION
    # insertion needs |f_x| >= 2 |f_yz|
    assert classify((20.0, 6.0, 8.0), thr=thr) == INSERTION  # |f_yz| = 10
    assert classify((19.9, 6.0, 8.0), thr=thr) == SURFACE
    # rotation needs |w_z| >= 0.3 rad/s, >= 2 |w_xy| and an axial push f_z >= 1 N
    assert classify((0, 0, 10.0), (0, 0, 0.29), thr) == SURFACE
    assert classify((0, 0, 10.0), (0.2, 0, 0.39), thr) == SURFACE
    assert classify((0, 0, 10.0), (0.2, 0, 0.4), thr) == ROTATION
    assert classify((0, 0, -10.0), (0, 0, 4.0), thr) == SURFACE  # pulling: not a screw drive
    with pytest.raises(ValueError):
        ModeThresholds(insertion_ratio=0.0)


def test_control_structure_is_table_one():
    modes = np.array([FREE, SURFACE, INSERTION, ROTATION])
    f_if = np.array([[0.1, 0.0, 0.2], [3.0, 1.0, 32.0], [70.0, 1.0, 2.0], [0.0, 0.0, 14.0]])
    mask, ref = control_structure(modes, f_if)
    assert mask.dtype == np.uint8
    assert mask.tolist() == [[0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 1, 1, 0, 1, 1],
                             [0, 0, 1, 0, 0, 0]]
    assert np.isnan(ref[0]).all()
    assert ref[1, 2] == 32.0 and np.isnan(ref[1, [0, 1, 3, 4, 5]]).all()
    assert ref[2, [1, 2, 4, 5]].tolist() == [0.0, 0.0, 0.0, 0.0] and np.isnan(ref[2, [0, 3]]).all()
    assert ref[3, 2] == 14.0 and np.isnan(ref[3, [0, 1, 3, 4, 5]]).all()
    # "-" (NaN) exactly where the axis is not force-controlled
    assert (np.isnan(ref) == (mask == 0)).all()


def test_control_structure_rejects_unknown_modes():
    with pytest.raises(ValueError, match="unknown task modes"):
        control_structure(np.array(["sliding"]), np.zeros((1, 3)))


def test_phase_modes_cover_the_simulated_tasks_phases():
    from fp_adapter_sims.tasks import TASKS

    for name, cls in TASKS.items():
        for phase in cls.power_source_prior:
            assert expected_mode(name, phase) in MODES, (name, phase)
    assert expected_mode("plug", "insertion") == INSERTION
    assert expected_mode("push-and-flip", "push") == SURFACE
    assert expected_mode("scrape-hard", "scrape") == SURFACE
    assert expected_mode("any", "no-such-phase") is None


def test_task_specific_phase_override(monkeypatch):
    monkeypatch.setitem(PHASE_MODES, "drill/press", ROTATION)
    assert expected_mode("drill", "press") == ROTATION
    assert expected_mode("scrape-easy", "press") == SURFACE


def test_screw_drive_end_to_end_is_a_rotation_patch_with_force_control_on_z():
    """World signals of a screw drive (axial push along a random axis a, rotation about a, the
    advance of a 0.8 mm pitch): the recovered frame has z = a, and in it the patch is rotation
    with S = [0, 0, 1, 0, 0, 0] and the push as the reference force."""
    from fp_adapter.frames.interaction_frame import STRUCTURAL, recover_interaction_frame

    rng = np.random.default_rng(9)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    omega = 5.0  # rad/s
    f, v, w = 12.0 * a, 0.0008 / (2 * np.pi) * omega * a, omega * a
    R_tcp = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R_tcp *= np.linalg.det(R_tcp)
    R = recover_interaction_frame(f[None], v[None], STRUCTURAL, R_tcp[None]).R
    f_if, w_if = R[0].T @ f, R[0].T @ w
    mode = classify_modes(f_if[None], w_if[None])
    assert mode.tolist() == [ROTATION]
    mask, ref = control_structure(mode, f_if[None])
    assert mask[0].tolist() == [0, 0, 1, 0, 0, 0] and ref[0, 2] == pytest.approx(12.0)
