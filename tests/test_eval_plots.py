"""Force band of demonstrations, in-band fraction and evaluation figures, on known signals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.data.schema import episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.evaluation.plots import (
    demo_force_band,
    force_band,
    in_band_fraction,
    load_trace,
    plot_force_profiles,
    plot_stage_bars,
    result_traces,
)
from fp_adapter.evaluation.report import ci95
from fp_adapter.runtime.controller_types import MotionForceCommand

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _step_demo(t_contact: float, level: float, t_end: float, rate: float = 1000.0):
    """|f| = 0 before ``t_contact`` (s), ``level`` (N) from it to ``t_end``."""
    t = np.arange(int(round(t_end * rate)) + 1) / rate
    return t, np.where(t >= t_contact - 1e-12, level, 0.0)


# ---------------------------------------------------------------------------------------------
# force_band on arrays
# ---------------------------------------------------------------------------------------------
def test_force_band_aligns_on_first_contact_and_takes_quantiles_across_demos():
    demos = [_step_demo(0.10, 10.0, 0.50), _step_demo(0.30, 12.0, 0.70),
             _step_demo(0.05, 14.0, 0.45), _step_demo(0.20, 16.0, 0.40),  # 0.2 s of contact
             _step_demo(9.0, 0.0, 1.0)]                                    # never in contact
    b = force_band(demos, contact_n=1.0, dt=0.02)
    assert b["n_demos"] == 4 and b["n_without_contact"] == 1
    # Four demos run for t_rel in [0, 0.2], three until 0.4; fewer after that: cut.
    np.testing.assert_allclose(b["t_rel"], np.arange(21) * 0.02, atol=1e-12)
    four, three = b["n_running"] == 4, b["n_running"] == 3
    assert four.sum() == 11 and three.sum() == 10
    np.testing.assert_allclose(b["lo"][four], np.quantile([10, 12, 14, 16], 0.1))
    np.testing.assert_allclose(b["med"][four], 13.0)
    np.testing.assert_allclose(b["hi"][three], np.quantile([10, 12, 14], 0.9))
    # Scalar band: quantiles over all in-contact 1 kHz samples (401 + 401 + 401 + 201 of them).
    pool = np.repeat([10.0, 12.0, 14.0, 16.0], [401, 401, 401, 201])
    assert b["band"] == pytest.approx((np.quantile(pool, 0.1), np.quantile(pool, 0.9)))


def test_force_band_resamples_a_ramp_exactly():
    t = np.arange(1001) * 1e-3
    f = np.where(t >= 0.5, 2.0 + 100.0 * (t - 0.5), 0.0)  # 2 N at contact, +100 N/s
    b = force_band([(t, f)] * 3, dt=0.05)
    np.testing.assert_allclose(b["t_rel"], np.arange(11) * 0.05, atol=1e-12)
    np.testing.assert_allclose(b["med"], 2.0 + 100.0 * b["t_rel"], atol=1e-9)


def test_force_band_rejects_bad_input():
    with pytest.raises(ValueError, match="no demonstration has contact"):
        force_band([_step_demo(5.0, 10.0, 1.0)])
    with pytest.raises(ValueError, match="three increasing"):
        force_band([_step_demo(0.1, 10.0, 1.0)], q=(0.9, 0.5, 0.1))
    with pytest.raises(ValueError, match="strictly increasing"):
        force_band([(np.array([0.0, 0.0, 1.0]), np.array([5.0, 5.0, 5.0]))])
    short = force_band([_step_demo(0.1, 10.0, 1.0)] * 2)  # fewer demos than min_demos = 3
    assert short["t_rel"].size == 0 and short["band"] == (10.0, 10.0)


# ---------------------------------------------------------------------------------------------
# demo_force_band on episode files
# ---------------------------------------------------------------------------------------------
def _write_episode(path, seed: int, fz: float, contact_s: float, n: int = 300) -> None:
    pose = np.array([0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    meta = {"task": "push-and-flip", "backend": "pybullet", "seed": seed, "parameters": {}}
    with EpisodeWriter(path, meta) as w:
        for k in range(n):
            t = k * 1e-3
            f = fz if t >= contact_s - 1e-12 else 0.0
            w.add_state(t, pose, np.zeros(6), np.array([0.0, 0.0, f, 0.0, 0.0, 0.0]),
                        np.zeros(7), np.zeros(7), 0.0)
        w.add_command(0.0, MotionForceCommand(pose=pose))
        w.finish(True, {"push": 1.0})


def test_demo_force_band_reads_episode_files(tmp_path):
    for k, (fz, tc) in enumerate([(-5.0, 0.10), (-6.0, 0.10), (-7.0, 0.05)]):
        _write_episode(tmp_path / episode_filename(k), k, fz, tc)
    b = demo_force_band(tmp_path)
    assert b["n_demos"] == 3 and b["demo_dir"] == str(tmp_path)
    # Contact spans 0.199 s (two demos) and 0.249 s: ten 20 ms grid points with all three.
    assert b["t_rel"].size == 10
    np.testing.assert_allclose(b["med"], 6.0)
    pool = np.repeat([5.0, 6.0, 7.0], [200, 200, 250])
    assert b["band"] == pytest.approx((np.quantile(pool, 0.1), np.quantile(pool, 0.9)))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no episode files"):
        demo_force_band(empty)


# ---------------------------------------------------------------------------------------------
# in_band_fraction
# ---------------------------------------------------------------------------------------------
def _wrench(fn: np.ndarray) -> np.ndarray:
    """Force of norm ``fn`` along (0.6, 0, -0.8), zero moments."""
    w = np.zeros((fn.size, 6))
    w[:, 0], w[:, 2] = 0.6 * fn, -0.8 * fn
    return w


def test_in_band_fraction_of_a_known_signal():
    t = np.arange(100) * 0.02
    fn = np.concatenate([np.zeros(20), np.full(40, 10.0), np.full(30, 30.0), np.full(10, 4.0)])
    # Contact (> 1 N): 80 samples; in [5, 20] N: the 40 at 10 N.
    assert in_band_fraction(t, _wrench(fn), (5.0, 20.0)) == pytest.approx(0.5)
    assert in_band_fraction(t, _wrench(fn), (5.0, 20.0), contact_n=5.0) == pytest.approx(40 / 70)
    assert in_band_fraction(t, _wrench(fn)[:, :3], (0.0, 100.0)) == pytest.approx(1.0)
    assert math.isnan(in_band_fraction(t, _wrench(np.zeros(100)), (5.0, 20.0)))


def test_in_band_fraction_weights_samples_by_time():
    # Samples hold 0.1, 0.1, 0.3, 0.3 s and the last one 0.3 s like the one before: 1.1 s.
    t = np.array([0.0, 0.1, 0.2, 0.5, 0.8])
    fn = np.array([10.0, 10.0, 10.0, 30.0, 30.0])
    assert in_band_fraction(t, _wrench(fn), (5.0, 20.0)) == pytest.approx(0.5 / 1.1)
    with pytest.raises(ValueError, match="lo <= hi"):
        in_band_fraction(t, _wrench(fn), (20.0, 5.0))
    with pytest.raises(ValueError, match="shape"):
        in_band_fraction(t, np.zeros((5, 2)), (5.0, 20.0))


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def _trace(t_contact: float, level: float, success: bool | None) -> dict:
    t = np.arange(200) * 0.02
    fn = np.where(t >= t_contact, level + np.sin(7 * t), 0.0)
    auth = ((t >= t_contact - 0.1) & (t < t_contact + 1.5)).astype(np.int8)
    return {"t": t, "wrench": _wrench(fn), "authority": auth, "success": success}


def _assert_png(path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000


def test_plot_force_profiles_writes_a_png(tmp_path):
    band = force_band([_step_demo(0.1, 10.0, 2.0), _step_demo(0.3, 12.0, 3.0),
                       _step_demo(0.2, 14.0, 2.5)])
    npz = tmp_path / "trial_7.npz"
    tr = _trace(0.8, 11.0, None)
    np.savez(npz, t=tr["t"], wrench=tr["wrench"], authority=tr["authority"])
    traces = [_trace(0.5, 12.0, True), _trace(1.0, 20.0, np.bool_(False)), npz,
              _trace(99.0, 5.0, True)]  # the last never touches
    out = plot_force_profiles(traces, band, tmp_path / "profiles.png", "push-and-flip")
    assert out == tmp_path / "profiles.png"
    _assert_png(out)
    _assert_png(plot_force_profiles(traces[:1], None, tmp_path / "no_band.png", "no band"))
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_force_profiles([], None, tmp_path / "empty.png", "empty")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_result_traces_attach_each_trials_success(tmp_path):
    d = tmp_path / "traces" / "run_a"
    d.mkdir(parents=True)
    for seed in (3, 4):
        tr = _trace(0.5, 10.0, None)
        np.savez(d / f"trial_{seed}.npz", t=tr["t"], wrench=tr["wrench"],
                 authority=tr["authority"])
    result = {"_source": str(tmp_path / "run_a.json"),
              "per_trial": [{"seed": 3, "success": True}, {"seed": 4, "success": False},
                            {"seed": 5, "success": True}]}  # no trace for seed 5
    got = result_traces(tmp_path, result)
    assert [(g["label"], g["success"]) for g in got] == [("trial_3", True), ("trial_4", False)]
    np.savez(d / "bad.npz", t=np.zeros(3), wrench=np.zeros((2, 6)), authority=np.zeros(3))
    with pytest.raises(ValueError, match="do not match"):
        load_trace(d / "bad.npz")


def _result(task: str, stages: list[str], finals: list[float], method: str) -> dict:
    trials = [{"seed": k, "stages": {**dict.fromkeys(stages[:-1], 1.0), stages[-1]: f},
               "success": f == 1.0, "max_contact_force_n": 10.0, "pushed_distance_cm": 0.0}
              for k, f in enumerate(finals)]
    means = {s: float(np.mean([t["stages"][s] for t in trials])) for s in stages}
    return {"task": task, "backend": "pybullet", "method": method, "policy": "vision-global",
            "privileged": False, "local": None, "local_labels": None, "local_train_backend": None,
            "variant": "default", "disturbance": None, "trials": len(trials), "seed": 0,
            "stage_names": stages, "stages": means, "final": means[stages[-1]],
            "ci95": {s: list(ci95([t["stages"][s] for t in trials])) for s in stages},
            "success_rate": 0.5, "max_contact_force_n": 10.0, "faults": 0, "command": "x",
            "wall_s": 1.0, "per_trial": trials, "pushed_distance_cm": 0.0,
            "pushed_distance_cm_std": 0.0, "pushed_distance_cm_max": 0.0}


def test_plot_stage_bars_writes_a_png(tmp_path):
    results = [_result("push-and-flip", ["push", "flip"], [1.0, 0.5, 1.0], "force-policy"),
               _result("push-and-flip", ["push", "flip"], [0.0, 0.5, 1.0], "global"),
               _result("plug", ["contact", "match", "plug_in"], [1.0], "force-policy")]
    _assert_png(plot_stage_bars(results, tmp_path / "bars.png"))
    results[0]["variant"] = "cylinder"
    results = results[:1]
    with pytest.raises(ValueError, match="nominal"):
        plot_stage_bars(results, tmp_path / "none.png")
