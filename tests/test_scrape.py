"""Scrape off sticker (easy / hard): glue model, stages, GT frame, layouts and expert episodes.

Fast by default (one full scrape-hard episode on PyBullet plus a too-gentle one); the 20-seed
success rates per backend and variant run behind the ``slow`` marker
(``pytest -m slow tests/test_scrape.py``).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pybullet as pb
import pytest

from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter_sims.env import TaskEnv
from fp_adapter_sims.experts.scrape import MAX_RETRIES, ScrapeExpert, blade_rotation
from fp_adapter_sims.robot import HOME_Q, SCRAPER
from fp_adapter_sims.scenes import make_backend
from fp_adapter_sims.tasks.scrape import (
    BLADE_HALF_WIDTH,
    HIDDEN_Z,
    V_MIN,
    GlueModel,
    ScrapeEasy,
    ScrapeHard,
    blade_coverage,
    cell_widths,
    surface_frame,
)

DT = 1e-3


def sweep(glue: GlueModel, f_n: float, v_s: float = 0.03, coverage: float = 1.0,
          u0: float = -0.01, u1: float | None = None) -> list[int]:
    """Drive the edge from ``u0`` to ``u1`` (m) at ``v_s`` (m/s; the sign sets the direction)."""
    u1 = glue.length + 0.01 if u1 is None else u1
    n = int(abs(u1 - u0) / (abs(v_s) * DT))
    out = []
    for k in range(n):
        i = glue.update(u0 + (u1 - u0) * k / n, coverage, f_n, v_s, DT)
        if i is not None:
            out.append(i)
    return out


# -- glue model on synthetic inputs -------------------------------------------------------------------
def test_glue_releases_in_order_above_threshold_only():
    glue = GlueModel(0.08, np.full(8, 0.04), threshold_n=35.0)
    assert sweep(glue, 34.0) == [] and not glue.released.any()
    assert sweep(glue, 36.0) == list(range(8))
    assert glue.all_done() and glue.half_done()


@pytest.mark.parametrize("v_s, coverage", [(-0.03, 1.0), (0.5 * V_MIN, 1.0), (0.03, 0.85)])
def test_glue_needs_forward_scraping_with_full_blade(v_s, coverage):
    """Backwards, too slow, or the blade covering < 90 % of the width: nothing lets go."""
    glue = GlueModel(0.08, np.full(8, 0.04), threshold_n=3.0)
    u0, u1 = (glue.length + 0.01, -0.01) if v_s < 0 else (-0.01, glue.length + 0.01)
    assert sweep(glue, 10.0, v_s=v_s, coverage=coverage, u0=u0, u1=u1) == []


def test_glue_needs_force_held_over_half_a_cell():
    glue = GlueModel(0.08, np.full(8, 0.04), threshold_n=35.0)  # 1 cm cells
    cl = glue.cell_length
    # 40 N over the first 40 % of cell 0, then 30 N: swept 4 mm < 5 mm, not released.
    sweep(glue, 40.0, u0=0.0, u1=0.4 * cl)
    sweep(glue, 30.0, u0=0.4 * cl, u1=cl)
    assert not glue.released[0]
    # Back over it at 40 N from its middle: the swept length accumulates and it lets go.
    assert sweep(glue, 40.0, u0=0.5 * cl, u1=0.7 * cl) == [0]


def test_one_side_is_either_half():
    glue = GlueModel(0.09, np.full(9, 0.04), threshold_n=2.0)  # ceil(9/2) = 5 cells make a side
    glue.released[:4] = True
    assert not glue.half_done()
    glue.released[4] = True
    assert glue.half_done() and not glue.all_done()
    glue.released[:] = False
    glue.released[4:] = True
    assert glue.half_done()


def test_oval_sticker_strips_and_their_coverage():
    w = cell_widths(0.08, 0.045, 8, "oval")
    assert np.allclose(w, w[::-1]) and w.max() < 0.045 and w.min() >= 0.35 * 0.045
    assert w[0] < w[3] and np.allclose(cell_widths(0.08, 0.045, 8, "rect"), 0.045)
    glue = GlueModel(0.08, w, threshold_n=3.0)
    # Blade 1.5 cm off the axis: it misses part of a middle strip, not the narrow end strip.
    assert glue.coverage(0.035, 0.015, BLADE_HALF_WIDTH) < 0.9
    assert glue.coverage(0.005, 0.015, BLADE_HALF_WIDTH) == 1.0
    with pytest.raises(ValueError):
        cell_widths(0.08, 0.045, 8, "star")


def test_blade_coverage():
    assert blade_coverage(0.0, BLADE_HALF_WIDTH, 0.04) == 1.0
    assert math.isclose(blade_coverage(0.03, 0.03, 0.04), 0.5)  # blade edge at the centreline
    assert blade_coverage(0.08, 0.03, 0.04) == 0.0


# -- layouts, stages, frames ---------------------------------------------------------------------------
def tilted_params(tilt_deg: float = 15.0, azimuth_deg: float = 30.0) -> dict:
    p = ScrapeHard().sample(np.random.default_rng(3))
    p.update(tilt_deg=tilt_deg, tilt_azimuth_deg=azimuth_deg, sticker_shape="oval")
    return p


def test_layouts_reproducible_varied_and_json_ready():
    for cls in (ScrapeEasy, ScrapeHard):
        a = cls().sample(np.random.default_rng(11))
        assert a == cls().sample(np.random.default_rng(11))
        assert a != cls().sample(np.random.default_rng(12))
        assert json.loads(json.dumps(a)) == a
    easy = [ScrapeEasy().sample(np.random.default_rng(s)) for s in range(50)]
    hard = [ScrapeHard().sample(np.random.default_rng(s)) for s in range(50)]
    assert max(p["glue_threshold_n"] for p in easy) <= 3.0
    assert all(33.0 <= p["glue_threshold_n"] <= 37.0 for p in hard)
    tilts = [p["tilt_deg"] for p in hard]
    assert 0.0 <= min(tilts) < 3.0 and 12.0 < max(tilts) <= 15.0
    assert {p["n_cells"] for p in hard} == {8, 9, 10}
    assert {p["sticker_shape"] for p in easy} == {"rect", "oval"}


def test_start_pose_is_reachable_for_many_seeds():
    """TaskEnv solves the start pose with the model's default IK from HOME_Q: it must converge."""
    from fp_adapter_sims.robot import build_robot_urdf

    model = RobotModel(build_robot_urdf(SCRAPER, visuals="none"), *SCRAPER.tcp_in_flange())
    task = ScrapeHard()
    for seed in range(40):
        task.params = task.sample(np.random.default_rng(seed))
        task.frame = surface_frame(task.params)
        p0, R0 = task.start_pose()
        q = model.ik(p0, R0, HOME_Q)
        assert np.all(q > model.q_lower) and np.all(q < model.q_upper)


