"""Tasks, experts, the environment and collection: known answers and end-to-end episodes.

The 20-seed success-rate figures of the issue run behind the ``slow`` marker
(``pytest -m slow tests/test_tasks.py``); the default run does one episode per task.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.data.inspection import inspect_dir
from fp_adapter.data.reader import list_episodes, load_episode
from fp_adapter_sims.collect import collect, collect_episode
from fp_adapter_sims.env import TaskEnv
from fp_adapter_sims.experts import EXPERTS, make_expert
from fp_adapter_sims.experts import run_expert as run_expert_episode
from fp_adapter_sims.tasks import TASKS, make_task
from fp_adapter_sims.tasks.base import StageTracker
from fp_adapter_sims.tasks.plug import K_LATCH, LATCH, socket_parts


def run_expert(task_name: str, backend: str, seed: int, render: bool = False):
    env = TaskEnv(make_task(task_name), backend, render=render)
    forces = []
    _, info = run_expert_episode(env, seed, on_step=lambda obs: forces.append(obs["wrench"][:3].copy()))
    metrics = env.task.metrics(env.be)
    faults = list(env.faults)
    env.close()
    return info, metrics, faults, np.array(forces)


# -- task names -----------------------------------------------------------------------------------
def test_one_resolver_for_task_names():
    from fp_adapter.evaluation.rollout import resolve_task
    from fp_adapter_sims.tasks import TASK_ALIASES, resolve_task_name

    assert resolve_task_name("flip") == "push-and-flip" == resolve_task_name("push-and-flip")
    assert type(make_task("flip")) is TASKS["push-and-flip"]
    assert all(c in TASKS for c in TASK_ALIASES.values())
    with pytest.raises(ValueError, match=r"unknown task 'flop'; tasks are plug, push-and-flip, "
                                         r"scrape-easy, scrape-hard; aliases flip \(= push-and-flip\)"):
        make_task("flop")
    # the plug-in registry's tasks go through the same resolver
    assert resolve_task("flip") == "push-and-flip"
    assert resolve_task_name("flip", {"push-and-flip", "my-task"}) == "push-and-flip"
    assert resolve_task_name("my-task", {"push-and-flip", "my-task"}) == "my-task"
    with pytest.raises(ValueError, match="tasks are plug$"):
        resolve_task_name("flip", {"plug"})  # an alias of a task that is not there


# -- stage bookkeeping --------------------------------------------------------------------------
def test_stage_tracker_is_accumulated_with_half_credit():
    tr = StageTracker(("contact", "match", "plug_in"), half_credit=("plug_in",))
    assert not tr.mark("match", 1.0), "a later stage cannot count before the earlier ones"
    assert tr.mark("contact", 1.0) and tr.mark("match", 2.0)
    assert tr.mark("plug_in", 3.0, 0.5) and tr.scores()["plug_in"] == 0.5
    assert not tr.mark("plug_in", 3.5, 0.5)
    assert tr.mark("plug_in", 4.0) and tr.success()
    with pytest.raises(ValueError):
        tr.mark("contact", 5.0, 0.5)  # no half credit for contact
    with pytest.raises(KeyError):
        tr.mark("flip", 5.0)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_layouts_are_reproducible_and_varied(name):
    task = make_task(name)
    a = task.sample(np.random.default_rng(7))
    b = task.sample(np.random.default_rng(7))
    c = task.sample(np.random.default_rng(8))
    assert a == b and a != c
    assert "contact_stiffness" in a, "contact stiffness is a documented task parameter"


def test_every_task_has_an_expert_and_a_power_source_prior():
    assert set(TASKS) <= set(EXPERTS)
    for cls in TASKS.values():
        assert cls.power_source_prior and set(cls.power_source_prior.values()) <= {
            "structural", "dissipative"}


# -- push and flip -------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", TASKS["push-and-flip"].variant_names())
def test_flip_force_leaves_the_heavy_object_in_place(variant):
    """The docstring's statics on every variant's layouts: the flip needs ``F > m g L / (2 h)``
    (``h <= H``, the push height on the back face) and the heavy object slides above
    ``mu_w M g``; the window between the two must stay wide (3x at the face's top edge) so that
    flipping never has to push the heavy object."""
    g = 9.81
    task = make_task("push-and-flip")
    task.set_variant(variant)
    for seed in range(20):
        p = task.draw(np.random.default_rng(seed))
        L, _, H = p["box_size"]
        flip_n = p["box_mass"] * g * L / (2 * H)
        slide_n = p["wall_friction"] * p["wall_mass"] * g
        assert slide_n > 3 * flip_n, (variant, seed, flip_n, slide_n)


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
def test_push_and_flip_expert_episode(backend):
    info, metrics, faults, forces = run_expert("push-and-flip", backend, seed=3)
    assert info["success"], (info["stages"], faults)
    assert metrics["pushed_distance_cm"] < 0.1, "the heavy object must not move (d ~ 0)"
    assert np.linalg.norm(forces, axis=1).max() < 45.0, "never near the heavy object's 45 N"
    assert not faults


def _gt_vs_force(task_name: str, seed: int, axis: int, min_force: float) -> tuple[list, list]:
    """Angles (deg) between the measured force and GT axis ``axis``, and the GT kinds, over the
    control steps of one expert episode where the force exceeds ``min_force``."""
    env = TaskEnv(make_task(task_name), "pybullet", render=False)
    obs, info = env.reset(seed=seed)
    expert = make_expert(task_name)
    expert.reset(env, np.random.default_rng(seed))
    angles, kinds = [], []
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        gt = info["gt_frame"]
        f = obs["wrench"][:3]
        if gt.kind != "none" and np.linalg.norm(f) > min_force:
            c = float(f @ gt.R[:, axis]) / np.linalg.norm(f)
            angles.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
            kinds.append(gt.kind)
            assert np.allclose(gt.R.T @ gt.R, np.eye(3), atol=1e-9)
            assert np.isclose(np.linalg.det(gt.R), 1.0)
        if terminated or truncated:
            break
    env.close()
    return angles, kinds


def test_push_and_flip_gt_z_is_the_pushing_direction():
    angles, kinds = _gt_vs_force("push-and-flip", 2, axis=2, min_force=2.0)
    assert {"push_direction", "flip_face_normal"} <= set(kinds)
    # While pushing (friction of the finger on the face tilts the force a little) the measured
    # force stays close to the GT z axis.
    assert np.median(angles) < 15.0 and np.percentile(angles, 90) < 35.0


# -- plug ----------------------------------------------------------------------------------------
class _FakeBackend:
    """Just enough of a backend to drive the latch model along the insertion axis."""

    dt = 1e-3

    def __init__(self, task):
        self.task = task
        self.depth = 0.0
        self.forces = []

    def tcp_pose(self):
        return self.task.o - self.depth * self.task.R[:, 2], np.eye(3)

    def apply_external_force(self, f, point):
        self.forces.append(float(f @ -self.task.R[:, 2]))


def test_plug_latch_sticks_below_and_slips_above_the_resistance():
    task = make_task("plug")
    params = task.sample(np.random.default_rng(0))
    task.params = params
    task.o, task.R = task.socket_frame()
    task._prev_depth, task._anchor, task.latch_force = None, None, 0.0
    be = _FakeBackend(task)
    f_res = params["resistance_n"]
    be.depth = LATCH[0] + 0.002
    for _ in range(3):
        task.on_tick(be, 0.0)
    # A small push: the plug creeps 0.5 mm in; the latch answers with the spring, below F_res.
    for _ in range(50):
        be.depth += 1e-5
        task.on_tick(be, 0.0)
    assert -be.forces[-1] == pytest.approx(min(f_res, K_LATCH * 5e-4), rel=0.2)
    # Keep going: the resistance saturates at F_res (slip), whatever the distance.
    for _ in range(500):
        be.depth += 1e-5
        task.on_tick(be, 0.0)
    assert -be.forces[-1] == pytest.approx(f_res, rel=1e-6)
    # Beyond the latch zone nothing resists.
    be.depth = LATCH[1] + 0.001
    n = len(be.forces)
    task.on_tick(be, 0.0)
    assert len(be.forces) == n and task.latch_force == 0.0


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
def test_plug_expert_episode(backend):
    info, metrics, faults, forces = run_expert("plug", backend, seed=4)
    assert info["success"], (info["stages"], faults)
    assert metrics["max_depth_mm"] >= 27.0
    assert np.linalg.norm(forces, axis=1).max() > 60.0, "the latch needs a large axial push"


def test_plug_expert_recovers_from_a_touch_beside_the_hole():
    """recovery_fraction = 1: the first touch lands 1-8 mm beside the hole (the vision-only
    policy's errors), the expert lifts off, re-aims and still plugs in; the default (0) leaves
    the operator's draws, and so the aligned demonstrations, as they were."""
    env = TaskEnv(make_task("plug"), "pybullet")
    touches = []

    def on_step(obs):
        s = env.task.tip_in_socket(env.be)
        if not touches and np.linalg.norm(obs["wrench"][:3]) > 3.0:
            touches.append(math.hypot(s[0], s[1]))

    _, info = run_expert_episode(env, 4, on_step=on_step, options={"recovery_fraction": "1"})
    env.close()
    assert info["success"], info["stages"]
    assert 1e-3 <= touches[0] <= 8.6e-3, "the first touch is beside the hole"
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    env = TaskEnv(make_task("plug"), "pybullet")
    env.reset(seed=4)
    plain, off = make_expert("plug"), make_expert("plug", {"recovery_fraction": 0.0})
    plain.reset(env, rng())
    off.reset(env, rng())
    env.close()
    assert not off.miss.any() and np.array_equal(plain.offset, off.offset)
    assert plain.v_insert == off.v_insert and plain.stiffness == off.stiffness
    with pytest.raises(ValueError,
                       match="has no option 'recovery'; its options: aim_error_mm, recovery_fraction"):
        make_expert("plug", {"recovery": "1"})
    with pytest.raises(ValueError, match=r"recovery_fraction='a lot' is not a float"):
        make_expert("plug", {"recovery_fraction": "a lot"})
    with pytest.raises(ValueError, match=r"recovery_fraction must be in \[0, 1\], got 2.0"):
        make_expert("plug", {"recovery_fraction": "2"})
    with pytest.raises(ValueError, match="push-and-flip expert .* has no option"):
        make_expert("push-and-flip", {"recovery_fraction": "1"})


@pytest.mark.parametrize("seed, wrong", [(0, "short stroke"), (1, "late touch-down")])
def test_scrape_expert_strokes_again_after_a_wrong_first_stroke(seed, wrong, tmp_path):
    """recovery_fraction = 1: the first stroke stops short or touches down past the start edge
    (the learned approach's errors), leaving cells on at its end: the last ones or the first ones;
    the expert lifts, strokes again from before the first cell still on and clears the sticker.
    The default (0) leaves the operator's draws, and so the plain demonstrations, as they were."""
    env = TaskEnv(make_task("scrape-easy"), "pybullet")
    obs, info = env.reset(seed=seed)
    expert = make_expert("scrape-easy", {"recovery_fraction": "1"})
    expert.reset(env, np.random.default_rng(seed + 10**6))
    after_first = None
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        if after_first is None and expert.state == "lift":
            after_first, t_first_lift = env.task.glue.released.copy(), obs["t"]
        if terminated or truncated:
            break
    env.close()
    assert info["success"], info["stages"]
    assert expert.retries == 1
    assert (expert.first_to is not None) == (wrong == "short stroke")
    assert after_first is not None and not after_first.all()
    assert 0.0 < expert.imitation_from_s < t_first_lift, "an imitation target from the recovery"
    if wrong == "late touch-down":  # the collector records it (the same seeded episode)
        out = collect_episode("scrape-easy", "pybullet", seed, tmp_path / "episode_000000.h5",
                              image_size=16, expert_options={"recovery_fraction": 1.0})
        assert load_episode(out["path"]).imitation_from_s == expert.imitation_from_s
    if wrong == "short stroke":
        assert after_first[0] and not after_first[-1]
    else:
        assert not after_first[0] and after_first[-1]
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    env = TaskEnv(make_task("scrape-easy"), "pybullet")
    env.reset(seed=seed)
    plain, off = make_expert("scrape-easy"), make_expert("scrape-easy", {"recovery_fraction": 0})
    plain.reset(env, rng())
    off.reset(env, rng())
    env.close()
    assert not off.recovering and off.max_retries == plain.max_retries
    assert off.imitation_from_s == 0.0
    assert (plain.f_target, plain.alpha, plain.post) == (off.f_target, off.alpha, off.post)
    with pytest.raises(ValueError, match=r"recovery_fraction must be in \[0, 1\], got -0.5"):
        make_expert("scrape-hard", {"recovery_fraction": "-0.5"})


def test_plug_expert_aim_error_lands_on_the_chamfer_and_slides_in():
    """aim_error_mm = 4: the operator aims within 4 mm of the axis, beyond the clearance, and
    the chamfer guides the plug in; 0 keeps every draw of the aligned expert."""
    env = TaskEnv(make_task("plug"), "pybullet")
    env.reset(seed=2)
    expert = make_expert("plug", {"aim_error_mm": "4"})
    expert.reset(env, np.random.default_rng(2 + 10**6))
    aim = float(np.linalg.norm(expert.offset))
    env.close()
    assert 0.8e-3 < aim <= 4e-3, "this seed aims beyond the clearance, within the chamfer"
    env = TaskEnv(make_task("plug"), "pybullet")
    _, info = run_expert_episode(env, 2, options={"aim_error_mm": "4"})
    env.close()
    assert info["stages"]["plug_in"] == 1.0, info["stages"]
    env = TaskEnv(make_task("plug"), "pybullet")
    env.reset(seed=2)
    plain, zero = make_expert("plug"), make_expert("plug", {"aim_error_mm": 0.0})
    plain.reset(env, np.random.default_rng(7))
    zero.reset(env, np.random.default_rng(7))
    env.close()
    assert np.array_equal(plain.offset, zero.offset) and plain.v_insert == zero.v_insert
    with pytest.raises(ValueError, match=r"aim_error_mm must be in \[0, 4.5\]"):
        make_expert("plug", {"aim_error_mm": "6"})


def test_socket_chamfer_faces_run_from_the_hole_edge_to_the_widened_face():
    """Each lead-in plate's inner face is the 45° plane through the hole's edge at depth c and
    the widened edge at the face (socket frame), its normal points up and to the axis, and the
    tight socket (c = 0) is the five boxes of the socket before the chamfer."""
    hw, c = 0.0126, 0.004
    parts = socket_parts(hw, c)
    for side, u in (("px", [1, 0, 0]), ("py", [0, 1, 0]), ("nx", [-1, 0, 0]), ("ny", [0, -1, 0])):
        half, centre, rot, normal = parts[f"socket_chamfer_{side}"]
        u = np.array(u, float)
        assert np.allclose(rot.T @ rot, np.eye(3)) and np.linalg.det(rot) == pytest.approx(1.0)
        assert np.allclose(normal, (np.array([0, 0, 1.0]) - u) / math.sqrt(2))
        for p in (hw * u + [0, 0, -c], (hw + c) * u, (hw + c / 2) * u + [0, 0, -c / 2]):
            local = rot.T @ (p - centre)  # on the face x = -half[0], within its extent
            assert local[0] == pytest.approx(-half[0], abs=1e-12)
            assert abs(local[2]) <= half[2] + 1e-12
        assert normal @ (centre - (hw + c / 2) * u - [0, 0, -c / 2]) < 0  # the plate is behind it
    tight = socket_parts(hw, 0.0)
    assert sorted(tight) == ["socket_bottom", "socket_wall_nx", "socket_wall_ny", "socket_wall_px",
                             "socket_wall_py"]
    assert tight["socket_wall_px"][0] == ((0.04 - hw) / 2, 0.04, 0.015)
    with pytest.raises(ValueError, match="chamfer 0.03 m must be in"):
        socket_parts(hw, 0.03)


@pytest.mark.parametrize("variant, plugged", [("default", True), ("tight", False)])
def test_plug_chamfer_guides_a_touch_beside_the_hole_in(variant, plugged):
    """The expert's insertion structure (position along the axis, zero force across it), aimed
    3.5 mm beside the hole: the chamfer's normal force moves the plug into the hole and it plugs
    in; without the chamfer (variant ``tight``) the plug stays on the face."""
    task = make_task("plug")
    task.set_variant(variant)
    env = TaskEnv(task, "pybullet")
    obs, info = env.reset(seed=4)
    assert env.params["chamfer_mm"] == (4.0 if variant == "default" else 0.0)
    expert = make_expert("plug")
    expert.reset(env, np.random.default_rng(7))
    expert.offset = 3.5e-3 * np.array([math.cos(0.6), math.sin(0.6)])
    first = None
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        s = env.task.tip_in_socket(env.be)
        if first is None and np.linalg.norm(obs["wrench"][:3]) > 3.0:
            first = math.hypot(s[0], s[1])
        if terminated or truncated:
            break
    env.close()
    assert first == pytest.approx(3.5e-3, abs=0.5e-3), "the first touch is beside the hole"
    assert bool(info["stages"]["plug_in"] >= 1.0) is plugged, info["stages"]
    assert bool(info["stages"]["match"]) is plugged


def test_plug_gt_x_is_the_insertion_axis_and_the_push():
    angles, kinds = _gt_vs_force("plug", 2, axis=0, min_force=20.0)
    assert set(kinds) == {"insertion_axis"} and len(angles) > 10
    assert np.median(angles) < 5.0


# -- collection ------------------------------------------------------------------------------------
def test_collect_writes_valid_multirate_episodes(tmp_path):
    res = collect("push-and-flip", "pybullet", 2, tmp_path, seed=5, workers=2, image_size=48,
                  progress=False)
    assert all(r["success"] for r in res)
    files = list_episodes(tmp_path)
    assert len(files) == 2
    ep = load_episode(files[0])
    assert ep.meta["parameters"]["box_size"] and ep.meta["power_source_prior"]["flip"]
    rep = inspect_dir(tmp_path)
    assert rep["episodes"] == 2 and rep["success_rate"] == 1.0
    assert abs(rep["streams"]["state"]["rate_hz"] - 1000.0) < 10.0
    for cam in ("cameras/global", "cameras/wrist"):
        assert abs(rep["streams"][cam]["rate_hz"] - 15.0) < 0.3
    img = ep.images("wrist")[5]
    assert img.rgb.shape == (48, 48, 3) and img.renderer == "pybullet-tiny"
    names = [n for _, n in ep.stage_events]
    assert "push" in names and "flip" in names and "phase:flip" in names
    assert ep.gt_frames is not None and ep.gt_frames.valid.any()
    assert [load_episode(p).seed for p in files] == [5, 6]  # seed + index
    # Resumed with the alias: numbering continues, nothing is overwritten, the seed follows the
    # index (9 + 2), and the canonical task name is recorded.
    res = collect("flip", "pybullet", 1, tmp_path, seed=9, image_size=32, progress=False)
    assert [(r["index"], r["seed"]) for r in res] == [(2, 11)]
    files = list_episodes(tmp_path)
    assert len(files) == 3 and load_episode(files[2]).task == "push-and-flip"
    assert load_episode(files[2]).images("wrist").has_checksums


# -- the figures (slow) ---------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
@pytest.mark.parametrize("name", sorted(TASKS))
def test_expert_success_rate_20_seeds(name, backend):
    wins = [run_expert(name, backend, seed)[0]["success"] for seed in range(100, 120)]
    assert np.mean(wins) >= 0.95, wins
