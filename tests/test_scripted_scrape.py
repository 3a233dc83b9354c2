"""The privileged scripted stand-in's scrape plan (``plugins/scripted_global.py``): chunks from a
synthetic privileged state (no simulator), and one short ``fp-adapter wrap`` run of scrape-easy."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from fp_adapter.cli import main
from fp_adapter.plugins.manager import import_plugin_file
from fp_adapter.runtime.controller_types import ControllerLimits
from fp_adapter.spatial import matrix_to_quat, pose7_from, quat_to_matrix
from fp_adapter_sims.tasks.scrape import ScrapeEasy, ScrapeHard, surface_frame

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "plugins" / "scripted_global.py"


@pytest.fixture(scope="module")
def sg():
    return import_plugin_file(PLUGIN)


def _scene(task_cls, seed: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """``Scrape.privileged()`` of a sampled layout without a simulator (the surface at rest), and
    the task's start pose."""
    task = task_cls()
    params = task.sample(np.random.default_rng(seed))
    fr = task.frame = surface_frame(params)
    L = params["sticker_length"]
    centre = fr.top_center - params["surface_half"][2] * fr.n_out
    priv = {"surface": pose7_from(centre, fr.R), "normal": fr.n_out.copy(),
            "scrape_dir": fr.s.copy(), "across": fr.lat.copy(), "start_edge": fr.start_edge.copy(),
            "end_edge": fr.start_edge + L * fr.s, "sticker_length": L,
            "sticker_width": params["sticker_width"], "released": np.zeros(params["n_cells"], bool),
            "normal_force": 0.0, "glue_threshold_n": params["glue_threshold_n"], "params": params}
    p0, R0 = task.start_pose()
    return priv, p0, R0


def _policy(sg, task: str, priv: dict, **kw):
    return sg.ScriptedGlobalPolicy(task, lambda t: priv, seed=3, **kw)


@pytest.mark.parametrize("task_cls", [ScrapeEasy, ScrapeHard])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chunks_are_finite_in_the_workspace_and_head_for_the_sticker(sg, task_cls, seed):
    priv, p0, R0 = _scene(task_cls, seed)
    pol = _policy(sg, task_cls.name, priv)
    out = pol({"t": 0.0, "tcp_pose": pose7_from(p0, R0)})
    assert isinstance(pol.plan, sg._ScrapePlan) and pol.plan.phase == "approach"
    t, poses = np.asarray(out["t"]), np.asarray(out["poses"])
    assert t.shape == (10,) and poses.shape == (10, 7)
    assert np.all(np.isfinite(poses)) and np.all(np.diff(t) > 0) and t[0] > 0.0
    lim = ControllerLimits()
    assert np.all(poses[:, :3] >= lim.workspace_min) and np.all(poses[:, :3] <= lim.workspace_max)
    assert np.allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0)
    # towards the point above the start of the stroke: 5 cm above the face, 1.5 cm before the edge
    goal = priv["start_edge"] - 0.015 * priv["scrape_dir"] + 0.05 * priv["normal"]
    d = np.linalg.norm(poses[:, :3] - goal, axis=1)
    assert d[0] < np.linalg.norm(p0 - goal) and np.all(np.diff(d[:3]) < 0.0)
    assert d[-1] < 0.015, "1 s at 12 cm/s reaches it (to within the perception noise)"
    # the blade as the demos hold it: edge first along s, tilted into the face, width across
    R = quat_to_matrix(poses[0, 3:])
    tilt = np.degrees(np.arccos(R[:, 2] @ -priv["normal"]))
    assert 15.0 <= tilt <= 25.0 and R[:, 2] @ priv["scrape_dir"] > 0.0
    assert abs(R[:, 1] @ priv["across"]) > 0.99


def test_the_committed_stroke_presses_below_the_perceived_face_and_ends_lifted(sg):
    priv, p0, R0 = _scene(ScrapeEasy, 4)
    pol = _policy(sg, "scrape-easy", priv, noise_mm=0.0, noise_deg=0.0, press_mm=3.0)
    n, s, start = priv["normal"], priv["scrape_dir"], priv["start_edge"]
    above = start - 0.015 * s + 0.05 * n
    q = matrix_to_quat(R0)
    pol({"t": 0.0, "tcp_pose": np.concatenate([above, q])})
    plan = pol.plan
    assert plan.phase == "descend" and plan.t0 == 0.0
    kt, kp = plan.knots
    assert plan.phases == ["descend", "touch", "press", "stroke", "lift", "retreat"]
    h = (kp - start) @ n
    u = (kp - start) @ s
    edge_drop = 0.004 * np.sin(np.radians(20.0))
    assert h[2] == pytest.approx(edge_drop - 0.003) and h[4] == pytest.approx(edge_drop - 0.003)
    assert u[4] - u[3] == pytest.approx(priv["sticker_length"] + 0.0275)
    assert (kt[4] - kt[3]) == pytest.approx((u[4] - u[3]) / 0.02), "2 cm/s along s"
    assert kt[3] - kt[2] == pytest.approx(0.5) and h[-1] == pytest.approx(0.10)
    # at the stroke's time the chunk runs along s on the pressed line
    mid = 0.5 * (kt[3] + kt[4])
    out = pol({"t": mid, "tcp_pose": np.concatenate([kp[3], q])})
    pos = np.asarray(out["poses"])[:, :3]
    assert plan.phase == "stroke"
    assert np.allclose((pos - start) @ n, edge_drop - 0.003)
    assert np.allclose(np.diff((pos - start) @ s), 0.002)
    end = pol({"t": kt[-1] + 5.0, "tcp_pose": np.concatenate([kp[-1], q])})
    assert plan.phase == "done" and np.allclose(np.asarray(end["poses"])[:, :3], kp[-1])


def test_short_wrap_run_of_scrape_easy_reaches_contact():
    """`fp-adapter wrap plugins/scripted_global.py --task scrape-easy --seed 20002`, 5 simulated
    seconds. Wrap seeds its trial as eval does; layout 20000 is one the stand-in does not touch
    down on (docs/results/scrape-easy__pybullet__global+scheduler__scripted-privileged.json)."""
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["wrap", str(PLUGIN), "--task", "scrape-easy", "--max-seconds", "5",
                   "--latency", "0.1", "--seed", "20002", "--json"])
    assert rc == 0
    res = json.loads(buf.getvalue())
    assert res["task"] == "scrape-easy" and res["privileged"] is True
    assert res["stages"]["contact"] == 1.0, res["per_trial"][0]
    assert res["faults"] == 0 and res["per_trial"][0]["sim_s"] <= 5.0 + 1e-6
    assert 1.0 < res["max_contact_force_n"] < 50.0
