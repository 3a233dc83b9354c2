"""Per-task controller limits: what each task declares, their checks, and what the rollout
commands and records."""

from __future__ import annotations

import numpy as np
import pytest

from fp_adapter.evaluation.rollout import RolloutConfig, resolve_contact_limits, run_trial
from fp_adapter.runtime.controller_types import (
    DEFAULT_MAX_CONTACT_WRENCH,
    DEFAULT_STIFFNESS,
    ControllerLimits,
    ControllerSettings,
    MotionForceCommand,
)
from fp_adapter.runtime.robot_interface import SimRobot
from fp_adapter_sims.tasks import TASKS
from fp_adapter_sims.tasks.base import ContactLimits
from fp_adapter_sims.tasks.plug import Plug
from fp_adapter_sims.tasks.scrape import ScrapeEasy, ScrapeHard


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_task_declares_limits_the_controller_accepts(name):
    lim = TASKS[name].contact_limits
    assert isinstance(lim, ContactLimits)
    lim.check_within(ControllerLimits(), name)
    cmd = MotionForceCommand(pose=[0.5, 0, 0.3, 1, 0, 0, 0], **lim.command_fields())
    assert cmd.max_force_axis_speed == lim.max_force_axis_speed
    assert np.array_equal(cmd.max_contact_wrench, lim.max_contact_wrench)


def test_plug_limits_let_the_impedance_beat_the_latch():
    lim = Plug.contact_limits
    resistance = 80.0  # N, the top of Plug.sample's 65-80 N
    lead = 0.025  # m, the most the expert's target runs ahead of the tip
    assert lim.stiffness[2] * lead >= resistance  # tool z is the insertion axis
    assert lim.stiffness[2] * 0.0114 == pytest.approx(resistance, rel=0.01)  # 11.4 mm at 7000 N/m
    # the motion wrench is clipped per force-frame axis: the axial push must pass on every axis
    assert min(lim.max_contact_wrench[:3]) > resistance
    assert ControllerSettings().fault_ratio * min(lim.max_contact_wrench[:3]) > 150.0
    assert DEFAULT_MAX_CONTACT_WRENCH[0] < resistance  # the global default could not


def test_scrape_limits_keep_the_fault_threshold_clear_of_the_band():
    ratio = ControllerSettings().fault_ratio
    for task in (ScrapeEasy, ScrapeHard):
        lim = task.contact_limits
        assert ratio * lim.max_contact_force_n > task.force_band_n[1] + 20.0, task.name
        assert lim.max_contact_force_n >= task.force_band_n[1]
    assert ScrapeHard.contact_limits.max_contact_force_n == 80.0
    assert ScrapeEasy.contact_limits.stiffness == tuple(DEFAULT_STIFFNESS)


def test_the_scrape_expert_commands_the_task_limits():
    from fp_adapter_sims.experts.scrape import ScrapeExpert

    class _Env:
        def __init__(self, task):
            self.task, self.params = task, {"hard": task.hard}

    for task in (ScrapeEasy(), ScrapeHard()):
        ex = ScrapeExpert()
        ex.reset(_Env(task), np.random.default_rng(0))
        assert tuple(ex.mcw) == task.contact_limits.max_contact_wrench


@pytest.mark.parametrize(("kw", "message"), [
    ({"stiffness": (1.0,) * 5}, "stiffness must be 6 finite numbers"),
    ({"stiffness": (-1.0,) + (1.0,) * 5}, "stiffness must be >= 0"),
    ({"max_contact_wrench": (50.0,) * 5 + (float("nan"),)}, "max_contact_wrench must be 6 finite"),
    ({"max_contact_wrench": (0.0,) * 6}, "max_contact_wrench must be > 0"),
    ({"max_force_axis_speed": (0.05,)}, "max_force_axis_speed must be 2"),
    ({"max_force_axis_speed": (0.05, -0.5)}, "max_force_axis_speed must be > 0"),
    ({"stiffness": "stiff"}, "stiffness must be 6 numbers"),
])
def test_contact_limits_are_validated(kw, message):
    with pytest.raises(ValueError, match=message):
        ContactLimits(**kw)


def test_limits_beyond_the_controller_are_refused_with_field_and_bound():
    lim = ContactLimits(max_contact_wrench=(130.0, 50.0, 50.0, 30.0, 30.0, 30.0))
    with pytest.raises(ValueError, match=r"plug: max_contact_wrench \[130.0.*limit \[120.0"):
        lim.check_within(ControllerLimits(), "plug")
    with pytest.raises(ValueError, match="stiffness"):
        ContactLimits(stiffness=(3e4,) * 3 + (300.0,) * 3).check_within(ControllerLimits(), "x")


def test_task_limits_and_overrides_resolve_with_their_source():
    task = Plug()
    lim, src = resolve_contact_limits(task, None, ControllerLimits())
    assert lim is Plug.contact_limits and src == "task:plug"
    lim, src = resolve_contact_limits(task, {"max_force_axis_speed": [0.01, 0.2]},
                                      ControllerLimits())
    assert src == "override" and lim.max_force_axis_speed == (0.01, 0.2)
    assert lim.stiffness == Plug.contact_limits.stiffness  # fields not overridden: the task's
    with pytest.raises(ValueError, match=r"override.*max_contact_wrench"):
        resolve_contact_limits(task, {"max_contact_wrench": [200.0] * 6}, ControllerLimits())
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['damping'\]"):
        RolloutConfig(controller_limits={"damping": [1.0] * 6})


class _Hold:
    """A global policy that holds the start pose."""

    def reset(self) -> None:
        pass

    def __call__(self, obs):
        from fp_adapter.runtime.action_chunk import ActionChunk

        return ActionChunk(t=obs.t + np.linspace(0.1, 1.0, 10),
                           poses=np.repeat(obs.tcp_pose[None], 10, axis=0), t_obs=obs.t)


def _sent(task: str, **kw) -> tuple[dict, list[MotionForceCommand]]:
    from fp_adapter.evaluation.rollout import make_env

    cmds: list[MotionForceCommand] = []
    cfg = RolloutConfig(task=task, image_size=16, cameras=("global",), max_duration_s=0.1,
                        latency_s=0.05, **kw)
    env = make_env(task, "pybullet", 16, ("global",))
    try:
        res = run_trial(_Hold(), SimRobot(env), 3, cfg,
                        on_step=lambda e, r, out: cmds.append(out.command))
    finally:
        env.close()
    return res, cmds


def test_the_rollout_commands_and_records_the_task_limits():
    res, cmds = _sent("plug")
    lim = Plug.contact_limits
    assert res.controller_limits == {**lim.to_json(), "source": "task:plug"}
    assert cmds and all(np.array_equal(c.stiffness, lim.stiffness)
                        and np.array_equal(c.max_contact_wrench, lim.max_contact_wrench)
                        and c.max_force_axis_speed == lim.max_force_axis_speed for c in cmds)
    assert res.free_space_engagements == 0 and res.engaged_without_contact_s == 0.0


def test_an_override_is_commanded_and_recorded():
    res, cmds = _sent("plug", controller_limits={"stiffness": [4000.0] * 3 + [250.0] * 3})
    assert res.controller_limits["source"] == "override"
    assert res.controller_limits["overridden"] == ["stiffness"]
    assert res.controller_limits["max_contact_wrench"] == list(
        Plug.contact_limits.max_contact_wrench)
    assert all(np.array_equal(c.stiffness, [4000.0] * 3 + [250.0] * 3) for c in cmds)
