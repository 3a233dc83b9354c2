"""Smoothness metrics against cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.evaluation.metrics import (
    block_average,
    force_jerk,
    motion_jerk,
    rms,
    sparc,
    uniform_rate,
)


def test_sparc_matches_the_published_reference_value():
    # Balasubramanian et al. 2015 reference implementation: Gaussian speed profile at 100 Hz.
    t = np.arange(-1, 1, 0.01)
    assert f"{sparc(np.exp(-5 * t**2), fs=100.0):.5f}" == "-1.41403"


def test_sparc_is_dimensionless_and_penalises_ripple():
    t = np.arange(-1, 1, 0.01)
    v = np.exp(-5 * t**2)
    assert sparc(3.7 * v, 100.0) == pytest.approx(sparc(v, 100.0), abs=1e-12)
    ripple = v * (1 + 0.15 * np.sin(2 * math.pi * 4 * t))
    assert sparc(ripple, 100.0) < sparc(v, 100.0) - 0.2
    # Sampling the same movement faster gives about the same value (frequency axis in Hz).
    t2 = np.arange(-1, 1, 0.001)
    assert sparc(np.exp(-5 * t2**2), 1000.0) == pytest.approx(-1.41403, abs=0.01)


def test_sparc_degenerate_profiles():
    with pytest.raises(ValueError, match="zero"):
        sparc(np.zeros(50), 100.0)
    with pytest.raises(ValueError):
        sparc(np.array([1.0]), 100.0)
    with pytest.raises(ValueError):
        sparc(np.array([1.0, np.nan, 1.0]), 100.0)
    # Two samples at 1 kHz: the first non-DC bin is 31 Hz, above fc -> no arc at all.
    assert sparc(np.array([1.0, 1.0]), 1000.0) == 0.0


def test_motion_jerk_is_exact_for_a_cubic_and_close_for_a_sine():
    t = np.arange(0, 1, 1e-3)
    p = np.stack([2.0 * t**3 - t**2 + 0.3 * t, -0.5 * t**3, 0 * t], axis=1)
    j = motion_jerk(t, p)
    assert j.shape == (t.size - 3,)
    assert np.allclose(j, math.hypot(12.0, 3.0), rtol=1e-6)
    # Block-averaging to 100 Hz leaves a cubic's third derivative unchanged.
    assert np.allclose(motion_jerk(t, p, rate_hz=100.0), math.hypot(12.0, 3.0), rtol=1e-6)
    w = 2 * math.pi * 2.0
    js = motion_jerk(t, np.sin(w * t))
    tc = t[1:-2] + 0.5e-3
    assert np.allclose(js, np.abs(w**3 * np.cos(w * tc)), atol=2e-3 * w**3)


def test_force_jerk_of_a_ramp_and_argument_checks():
    t = np.arange(0, 0.5, 1e-3)
    f = np.stack([20.0 * t, -5.0 * t, 1.0 + 0 * t], axis=1)
    assert np.allclose(force_jerk(t, f), math.hypot(20.0, 5.0))
    assert np.allclose(force_jerk(t, f, rate_hz=100.0), math.hypot(20.0, 5.0))
    with pytest.raises(ValueError, match="uniform"):
        force_jerk(np.r_[t[:10], t[10:20] + 0.0004], f[:20])
    with pytest.raises(ValueError):
        motion_jerk(t[:3], f[:3])
    with pytest.raises(ValueError, match="multiple"):
        block_average(t, f, 300.0)


def test_block_average_and_helpers():
    t = np.arange(0, 0.1, 1e-3)
    tb, xb = block_average(t, 3.0 * t + 1.0, 100.0)
    assert tb.shape == (10,) and np.allclose(xb, 3.0 * tb + 1.0)
    assert uniform_rate(t) == pytest.approx(1000.0)
    assert rms(np.array([3.0, -3.0])) == 3.0
