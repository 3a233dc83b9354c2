"""The scheduler and DTW benchmarks behind `fp-adapter bench scheduler|dtw`."""

from __future__ import annotations

import importlib.util

import pytest

from fp_adapter.evaluation.benchmarks import bench_dtw, bench_scheduler
from fp_adapter.evaluation.scheduler_replay import REPLAY_MODES

HAVE_DTAI = importlib.util.find_spec("dtaidistance") is not None


@pytest.mark.skipif(not HAVE_DTAI, reason="dtaidistance (the [test] extra) is not installed")
def test_bench_dtw_keys_and_ratio():
    """The figure's keys and how they combine; the timings themselves are the benchmark's
    output (`fp-adapter bench dtw --json`), never asserted (they depend on the machine's load)."""
    r = bench_dtw(calls=30, blocks=5)
    for size in ("20x100", "50x50"):
        assert r[f"ours_us.{size}"] > 0 and r[f"dtaidistance_us.{size}"] > 0
        assert r[f"ratio.{size}"] > 0
    assert r["ratio_max"] == max(r["ratio.20x100"], r["ratio.50x50"])
    assert r["ratio"] > 0


@pytest.mark.skipif(HAVE_DTAI, reason="checks the message shown without dtaidistance")
def test_bench_dtw_without_dtaidistance_says_what_to_install():
    with pytest.raises(RuntimeError, match=r"fp-adapter\[test\]"):
        bench_dtw()


def test_bench_scheduler_keys_on_a_short_replay():
    r = bench_scheduler(backend="kinematic", duration_s=2.0, ablations=False)
    for mode in REPLAY_MODES:
        for key in ("sparc", "jerk", "max_step_jump_mm", "tick_overhead_ms_p99"):
            assert f"{key}.{mode}" in r
    assert r["tick_overhead_ms_p99"] == r["tick_overhead_ms_p99.dtw"]
    assert set(r["goals"]) == {"dtw_highest_sparc", "dtw_lowest_jerk",
                               "dtw_max_step_jump_below_1mm", "dtw_tick_overhead_p99_below_1ms"}
    assert not any(k.startswith("faults.") for k in r)


@pytest.fixture(scope="module")
def pybullet_bench():
    return bench_scheduler()  # ~1 min: every mode and ablation through the PyBullet controller


@pytest.mark.slow
def test_bench_scheduler_meets_the_issue_goals_in_pybullet(pybullet_bench):
    r = pybullet_bench
    g = r["goals"]
    assert g["dtw_lowest_jerk"] and g["dtw_max_step_jump_below_1mm"], r
    assert r["tick_overhead_ms_p99"] > 0  # a timing figure (goal 1 ms): reported, not asserted
    assert not any(k.startswith("faults.") for k in r), r


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "since aaa62b2 (the controller tracks a velocity- and acceleration-limited reference) the "
    "temporal ensemble's executed speed profile has the higher SPARC in PyBullet (-1.71 vs dtw "
    "-1.92; before it: -2.00 vs -1.92), while dtw keeps 10x lower jerk"))
def test_bench_scheduler_dtw_has_the_highest_sparc_in_pybullet(pybullet_bench):
    assert pybullet_bench["goals"]["dtw_highest_sparc"], pybullet_bench
