"""The Foundation figures: press 15 N and slide 10 cm in 2 s, flat and tilted 15 deg."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_example():
    spec = importlib.util.spec_from_file_location("press_and_slide",
                                                  ROOT / "examples" / "press_and_slide.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
@pytest.mark.parametrize("tilt", [0.0, 15.0])
def test_force_and_position_figures(backend, tilt):
    res = load_example().run(backend=backend, tilt_deg=tilt)
    assert res["force_rms_n"] <= 0.5, res
    assert res["position_rms_mm"] <= 2.0, res
    assert res["faults"] == 0 and res["rejected_commands"] == 0
    assert abs(res["slide_distance_mm"] - 100.0) < 3.0
    assert res["touchdown_peak_n"] < 30.0


def test_cli_json_output_and_plot(tmp_path):
    png = tmp_path / "p.png"
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "press_and_slide.py"),
                          "--json", "--plot", str(png)], capture_output=True, text=True,
                         check=True, timeout=300)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert (res["backend"], res["tilt_deg"]) == ("pybullet", 0.0)  # the defaults
    assert res["force_rms_n"] <= 0.5 and res["position_rms_mm"] <= 2.0, res
    assert res["force_max_err_n"] >= res["force_rms_n"] > 0.0
    assert res["faults"] == 0 and abs(res["slide_distance_mm"] - 100.0) < 3.0
    assert res["rtf"] > 0.0  # a timing figure: reported, never compared with a goal here
    assert png.stat().st_size > 10_000


def test_bad_tilt_is_a_clear_error():
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "press_and_slide.py"),
                          "--tilt-deg", "80"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--tilt-deg" in out.stderr
