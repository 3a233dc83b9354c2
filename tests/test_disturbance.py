"""Scripted external pushes: ``Backend.apply_link_force`` on both engines and the environment's
``Disturbance`` window (trigger, timing, effect on a robot holding still, validation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fp_adapter.runtime.disturbance import Disturbance
from fp_adapter.spatial import pose7_split
from fp_adapter_sims.base import ROBOT_LINKS
from fp_adapter_sims.env import TaskEnv
from fp_adapter_sims.experts.base import motion
from fp_adapter_sims.scenes import make_backend
from fp_adapter_sims.tasks import make_task

BACKENDS = ["pybullet", "sapien"]


class EventLog:
    """A recorder that keeps the stage events only."""

    def __init__(self) -> None:
        self.events: list[tuple[float, str]] = []

    def add_state(self, *args) -> None: ...

    def add_image(self, *args) -> None: ...

    def add_gt_frame(self, *args) -> None: ...

    def add_command(self, *args) -> None: ...

    def add_stage(self, t: float, name: str) -> None:
        self.events.append((t, name))


# -- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [
    ({"force": (0.0, 20.0)}, "force must be 3 finite"),
    ({"force": (0.0, math.nan, 0.0)}, "force must be 3 finite"),
    ({"force": ("a", "b", "c")}, "force must be 3 finite"),
    ({"duration_s": 0.0}, "duration_s must be > 0"),
    ({"duration_s": math.inf}, "duration_s must be > 0"),
    ({"delay_s": -0.1}, "delay_s must be >= 0"),
    ({"link": ""}, "link must be a robot link's name"),
    ({"link": 5}, "link must be a robot link's name"),
    ({"trigger": "sometime"}, "trigger 'sometime'"),
    ({"trigger": "phase:"}, "trigger 'phase:'"),
])
def test_disturbance_validation(kw, match):
    args = {"force": (0.0, 20.0, 0.0), "duration_s": 0.5, **kw}
    with pytest.raises(ValueError, match=match):
        Disturbance(**args)


def test_disturbance_normalises_the_force_and_names_its_phase():
    d = Disturbance(np.array([1, 2, 3]), 0.2, trigger="phase:flip")
    assert d.force == (1.0, 2.0, 3.0) and all(type(v) is float for v in d.force)
    assert d.phase == "flip" and Disturbance((0, 0, 1), 0.2).phase is None
    assert d.link == "panda_link5" and d.link in ROBOT_LINKS


def test_env_checks_phase_triggers_against_the_task():
    env = TaskEnv(make_task("push-and-flip"), "pybullet", render=False)
    with pytest.raises(ValueError, match="no phase 'insert'; phases are"):
        env.set_disturbance(Disturbance((0, 20, 0), 0.5, trigger="phase:insert"))
    with pytest.raises(TypeError):
        env.set_disturbance({"force": (0, 20, 0)})
    with pytest.raises(ValueError, match="unknown link 'panda_hand'; links are .*panda_link5"):
        env.set_disturbance(Disturbance((0, 20, 0), 0.5, link="panda_hand"))
    env.set_disturbance(Disturbance((0, 20, 0), 0.5, trigger="phase:flip"))
    env.set_disturbance(None)
    assert env.disturbance is None


@pytest.mark.parametrize("backend", BACKENDS)
def test_apply_link_force_validation(backend):
    be = make_backend(backend)
    try:
        be.reset()
        with pytest.raises(ValueError, match="unknown robot link 'hand'; links are .*panda_link5"):
            be.apply_link_force("hand", np.zeros(3))
        with pytest.raises(ValueError, match="force must be 3 finite"):
            be.apply_link_force("panda_link5", np.array([0.0, np.inf, 0.0]))
        with pytest.raises(ValueError, match="point must be 3 finite"):
            be.apply_link_force("panda_link5", np.zeros(3), np.zeros(2))
        with pytest.raises(ValueError, match="unknown robot link"):
            be.link_com("hand")
    finally:
        be.close()


# -- the backends ----------------------------------------------------------------------------------
def _joint_velocities(backend: str, push, steps: int = 6) -> np.ndarray:
    """dq after each of ``steps`` zero-torque steps from rest; ``push(be, k)`` before step k."""
    be = make_backend(backend)
    try:
        be.reset()
        out = []
        for k in range(steps):
            push(be, k)
            be.step(np.zeros(7))
            out.append(be.read().dq)
        return np.array(out)
    finally:
        be.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("at_point", [False, True])
def test_a_link_force_acts_for_one_step_only(backend, at_point):
    F = np.array([0.0, 50.0, 0.0])

    def once(be, k):
        if k == 0:
            be.apply_link_force("panda_link5", F, be.link_com("panda_link5") if at_point else None)

    base = _joint_velocities(backend, lambda be, k: None)
    d = _joint_velocities(backend, once) - base
    assert np.linalg.norm(d[0]) > 1e-3, "the push changed the joint velocities"
    # An impulse of F * dt: the velocity change stays that of the first step (no force after it).
    assert np.allclose(d[-1], d[0], atol=0.05 * np.abs(d[0]).max())
    # Joint 1 (vertical axis) turns the forearm toward +y: positive rotation about z.
    assert d[0][0] > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_link_force_at_the_centre_of_mass_is_the_default(backend):
    F = np.array([0.0, 0.0, 30.0])
    default = _joint_velocities(backend, lambda be, k: be.apply_link_force("panda_link3", F), 3)
    at_com = _joint_velocities(
        backend, lambda be, k: be.apply_link_force("panda_link3", F, be.link_com("panda_link3")), 3)
    assert np.allclose(default, at_com, atol=1e-6)


# -- the environment's window ------------------------------------------------------------------------
def _hold_with_push(backend: str, disturbance: Disturbance | None, steps: int = 75):
    """Hold the start pose of push-and-flip (free space, 15 cm above the table) for ``steps``
    control periods; returns the env, per-step rows (t, TCP xyz, link-5 centre, |F| of the F/T),
    the recorder's events and the number of ticks the push was applied."""
    env = TaskEnv(make_task("push-and-flip"), backend, render=False, ft_noise=(0.0, 0.0),
                  disturbance=disturbance)
    log = EventLog()
    obs, _ = env.reset(seed=0, recorder=log)
    calls = []
    apply = env.be.apply_link_force

    def counted(link, force, point=None):
        calls.append(float(env.be.t))
        apply(link, force, point)

    env.be.apply_link_force = counted
    cmd = motion(*pose7_split(obs["tcp_pose"]))
    rows = []
    for _ in range(steps):
        obs, *_ = env.step(cmd)
        rows.append((obs["t"], *env.be.tcp_pose()[0], *env.be.link_com("panda_link5"),
                     float(np.linalg.norm(obs["wrench"][:3]))))
    return env, np.array(rows), log.events, calls


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_push_on_the_forearm_moves_the_arm_its_way_and_stops_with_the_window(backend):
    d = Disturbance((0.0, 20.0, 0.0), 0.5, trigger="time", delay_s=0.3)
    env, rows, events, calls = _hold_with_push(backend, d)
    try:
        t = rows[:, 0]
        assert env.disturbance_window == pytest.approx((0.3, 0.8), abs=1e-9)
        assert len(calls) == 500 and calls[0] == pytest.approx(0.3, abs=1e-6)
        assert calls[-1] == pytest.approx(0.799, abs=1e-6)
        assert [name for _, name in events if name.startswith("disturbance")] == [
            "disturbance:on", "disturbance:off"]
        on = [tt for tt, n in events if n == "disturbance:on"][0]
        off = [tt for tt, n in events if n == "disturbance:off"][0]
        assert on == pytest.approx(0.3, abs=1e-6) and off == pytest.approx(0.8, abs=1e-6)
        before = rows[np.searchsorted(t, 0.28)]
        during = rows[np.searchsorted(t, 0.78)]
        after = rows[-1]  # 0.7 s after the window
        dtcp, dlink = during[1:4] - before[1:4], during[4:7] - before[4:7]
        # +y push: the forearm and (through the joints, against the Cartesian impedance) the TCP
        # give way along +y by millimetres, hardly at all along x and z.
        assert dlink[1] > 1e-3 and dtcp[1] > 1e-3
        assert abs(dtcp[0]) < 3e-4 and abs(dtcp[2]) < 3e-4
        # The effect ends with the window: the controller brings the TCP back.
        assert np.linalg.norm(after[1:4] - before[1:4]) < 2e-4
        assert np.linalg.norm(after[4:7] - before[4:7]) < 2e-4
        # The push is on the arm, not the tool: the F/T sensor reads ~0 N in free space (only
        # the tool's inertia at the force's on/off steps).
        assert rows[:, 7].max() < 1.0
        assert np.median(rows[(t > 0.4) & (t < 0.78), 7]) < 0.1
    finally:
        env.close()


