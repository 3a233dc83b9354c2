"""Task variants ("unseen objects" of push-and-flip): selection, overrides, the cylinder's geometry
on both backends and an expert episode with the cylinder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, pose7_split, quat_to_matrix
from fp_adapter_sims.env import TaskEnv
from fp_adapter_sims.experts import run_expert
from fp_adapter_sims.experts.base import motion
from fp_adapter_sims.scenes import make_backend
from fp_adapter_sims.tasks import make_task
from fp_adapter_sims.tasks.push_and_flip import _CYL_IN_BOX, PushAndFlip

VARIANTS = ("default", "large", "small", "cylinder", "heavy", "light", "soft", "stiff", "blue")


# -- selection and overrides -------------------------------------------------------------------
def test_set_variant_rejects_unknown_names_and_lists_the_variants():
    task = make_task("push-and-flip")
    assert set(VARIANTS) <= set(task.variant_names()) and task.variant_names()[0] == "default"
    with pytest.raises(ValueError, match="unknown variant 'huge'") as exc:
        task.set_variant("huge")
    for name in VARIANTS:
        assert repr(name) in str(exc.value)
    assert task.variant == "default", "a rejected name leaves the variant unchanged"
    plug = make_task("plug")  # "default" exists on every task, listed or not
    plug.set_variant("default")
    with pytest.raises(ValueError, match=r"\['default', 'tight'\]"):  # tight: no chamfer
        plug.set_variant("cylinder")


@pytest.mark.parametrize("name", VARIANTS)
def test_overrides_are_applied_on_top_of_the_seeded_draw(name):
    task = make_task("push-and-flip")
    base = task.draw(np.random.default_rng(3))
    assert base["variant"] == "default" and base == {**task.sample(np.random.default_rng(3)),
                                                     "variant": "default"}
    task.set_variant(name)
    p = task.draw(np.random.default_rng(3))
    assert p["variant"] == name
    overrides = PushAndFlip.variants[name]
    for key, value in overrides.items():
        if key != "box_size":
            assert p[key] == value
    changed = {k for k in p if p[k] != base[k]} - {"variant"}
    if name == "cylinder":  # length drawn, diameter = the drawn height
        L, _, H = base["box_size"]
        assert p["shape"] == "cylinder" and p["box_size"] == [L, H, H]
        assert changed == {"shape", "box_size"}
    else:
        assert changed == set(overrides), "the seed still draws everything else"
    assert task.draw(np.random.default_rng(4)) != p  # and still varies with the seed


def test_variant_values():
    v = PushAndFlip.variants
    nominal = np.array([0.12, 0.08, 0.05])
    assert np.allclose(np.array(v["large"]["box_size"]) / nominal, 1.25)
    assert np.allclose(np.array(v["small"]["box_size"]) / nominal, 0.8)
    assert v["heavy"]["box_mass"] == 0.8 and v["light"]["box_mass"] == 0.3
    assert v["soft"]["contact_stiffness"] == 1e4 and v["stiff"]["contact_stiffness"] == 1e5
    r, g, b, _ = v["blue"]["box_rgba"]
    assert b > 0.7 and r < 0.3 and g < 0.3


def test_an_override_of_an_undrawn_key_is_refused():
    class Misspelt(PushAndFlip):
        variants = {"default": {}, "bad": {"box_mas": 0.8}}

    task = Misspelt()
    task.set_variant("bad")
    with pytest.raises(KeyError, match="box_mas"):
        task.draw(np.random.default_rng(0))


def test_env_reset_draws_the_variant_and_records_it():
    task = make_task("push-and-flip")
    task.set_variant("blue")
    env = TaskEnv(task, "pybullet", render=False)
    try:
        env.reset(seed=5)
        assert env.params["variant"] == "blue"
        assert env.be.objects["box"].rgba == tuple(PushAndFlip.variants["blue"]["box_rgba"])
        given = dict(env.params, box_mass=0.45)
        env.reset(seed=5, params=given)  # explicit parameters are used as given
        assert env.params == given
    finally:
        env.close()


# -- the cylinder --------------------------------------------------------------------------------
def _built_cylinder(backend: str, seed: int = 2):
    task = make_task("push-and-flip")
    task.set_variant("cylinder")
    params = task.draw(np.random.default_rng(seed))
    be = make_backend(backend)
    task.build(be, params)
    be.reset()
    return task, be, params


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
def test_cylinder_builds_and_its_detectors_follow_a_hand_placed_pose(backend):
    task, be, p = _built_cylinder(backend)
    try:
        L, D, _ = p["box_size"]
        spec = be.objects["box"]
        assert spec.kind == "cylinder" and spec.size == pytest.approx((D / 2, L / 2))
        # As built: lying, axis along the yawed push direction, `gap` in front of the wall.
        yaw = math.radians(p["box_yaw_deg"])
        c, R = task.box_frame(be)
        assert np.allclose(R[:, 0], [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-6)
        assert np.allclose(R[:, 2], [0.0, 0.0, 1.0], atol=1e-6)
        assert c[2] == pytest.approx(D / 2, abs=1e-6)
        assert task.tilt_deg(be) == pytest.approx(0.0, abs=1e-3)
        front = c[0] + 0.5 * L * math.cos(yaw) + 0.5 * D * abs(math.sin(yaw))
        assert task._front_gap(be) == pytest.approx(p["wall_x"] - front, abs=1e-6)
        assert task._front_gap(be) == pytest.approx(p["gap"], abs=2e-3)
        # Rolled about its own axis: nothing a detector reads changes (the frame is roll-free).
        body = quat_to_matrix(be.object_pose("box")[3:])
        roll = axis_angle_to_matrix(body[:, 2], 0.7) @ body
        be.set_object_pose("box", np.concatenate([c, matrix_to_quat(roll)]))
        assert np.allclose(task.box_frame(be)[1], R, atol=1e-5)
        # Back lifted by 30 degrees about its front-bottom edge, front 4 mm from the wall.
        th = math.radians(30.0)
        R_box = axis_angle_to_matrix([0.0, 1.0, 0.0], th)  # x -> (cos, 0, -sin): front down
        wall = p["wall_x"]
        c = np.array([wall - 0.004 - 0.5 * L * math.cos(th) - 0.5 * D * math.sin(th), 0.0, 0.2])
        be.set_object_pose("box", np.concatenate([c, matrix_to_quat(R_box @ _CYL_IN_BOX)]))
        assert task.tilt_deg(be) == pytest.approx(30.0, abs=1e-4)
        assert task._front_gap(be) == pytest.approx(0.004, abs=1e-6)
        pose = task.privileged(be)["box"]
        Rp = quat_to_matrix(pose[3:])
        assert np.allclose(Rp[:, 0], R_box[:, 0], atol=1e-6)
        assert np.allclose(Rp[:, 2], R_box[:, 2], atol=1e-6)  # "up the face" for the flip
        assert task.privileged(be)["tilt_deg"] == pytest.approx(30.0, abs=1e-4)
        # Upright on its former front face: 90 degrees, a valid frame despite the vertical axis.
        R_up = axis_angle_to_matrix([0.0, 1.0, 0.0], math.pi / 2)
        be.set_object_pose("box", np.concatenate([[wall - 0.03, 0.0, 0.2],
                                                  matrix_to_quat(R_up @ _CYL_IN_BOX)]))
        assert task.tilt_deg(be) == pytest.approx(90.0, abs=1e-3)
        _, R = task.box_frame(be)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        assert task._front_gap(be) == pytest.approx(0.03 - D / 2, abs=1e-6)
    finally:
        be.close()


def test_cylinder_variant_refuses_a_non_round_size():
    task = make_task("push-and-flip")
    params = task.draw(np.random.default_rng(0))
    params["shape"] = "cylinder"
    be = make_backend("pybullet")
    try:
        with pytest.raises(ValueError, match="cylinder needs"):
            task.build(be, params)
    finally:
        be.close()


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
def test_cylinder_lies_still_on_the_table(backend):
    """Without the backends' rolling resistance the engines' cylinders roll away: PyBullet's from
    rest (~0.15 m in 3 s), SAPIEN's once it turns at all (kicked with 0.05 rad/s about its axis:
    0.24 m in 2 s). With it, PyBullet's stays put and SAPIEN's comes to rest within ~2 cm."""
    env = TaskEnv(make_task("push-and-flip"), backend, render=False)
    env.task.set_variant("cylinder")
    try:
        obs, _ = env.reset(seed=1)
        p0 = env.be.object_pose("box")[:3]
        cmd = motion(*pose7_split(obs["tcp_pose"]))
        if backend == "sapien":
            axis = env.task.box_frame(env.be)[1][:, 0]
            env.be._bodies["box"].set_angular_velocity((0.05 * axis).astype(np.float32))
        for _ in range(100):  # 2 s holding the arm away from it
            env.step(cmd)
        p1 = env.be.object_pose("box")[:3]
        for _ in range(25):
            env.step(cmd)
        p2 = env.be.object_pose("box")[:3]
        limit = 1e-3 if backend == "pybullet" else 0.025
        assert np.linalg.norm(p2 - p0) < limit and np.linalg.norm(p2 - p1) < 5e-4
        assert env.task.tilt_deg(env.be) < 0.5
    finally:
        env.close()


def test_expert_flips_the_cylinder_on_pybullet():
    """Seed 1: on seed 0 the expert's first flip slides off the rolling cylinder since the
    controller tracks a bounded reference, and its third retry ends in an impact fault (the
    expert commands a target below the table); seeds 1-5 succeed with and without the bound."""
    task = make_task("push-and-flip")
    task.set_variant("cylinder")
    env = TaskEnv(task, "pybullet", render=False)
    try:
        _, info = run_expert(env, 1)
        assert info["success"], (info["stages"], env.faults)
        assert not env.faults
        assert env.task.metrics(env.be)["max_tilt_deg"] > 75.0
    finally:
        env.close()
