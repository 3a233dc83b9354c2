"""Issue 13, "safe and honest under faults", the policy side: a failing global policy is backed
off (not relaunched every millisecond) and, when it keeps failing, stops the run with a reason; a
late and malformed chunk is reported as malformed; the first inference is abandoned at the
validation deadline; a zero quaternion is rejected without a numpy warning; a local policy that
cannot run on the global policy's phi is an exit-2 error at validation, and a force-policy trial
whose local policy never produced a valid output is scored as a failure; wrap evaluates on
held-out seeds and warns when they overlap the demonstrations in use."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from fp_adapter.cli import main
from fp_adapter.data.seeds import TEST_SEED_START, overlap_warning
from fp_adapter.evaluation.rollout import RolloutConfig, make_env, run_trial
from fp_adapter.evaluation.scheduler_replay import InconsistentChunkPolicy, ReferencePath
from fp_adapter.learning.local_checkpoint import save_checkpoint
from fp_adapter.learning.local_dataset import DerivedPhi
from fp_adapter.learning.local_network import LocalPolicyConfig, LocalPolicyNet
from fp_adapter.plugins.global_policy import adapt, validate_policy
from fp_adapter.plugins.manager import PluginError
from fp_adapter.runtime.action_chunk import ActionChunk
from fp_adapter.runtime.policies import Observation
from fp_adapter.runtime.robot_interface import SimRobot
from fp_adapter.runtime.runners import SimulatedRunner
from fp_adapter.runtime.scheduler import Scheduler, SchedulerConfig

ROOT = Path(__file__).resolve().parents[1]
HOLD = ROOT / "tests" / "plugin_examples" / "hold.py"


class NanAfter:
    """Good chunks for the first ``good`` calls, then NaN positions (or an exception)."""

    def __init__(self, good: int, raise_: bool = False) -> None:
        self.inner = InconsistentChunkPolicy(seed=0, jitter_s=0.0, offset_m=0.0)
        self.good, self.raise_ = good, raise_
        self.launches: list[float] = []

    def reset(self) -> None:
        self.inner.reset()
        self.launches = []

    def __call__(self, obs):
        self.launches.append(obs.t)
        ch = self.inner(obs)
        if len(self.launches) <= self.good:
            return ch
        if self.raise_:
            raise ConnectionError("policy server returned 500 (injected)")
        poses = ch.poses.copy()
        poses[2, 0] = np.nan
        return ActionChunk(t=ch.t, poses=poses, t_obs=ch.t_obs)


def _drive(sched, runner, seconds: float, stop: bool = False) -> None:
    """The control loop (at the scheduler's ``dt_control``) on an ideal robot that is where it
    was commanded."""
    pose, twist, wrench = ReferencePath().poses(np.array([0.0]))[0], np.zeros(6), np.zeros(6)
    dt = sched.config.dt_control
    for k in range(int(round(seconds / dt))):
        t = k * dt
        out = sched.tick(t, pose, twist, wrench)
        if stop and sched.stop_reason is not None:
            return
        runner.poll(t)
        pose, twist = np.array(out.command.pose), np.array(out.command.twist)


#: a 200 Hz control loop: the launch cadence is what is tested, at a fifth of the 1 kHz cost
FAST = {"dtw_time": 1e-3, "dt_control": 0.005}


def _run(policy, seconds: float, **cfg) -> Scheduler:
    sched = Scheduler(policy, config=SchedulerConfig(**FAST, **cfg))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.002)  # a fast policy server
    runner.reset()
    _drive(sched, runner, seconds)
    return sched


@pytest.mark.parametrize("raise_", [False, True])
def test_a_failing_global_policy_is_backed_off_not_hammered(raise_):
    seconds = 8.0
    normal = _run(NanAfter(good=10**6), seconds, fail_stop_s=60.0)
    pol = NanAfter(good=3, raise_=raise_)
    sched = _run(pol, seconds, fail_stop_s=60.0)
    n_normal, n_fail = normal.stats["global_launched"], sched.stats["global_launched"]
    assert n_normal >= 12  # the normal cadence (~2 Hz) for reference
    assert n_fail <= 2 * n_normal, (n_fail, n_normal)  # the old code: one launch per ms
    assert sched.stats["global_failed"] == n_fail - 3 and sched.stats["global_valid"] == 3
    gaps = np.diff(pol.launches[3:])  # between failed calls
    backoff = np.minimum(0.1 * 2.0 ** np.arange(gaps.size), 2.0)  # retry_s doubling, capped
    assert np.all(gaps >= backoff - 1e-3), gaps
    assert np.all(np.diff(gaps[1:]) >= -1e-2), gaps  # growing (the first follows the 0.5 s rule)
    assert gaps[-1] == pytest.approx(2.0, abs=0.01) and gaps.max() <= 2.0 + 0.01  # the cap


def test_a_policy_that_keeps_failing_stops_the_run_with_a_reason():
    pol = NanAfter(good=2)
    sched = Scheduler(pol, config=SchedulerConfig(**FAST, fail_stop_s=2.0))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.002)
    runner.reset()
    _drive(sched, runner, 6.0)
    reason = sched.stop_reason
    assert reason is not None and "global policy kept failing" in reason and "NaN" in reason
    n = len(pol.launches)
    t_first_fail = pol.launches[2]
    assert pol.launches[-1] - t_first_fail >= 2.0 - 1e-3  # only after the documented limit
    assert not sched.launch_due("global", 6.0)  # nothing more is launched
    assert sched.stats["global_launched"] == n
    assert any(e[1] == "policy_failing" for e in sched.events)


def test_a_hung_global_policy_stops_the_run():
    pol = InconsistentChunkPolicy(seed=0)
    sched = Scheduler(pol, config=SchedulerConfig(**FAST, fail_stop_s=1.5))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.05 if i == 0 else 1e3)
    runner.reset()
    _drive(sched, runner, 4.0, stop=True)
    assert sched.stop_reason is not None and "has not returned" in sched.stop_reason


def test_a_late_and_malformed_chunk_is_reported_as_malformed():
    class LateBad(NanAfter):
        def __call__(self, obs):
            ch = super().__call__(obs)
            if len(self.launches) == 2:
                return ActionChunk(t=ch.t, poses=ch.poses[:, :6], t_obs=ch.t_obs)
            return ch

    pol = LateBad(good=10**6)
    sched = Scheduler(pol, config=SchedulerConfig(**FAST))
    runner = SimulatedRunner(sched, global_latency=lambda i: 1.5 if i == 1 else 0.05)
    runner.reset()
    _drive(sched, runner, 3.0)
    assert sched.stats["malformed"] == 1 and sched.stats["global_failed"] == 1
    msgs = [e[2] for e in sched.events if e[1] == "malformed_output"]
    assert len(msgs) == 1 and "poses has shape (10, 6)" in msgs[0] and "late" in msgs[0]


def _obs() -> Observation:
    pose = ReferencePath().poses(np.array([0.0]))[0]
    return Observation(0.0, pose, np.zeros(6), np.zeros(6), None, {})


def test_the_first_inference_is_abandoned_at_the_deadline():
    release = threading.Event()

    def hung(obs):
        release.wait(60.0)
        return {"poses": np.repeat(np.asarray(obs["tcp_pose"])[None], 10, axis=0), "dt": 0.1}

    try:
        with pytest.raises(PluginError, match=r"did not finish within the validation deadline of "
                                              r"0\.20 s \(--deadline\): abandoned it"):
            validate_policy(adapt(hung, "hung"), _obs(), "hung.py", deadline_s=0.2)
        assert not release.is_set(), "validation returned while the policy was still running"
    finally:
        release.set()


def test_a_zero_quaternion_is_rejected_without_a_numpy_warning():
    def zero_q(obs):
        poses = np.repeat(np.asarray(obs["tcp_pose"])[None], 10, axis=0)
        poses[4, 3:] = 0.0
        return {"poses": poses, "dt": 0.1}

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning would fail the test
        with pytest.raises(PluginError, match="malformed: a quaternion of the chunk is zero"):
            validate_policy(adapt(zero_q, "zq"), _obs(), "zq.py")


def test_a_late_and_malformed_first_chunk_reports_the_malformation():
    import time

    def slow_bad(obs):
        time.sleep(0.05)
        return {"poses": np.zeros((10, 6)), "dt": 0.1}

    with pytest.raises(PluginError, match=r"poses has shape \(10, 6\)"):
        validate_policy(adapt(slow_bad, "sb"), _obs(), "sb.py", deadline_s=0.3)


def test_wrap_rejects_a_120s_first_inference_with_exit_2(tmp_path):
    """The figure: a policy whose first call sleeps 120 s is rejected at the deadline (the test
    only checks that wrap returns at all, with exit 2 and the message; the subprocess would be
    killed at 100 s otherwise)."""
    f = tmp_path / "sleepy.py"
    f.write_text("import time\n\ndef policy(obs):\n    time.sleep(120)\n")
    r = subprocess.run([sys.executable, "-m", "fp_adapter", "wrap", str(f), "--deadline", "1",
                        "--max-seconds", "0.2"], capture_output=True, text=True, timeout=100)
    assert r.returncode == 2, r.stderr
    assert "did not finish within the validation deadline of 1.00 s" in r.stderr


def _tiny_ckpt(d: Path, phi: dict, training: dict | None = None) -> Path:
    torch.manual_seed(0)
    cfg = LocalPolicyConfig(image_size=16, widths=(4, 8, 8, 8), embed_dim=16, history=8,
                            horizon=4, gru_hidden=16, head_hidden=(16, 8), mip_hidden=32,
                            phi_dim=int(phi["dim"]))
    save_checkpoint(d, LocalPolicyNet(cfg), phi, {"demo_backend": "pybullet", **(training or {})})
    return d


def test_a_phi_mismatch_is_an_exit_2_error_at_validation(tmp_path, capsys):
    """A checkpoint trained on a 128-value policy phi with a policy that supplies derived phi
    (96 values): the shipped-checkpoint case of the issue."""
    ck = _tiny_ckpt(tmp_path / "ck", {"source": "policy", "dim": 128, "camera": "global",
                                      "policy": "plugins/vision_global.py: vision-global "
                                                "(fp_register_global_policies: policy "
                                                "'vision-global')"})
    rc = main(["wrap", str(HOLD), "--local", str(ck), "--max-seconds", "0.5", "--latency",
               "0.05"])
    out = capsys.readouterr()
    err = out.err.strip().splitlines()
    assert rc == 2 and out.out == "", out
    assert len(err) == 1, err
    assert (f"local policy {ck} needs phi of 128 values (trained on vision-global phi) but "
            f"global policy policy gives 96 values of derived phi") in err[0]
    assert "fp-adapter train" in err[0]


class _AlwaysFails:
    """A local policy that raises on every call (a broken local model)."""

    calls = 0

    def reset(self) -> None:
        pass

    def __call__(self, obs):
        self.calls += 1
        raise ValueError("phi has 96 values; this local policy was trained on 128")


def test_a_trial_whose_local_policy_never_worked_is_not_a_success():
    cfg = RolloutConfig(method="force-policy", image_size=16, cameras=("global",),
                        max_duration_s=0.6, latency_s=0.05, local_latency_s=0.005)
    env = make_env("flip", "pybullet", 16, ("global",))
    try:
        pol = adapt(lambda obs: {"poses": np.repeat(np.asarray(obs["tcp_pose"])[None], 10, 0),
                                 "dt": 0.1}, "hold")
        res = run_trial(pol, SimRobot(env), TEST_SEED_START, cfg, local=_AlwaysFails())
    finally:
        env.close()
    assert res.local_inference_errors >= 3 and res.success is False
    assert "produced no valid output" in res.local_fallback
    assert "phi has 96 values" in res.local_fallback
    assert set(res.stages.values()) == {0.0} and res.stages_measured is not None


def test_every_result_counts_local_errors_and_global_failures(capsys):
    rc = main(["wrap", str(HOLD), "--max-seconds", "0.3", "--latency", "0.05", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert res["local_inference_errors"] == 0 and res["global_inference_failures"] == 0
    assert res["policy_stops"] == 0 and res["per_trial"][0]["stop_reason"] is None


def test_a_nan_policy_stops_the_trial_with_the_reason_recorded():
    cfg = RolloutConfig(image_size=16, cameras=("global",), max_duration_s=8.0, latency_s=0.05,
                        scheduler=SchedulerConfig(dtw_time=1e-3, fail_stop_s=1.0))
    env = make_env("flip", "pybullet", 16, ("global",))
    calls = []

    def nan_after_one(obs):
        calls.append(obs["t"])
        poses = np.repeat(np.asarray(obs["tcp_pose"])[None], 10, axis=0)
        if len(calls) > 1:
            poses[3, 1] = np.nan
        return {"poses": poses, "dt": 0.1}

    try:
        res = run_trial(adapt(nan_after_one, "nan"), SimRobot(env), TEST_SEED_START, cfg)
    finally:
        env.close()
    assert res.stop_reason is not None and "kept failing" in res.stop_reason
    assert res.sim_s < 4.0 and res.global_inference_failures == len(calls) - 1
    assert res.stop_reason in res.fault_messages


def test_wrap_uses_test_seeds_and_warns_on_overlap_with_the_demos(tmp_path, capsys):
    ck = _tiny_ckpt(tmp_path / "ck", DerivedPhi().describe(),
                    {"demo_seeds": [TEST_SEED_START, TEST_SEED_START + 5]})
    rc = main(["wrap", str(HOLD), "--local", str(ck), "--max-seconds", "0.3", "--latency",
               "0.05", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    res = json.loads(out.out)
    assert res["seed"] == TEST_SEED_START and res["per_trial"][0]["seed"] == TEST_SEED_START
    assert res["seed_warning"] is not None and f"{TEST_SEED_START} (demonstrations of the local " \
                                                 f"policy {ck})" in res["seed_warning"]
    assert "fp-adapter: warning: evaluation seeds overlap" in out.err
    assert res["validation"]["local"]["phi_dim"] == DerivedPhi().dim
    rc = main(["wrap", str(HOLD), "--max-seconds", "0.3", "--latency", "0.05", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["seed_warning"] is None


def test_overlap_warning_for_recorded_and_unrecorded_seeds():
    assert overlap_warning([20000, 20001], {"local policy a": [0, 1, 2]}) is None
    w = overlap_warning([3, 4, 5, 9], {"local policy a": [1, 3, 4, 5, 7]})
    assert w is not None and "3-5 (demonstrations of the local policy a)" in w
    w = overlap_warning([3, 20000], {"global policy g": None})
    assert w is not None and "3 (the demonstration range 0-9999" in w and "g records no" in w
    assert overlap_warning([20000], {"global policy g": None}) is None