def test_no_disturbance_and_an_untriggered_one_leave_the_window_empty():
    env, rows, events, calls = _hold_with_push("pybullet", None, steps=10)
    assert env.disturbance_window is None and not calls
    env.close()
    # "contact" never fires in free space.
    env, rows, events, calls = _hold_with_push("pybullet", Disturbance((0, 20, 0), 0.1), steps=25)
    assert env.disturbance_window is None and not calls
    assert not [n for _, n in events if n.startswith("disturbance")]
    env.close()


def test_set_disturbance_takes_effect_at_the_next_reset():
    env = TaskEnv(make_task("push-and-flip"), "pybullet", render=False)
    try:
        obs, _ = env.reset(seed=0)
        cmd = motion(*pose7_split(obs["tcp_pose"]))
        env.set_disturbance(Disturbance((0, 20, 0), 0.1, trigger="time", delay_s=0.0))
        for _ in range(5):
            env.step(cmd)
        assert env.disturbance_window is None, "not in the episode already running"
        obs, _ = env.reset(seed=0)
        env.step(motion(*pose7_split(obs["tcp_pose"])))
        assert env.disturbance_window == pytest.approx((0.0, 0.1))
    finally:
        env.close()


class StateLog(EventLog):
    """Events plus the 1 kHz F/T force norm."""

    def __init__(self) -> None:
        super().__init__()
        self.forces: list[tuple[float, float]] = []

    def add_state(self, t, tcp_pose, tcp_twist, wrench, q, dq, gripper) -> None:
        self.forces.append((t, float(np.linalg.norm(wrench[:3]))))


def test_a_push_after_first_contact_and_the_expert_still_flips():
    """The robustness experiment in small: 20 N sideways on the forearm for 0.5 s, 0.5 s after the
    finger first touches the box (the trigger reads the same F/T force the recorder gets)."""
    from fp_adapter_sims.experts import run_expert

    env = TaskEnv(make_task("push-and-flip"), "pybullet", render=False,
                  disturbance=Disturbance((0.0, 20.0, 0.0), 0.5))
    log = StateLog()
    try:
        _, info = run_expert(env, 0, recorder=log)
        assert info["success"], (info["stages"], env.faults)
        forces = np.array(log.forces)
        t_contact = forces[np.argmax(forces[:, 1] > 2.0), 0]
        assert env.disturbance_window == pytest.approx((t_contact + 0.5, t_contact + 1.0), abs=1e-6)
        names = [n for _, n in log.events]
        assert names.index("disturbance:on") < names.index("disturbance:off")
    finally:
        env.close()