def test_gt_frame_is_the_inward_normal_of_the_tilted_face():
    """Ray-cast the built PyBullet scene: the hit normal of the face under the sticker is -z of the
    GT frame, x runs along the sticker's cells, and the frame is a right-handed rotation."""
    be = make_backend("pybullet", tool=SCRAPER)
    task = ScrapeHard()
    params = tilted_params()
    task.build(be, params)
    fr = task.frame
    mid = fr.start_edge + 0.5 * params["sticker_length"] * fr.s
    hit = pb.rayTest((mid + 0.2 * fr.n_out).tolist(), (mid - 0.2 * fr.n_out).tolist(),
                     physicsClientId=be.client)[0]
    assert hit[0] == be._bodies["surface"]
    assert np.allclose(hit[3], mid, atol=1e-4), "the face passes through the sticker's centre"
    R = fr.gt_rotation()
    assert np.allclose(R[:, 2], -np.array(hit[4]), atol=1e-6)
    assert math.isclose(math.degrees(math.acos(-R[2, 2])), 15.0, abs_tol=1e-6)
    assert np.allclose(R.T @ R, np.eye(3)) and math.isclose(np.linalg.det(R), 1.0)
    c0, c1 = (be.object_pose(n)[:3] for n in task.cell_names[:2])
    assert np.allclose((c1 - c0) / np.linalg.norm(c1 - c0), R[:, 0], atol=1e-6)
    decal_widths = [2 * be.objects[n].size[1] for n in task.cell_names]
    assert np.allclose(decal_widths, task.glue.widths) and not be.objects["sticker_0"].collide
    be.reset(HOME_Q)
    gt = task.gt_frame(be)
    assert gt.kind == "none" and np.allclose(gt.R, np.eye(3))
    assert np.allclose(gt.origin, be.tcp_pose()[0])
    be.close()


