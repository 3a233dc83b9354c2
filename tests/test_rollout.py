"""The rollout loop: TaskEnv + Scheduler at 1 kHz with inference on the simulated clock."""

from __future__ import annotations

import numpy as np
import pytest

from fp_adapter.evaluation.results import TrialResult
from fp_adapter.evaluation.rollout import (
    METHOD,
    PrivilegedFeed,
    RolloutConfig,
    evaluate,
    make_env,
    resolve_task,
    summarize,
)
from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter.plugins.manager import PluginInfo, make_plugin_manager
from fp_adapter.runtime.action_chunk import ActionChunk


class Recorder:
    """A global policy (scheduler protocol) that rises ``rise`` m over 1 s and records calls."""

    def __init__(self, rise: float = 0.01, z_goal: float | None = None) -> None:
        self.rise, self.z_goal = rise, z_goal
        self.calls: list[float] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1
        self.calls = []

    def __call__(self, obs):
        self.calls.append(obs.t)
        poses = np.repeat(obs.tcp_pose[None], 10, axis=0)
        if self.z_goal is None:
            poses[:, 2] += self.rise * np.linspace(0.1, 1.0, 10)
        else:
            poses[:, 2] = self.z_goal
        return ActionChunk(t=obs.t + np.linspace(0.1, 1.0, 10), poses=poses, t_obs=obs.t)


def _strip(trial: TrialResult) -> dict:
    return {k: v for k, v in trial.to_json().items() if k not in ("wall_s", "inference_s_mean")}


def _trials(rows: list[dict]) -> list[TrialResult]:
    """Trials from their JSON objects (task metrics as flat keys)."""
    return [TrialResult.from_json(r) for r in rows]


def test_injected_latency_is_on_the_simulated_clock_and_runs_are_reproducible():
    cfg = RolloutConfig(trials=1, seed=2, latency_s=0.6, image_size=32, cameras=("global",),
                        max_duration_s=2.5)
    pol = Recorder()
    a = evaluate(pol, cfg, policy_name="rec")
    calls = list(pol.calls)
    assert pol.resets == 1 and calls[0] == 0.0
    assert len(calls) >= 3 and np.all(np.diff(calls) >= 0.6 - 1e-9), calls
    b = evaluate(pol, cfg, policy_name="rec")
    assert _strip(a["per_trial"][0]) == _strip(b["per_trial"][0])
    tr = a["per_trial"][0]
    assert tr.sim_s == pytest.approx(2.5, abs=1e-3) and tr.inference_calls == len(calls)
    assert tr.scheduler["global_applied"] >= 2 and a["faults"] == 0
    assert a["method"] == METHOD and a["latency"] == 0.6 and a["stages"] == {"push": 0.0,
                                                                             "flip": 0.0}


def test_measured_latency_by_default_and_a_fault_ends_the_trial():
    pol = Recorder(z_goal=-0.03)  # 3 cm into the table: far beyond the max contact wrench
    res = evaluate(pol, RolloutConfig(trials=1, image_size=32, cameras=("global",),
                                      max_duration_s=6.0))
    tr = res["per_trial"][0]
    assert res["latency"] == "measured" and tr.inference_s_mean < 0.1
    assert tr.controller_fault is not None and "contact wrench" in tr.controller_fault
    assert tr.sim_s < 6.0, "the trial stopped at the fault"
    assert res["faults"] >= 1 and res["max_contact_force_n"] > 60.0


def test_summary_averages_accumulated_stages_with_half_credit():
    cfg = RolloutConfig(trials=3)
    base = {"sim_s": 1.0, "wall_s": 1.0, "controller_fault": None, "command_rejections": 0,
            "scheduler": {"inference_errors": 1}, "inference_calls": 3, "inference_s_mean": 0.01,
            "max_contact_force_n": 5.0}
    trials = [{**base, "seed": 0, "stages": {"push": 1.0, "flip": 1.0}, "success": True,
               "pushed_distance_cm": 0.0},
              {**base, "seed": 1, "stages": {"push": 1.0, "flip": 0.5}, "success": False,
               "pushed_distance_cm": 1.5, "controller_fault": "t=1s fault",
               "command_rejections": 2},
              {**base, "seed": 2, "stages": {"push": 0.0, "flip": 0.0}, "success": False,
               "pushed_distance_cm": 0.3, "max_contact_force_n": 12.0}]
    s = summarize(_trials(trials), cfg, "p", stage_names=("push", "flip"))
    assert s["stages"] == {"push": pytest.approx(2 / 3, abs=1e-4), "flip": 0.5}
    assert s["final"] == 0.5 and s["success_rate"] == pytest.approx(1 / 3, abs=1e-4)
    assert s["pushed_distance_cm"] == 0.6 and s["max_contact_force_n"] == 12.0
    assert s["faults"] == 3 and s["scheduler_faults"]["inference_errors"] == 3


