"""The headline example runs end to end from a checkout: global plug-in, shipped local force
policy, router, scheduler and hybrid controller on push-and-flip."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_flip_example_runs_the_whole_stack(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "flip_pybullet.py"), "--json",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["method"] == "force-policy" and res["policy"] == "vision-global"
    assert res["local_phi"] == "vision-global" and res["trials"] == 1
    # held-out seed 20000, latencies injected on the simulated clock: the same on every machine
    assert res["stages"] == {"push": 1.0, "flip": 1.0} and res["final"] == 1.0
    assert 0.0 < res["local_authority_fraction"] < 1.0
    assert res["faults"] == 0 and res["max_contact_force_n"] < 75.0  # 1.5 x the 50 N limit
    assert Path(res["files"]["plot"]).stat().st_size > 1000
    assert Path(res["files"]["result"]).is_file()


def test_flip_example_says_what_to_do_without_a_checkpoint(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "flip_pybullet.py"), "--local",
                        str(tmp_path / "none")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "run with --train" in r.stderr


@pytest.mark.slow
def test_flip_example_trains_its_own_local_policy(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "flip_pybullet.py"), "--train",
                        "--train-episodes", "3", "--train-epochs", "1", "--json", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["local"] == str(tmp_path / "train" / "local_ck") and res["local_phi"] == "derived"
    assert (tmp_path / "train" / "demos" / "episode_000000.h5").is_file()