def test_stages_are_accumulated_and_cells_vanish():
    be = make_backend("pybullet", tool=SCRAPER)
    task = ScrapeEasy()
    task.build(be, ScrapeEasy().sample(np.random.default_rng(5)))
    task.reset_tracker()
    n = task.glue.n_cells
    task.glue.released[:] = True  # glue gone without contact: no stage may count
    task.update_stages(be, 1.0)
    assert task.tracker.scores() == {"contact": 0.0, "one_side": 0.0, "full_off": 0.0}
    task.glue.released[:] = False
    task._contact_t = 2.0
    task.glue.released[: (n + 1) // 2] = True
    task.update_stages(be, 3.0)
    assert task.tracker.scores() == {"contact": 1.0, "one_side": 1.0, "full_off": 0.0}
    assert task.tracker.times["contact"] == 2.0
    task.glue.released[:] = True
    task.update_stages(be, 4.0)
    assert task.tracker.success()
    be.close()


def test_blade_rotation_leads_with_the_edge():
    n, s = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    R = blade_rotation(n, s, math.radians(20.0))
    assert np.allclose(R.T @ R, np.eye(3)) and math.isclose(np.linalg.det(R), 1.0)
    assert math.isclose(R[:, 2] @ -n, math.cos(math.radians(20.0)))  # into the face, tilted
    assert R[:, 2] @ s > 0.3  # the edge ahead of the handle along the stroke
    assert abs(R[:, 1] @ s) < 1e-12  # blade width across the stroke


# -- episodes ------------------------------------------------------------------------------------------
def run_episode(task, backend: str, seed: int, tweak=None, stop_state: str | None = None):
    """Run the scripted expert; returns the final info, metrics, faults and a per-step trace of
    ``(phase, gt kind, gt z . inward normal)``."""
    env = TaskEnv(task, backend, render=False)
    obs, info = env.reset(seed=seed)
    expert = ScrapeExpert()
    expert.reset(env, np.random.default_rng(seed + 10**6))
    if tweak is not None:
        tweak(expert)
    trace = []
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        gt = info["gt_frame"]
        trace.append((info["phase"], gt.kind, float(gt.R[:, 2] @ -info["privileged"]["normal"])))
        if terminated or truncated or expert.state == stop_state:
            break
    metrics = task.metrics(env.be)
    hidden = [env.be.object_pose(n)[2] for n in task.cell_names]
    faults = list(env.faults)
    env.close()
    return info, metrics, faults, trace, hidden


def test_scrape_hard_expert_episode_pybullet():
    task = ScrapeHard()
    info, m, faults, trace, hidden = run_episode(task, "pybullet", seed=4)
    assert info["success"], (info["stages"], m)
    assert faults == []
    lo, hi = task.force_band_n
    assert m["scrape_ticks"] > 1000 and lo <= m["scrape_force_min_n"] and m["scrape_force_max_n"] <= hi
    assert m["max_normal_force_n"] < hi and m["over_band_s"] == 0.0
    assert all(z < HIDDEN_Z + 0.01 for z in hidden), "released cells leave the view"
    phases = {p for p, _, _ in trace}
    assert {"free", "press", "scrape"} <= phases
    in_contact = [(p, k, c) for p, k, c in trace if k == "surface_normal"]
    assert len(in_contact) > 150 and all(c > 1.0 - 1e-9 for _, _, c in in_contact)
    assert all(k == "surface_normal" for p, k, _ in trace if p == "scrape")


def test_scrape_hard_needs_the_force():
    """The same expert pressing 25 N in one stroke: contact, but the glue holds."""
    def gentle(ex: ScrapeExpert) -> None:
        ex.f_target = ex.f_cap = 25.0
        ex.retries = MAX_RETRIES

    info, m, faults, _, _ = run_episode(ScrapeHard(), "pybullet", seed=4, tweak=gentle,
                                        stop_state="hold")
    assert info["stages"] == {"contact": 1.0, "one_side": 0.0, "full_off": 0.0}
    assert m["cells_released"] == 0 and 23.0 < m["scrape_force_mean_n"] < 27.0
    assert faults == []


def test_expert_retries_a_stroke_that_left_glue():
    """A first stroke at 30 N leaves the whole sticker; the operator lifts, goes back and
    scrapes again 14 N harder, which takes it off."""
    states: list[str] = []

    def weak_first(ex: ScrapeExpert) -> None:
        ex.f_target, ex.retry_step = 30.0, 14.0
        act = ex.act

        def logged(obs, info):
            cmd = act(obs, info)
            if not states or states[-1] != ex.state:
                states.append(ex.state)
            return cmd

        ex.act = logged

    info, m, faults, _, _ = run_episode(ScrapeHard(), "pybullet", seed=4, tweak=weak_first)
    assert info["success"] and faults == []
    assert states.count("scrape") == 2 and "reposition" in states
    assert m["scrape_force_min_n"] < 33.0 < 43.0 < m["scrape_force_max_n"] <= 50.0


# -- the figures (slow) ----------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
@pytest.mark.parametrize("cls", [ScrapeEasy, ScrapeHard])
def test_expert_success_rate_20_seeds(cls, backend):
    results = [run_episode(cls(), backend, seed)[:2] for seed in range(20)]
    wins = [info["success"] for info, _ in results]
    assert np.mean(wins) >= 0.95, wins
    lo, hi = cls.force_band_n
    for info, m in results:
        if info["success"]:
            assert lo <= m["scrape_force_min_n"] and m["scrape_force_max_n"] <= hi, m