def test_task_alias_and_errors():
    assert resolve_task("flip") == "push-and-flip" and resolve_task("plug") == "plug"
    with pytest.raises(ValueError, match="unknown task 'flop'; tasks are .*flip"):
        resolve_task("flop")
    with pytest.raises(ValueError, match="latency_s must be finite"):
        RolloutConfig(latency_s=-1.0)
    with pytest.raises(ValueError, match="unknown camera"):
        make_env("flip", "pybullet", cameras=("side",))
    with pytest.raises(RuntimeError, match="no simulated trial is running"):
        PrivilegedFeed()(0.0)


class _Backends:
    """A backend plug-in: PyBullet built through the registry (counted)."""

    def __init__(self) -> None:
        self.built = 0

    @hookimpl
    def fp_register_backends(self, register):
        def make(**config):
            from fp_adapter_sims.scenes import make_backend

            self.built += 1
            return make_backend("pybullet", **config)

        register("pybullet-plugin", make)


def test_plugin_backend_env_matches_the_built_in_reset():
    """A TaskEnv on a backend plug-in's factory resets exactly like the built-in one."""
    pm = make_plugin_manager(autoload=False)
    plug = _Backends()
    pm.add_plugin(plug, PluginInfo("backends-test", "file", __name__, __file__, None))
    a = make_env("push-and-flip", "pybullet", 32, None, pm)
    b = make_env("push-and-flip", "pybullet-plugin", 32, None, pm)
    try:
        assert a.backend_factory is None and b.backend_factory is not None
        oa, ia = a.reset(seed=5)
        ob, ib = b.reset(seed=5)
        assert plug.built == 1 and a.params == b.params
        for k in ("tcp_pose", "tcp_twist", "wrench", "q"):
            assert np.allclose(oa[k], ob[k]), k
        assert set(oa["images"]) == set(ob["images"]) == {"global", "wrist"}
        assert np.array_equal(oa["images"]["global"]["rgb"], ob["images"]["global"]["rgb"])
        assert ia["stages"] == ib["stages"] and ia["phase"] == ib["phase"]
        assert vars(a).keys() == vars(b).keys() - {"_factory"}
    finally:
        a.close()
        b.close()


def test_summary_averages_a_metric_over_the_trials_that_have_it():
    from fp_adapter.evaluation.rollout import RolloutConfig, summarize

    base = {"stages": {"contact": 1.0}, "success": True, "sim_s": 1.0, "wall_s": 1.0,
            "max_contact_force_n": 3.0, "controller_fault": None, "command_rejections": 0,
            "scheduler": {}, "inference_calls": 1, "inference_s_mean": 0.01}
    trials = [{**base, "seed": 0}, {**base, "seed": 1, "scrape_force_mean_n": 12.0},
              {**base, "seed": 2, "scrape_force_mean_n": 20.0}]
    out = summarize(_trials(trials), RolloutConfig(task="scrape-easy"), stage_names=("contact",))
    assert out["scrape_force_mean_n"] == 16.0 and out["final"] == 1.0


def test_summary_sums_free_space_engagements_and_records_limits_and_router():
    lim = {"stiffness": [5000.0] * 3 + [300.0] * 3, "max_contact_wrench": [50.0] * 3 + [30.0] * 3,
           "max_force_axis_speed": [0.05, 0.5], "source": "task:push-and-flip"}
    base = {"stages": {"push": 1.0, "flip": 1.0}, "success": True, "sim_s": 1.0, "wall_s": 1.0,
            "max_contact_force_n": 3.0, "controller_fault": None, "command_rejections": 0,
            "scheduler": {}, "inference_calls": 1, "inference_s_mean": 0.01,
            "controller_limits": lim, "engaged_without_contact_s": 0.0}
    trials = [{**base, "seed": 0, "free_space_engagements": 2},
              {**base, "seed": 1, "free_space_engagements": 0},
              {**base, "seed": 2, "free_space_engagements": 1, "engaged_without_contact_s": 0.6}]
    out = summarize(_trials(trials), RolloutConfig(method="force-policy"),
                    stage_names=("push", "flip"))
    assert out["free_space_engagements"] == 3  # summed, not averaged
    assert out["engaged_without_contact_s"] == 0.2  # mean s per trial
    assert out["controller_limits"] == lim
    assert (out["router"], out["contact_gate_n"]) == ("contact-gated", 1.0)
    paper = summarize(_trials(trials), RolloutConfig(method="force-policy", router="paper"))
    assert (paper["router"], paper["contact_gate_n"]) == ("paper", None)
    alone = summarize(_trials(trials), RolloutConfig(method="global+scheduler"))
    assert (alone["router"], alone["contact_gate_n"]) == (None, None)  # no local policy to route
    other = {**lim, "max_contact_wrench": [80.0] * 3 + [30.0] * 3}
    with pytest.raises(ValueError, match="different controller limits"):
        summarize(_trials([*trials, {**base, "seed": 3, "free_space_engagements": 0,
                                     "controller_limits": other}]), RolloutConfig())
    legacy = [{k: v for k, v in tr.items() if k not in ("free_space_engagements",
                                                         "controller_limits")} for tr in trials]
    out = summarize(_trials(legacy), RolloutConfig())
    assert "free_space_engagements" not in out and "controller_limits" not in out
