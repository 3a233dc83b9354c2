"""The dual-policy asynchronous scheduler: global-only runs, fault injection, the blocking baseline,
real threads, and the router hand-over with a local policy."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from fp_adapter.evaluation.scheduler_replay import InconsistentChunkPolicy, ReferencePath, run_replay
from fp_adapter.runtime.action_chunk import ActionChunk
from fp_adapter.runtime.chunk_merging import MERGERS
from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.runtime.policies import LocalAction
from fp_adapter.runtime.router import RouterConfig, router_config
from fp_adapter.runtime.runners import SimulatedRunner, ThreadedRunner
from fp_adapter.runtime.scheduler import Scheduler, SchedulerConfig
from fp_adapter.spatial import matrix_to_quat

DOWN_Q = matrix_to_quat(np.diag([1.0, -1.0, -1.0]))


class Kinematic:
    """An ideal robot: it is where it was commanded; optionally a floor at z_floor it cannot pass
    (pressing into it reports 2000 N/m of penetration as force, robot on environment)."""

    def __init__(self, pose, z_floor=-math.inf, wrench=None):
        self.pose = np.array(pose, float)
        self.twist = np.zeros(6)
        self.wrench = np.zeros(6) if wrench is None else np.asarray(wrench, float)
        self.z_floor = z_floor
        self.fixed_wrench = wrench is not None

    def apply(self, cmd: MotionForceCommand):
        self.pose = np.array(cmd.pose, float)
        self.twist = np.array(cmd.twist, float)
        if self.pose[2] < self.z_floor:
            pen = self.z_floor - self.pose[2]
            self.pose[2] = self.z_floor
            self.twist[2] = 0.0
            if not self.fixed_wrench:
                self.wrench = np.array([0, 0, -2000.0 * pen, 0, 0, 0])
        elif not self.fixed_wrench:
            self.wrench = np.zeros(6)


def drive(sched, runner, robot, seconds, dt=1e-3):
    """The 1 kHz loop: tick, then let the runner deliver / launch; returns the outputs."""
    outs = []
    for k in range(int(round(seconds / dt))):
        t = k * dt
        out = sched.tick(t, robot.pose, robot.twist, robot.wrench)
        runner.poll(t)
        robot.apply(out.command)
        outs.append(out)
    return outs


def jumps_mm(outs, axes=slice(0, 3)):
    p = np.array([o.command.pose[axes] for o in outs])
    return 1e3 * np.linalg.norm(np.diff(p, axis=0), axis=1)


def start_pose():
    return ReferencePath().poses(np.array([0.0]))[0]


def test_global_only_run_is_smooth_timestamped_and_stays_global():
    pol = InconsistentChunkPolicy(seed=1)
    sched = Scheduler(pol, config=SchedulerConfig(dtw_time=1e-3))
    runner = SimulatedRunner(sched, global_latency=pol.latency)
    runner.reset()
    outs = drive(sched, runner, Kinematic(start_pose()), 3.0)
    st = sched.stats
    assert st["global_applied"] >= 6 and st["router_switches"] == 0
    assert all(st[k] == 0 for k in ("inference_errors", "malformed", "nonfinite", "workspace",
                                    "deadline_misses", "command_errors", "planner_failures"))
    assert jumps_mm(outs).max() < 1.0
    assert all(o.authority == "global" and not any(o.command.force_axes) for o in outs)
    # Every output names the observation its plan came from, which precedes it.
    planned = [o for o in outs if o.source == "global"]
    assert planned and all(o.t_obs <= o.t + 1e-12 for o in planned)
    assert len({o.t_obs for o in planned}) >= 6
    # The robot followed the task: it moved forward along the path.
    assert outs[-1].command.pose[0] - outs[0].command.pose[0] > 0.02


def test_replay_is_reproducible():
    a = run_replay("dtw", backend="kinematic", duration_s=2.0)
    b = run_replay("dtw", backend="kinematic", duration_s=2.0)
    assert np.array_equal(a["_log"][:, :13], b["_log"][:, :13])
    assert a["sparc"] == b["sparc"] and a["stats"] == b["stats"]


@pytest.mark.parametrize("mode", sorted(MERGERS))
def test_every_mode_runs_behind_the_same_interface(mode):
    for interp in ("ruckig", "linear"):
        r = run_replay(f"{mode}+{interp}", backend="kinematic", duration_s=2.5)
        assert r["stats"]["global_applied"] >= 2
        assert r["max_step_jump_mm"] < 1.0
        assert math.isfinite(r["sparc"]) and math.isfinite(r["jerk"])
        if mode == "sequential":
            assert r["stats"]["hold_steps"] > 10  # it waits for every inference


class FaultyPolicy:
    """Good chunks, except on the calls listed in `faults` (call index -> kind)."""

    def __init__(self, faults, seed=0):
        self.inner = InconsistentChunkPolicy(seed=seed, jitter_s=0.0, offset_m=0.0)
        self.faults = faults
        self.calls = 0

    def reset(self):
        self.inner.reset()
        self.calls = 0

    def __call__(self, obs):
        kind = self.faults.get(self.calls) if not callable(self.faults) else self.faults(self.calls)
        self.calls += 1
        ch = self.inner(obs)
        t, poses = ch.t.copy(), ch.poses.copy()
        if kind == "raise":
            raise RuntimeError("CUDA out of memory (injected)")
        if kind == "nan":
            poses[3, 0] = np.nan
        elif kind == "shape":
            poses = poses[:, :6]
        elif kind == "quat":
            poses[2, 3:] = 0.0
        elif kind == "time":
            t = t[::-1].copy()
        elif kind == "workspace":
            poses[5, 2] = 5.0
        elif kind == "future":
            return ActionChunk(t=t + 1.0, poses=poses, t_obs=obs.t + 1.0)
        elif kind == "not_a_chunk":
            return {"actions": poses}
        return ActionChunk(t=t, poses=poses, t_obs=ch.t_obs)


def test_every_fault_is_counted_logged_and_kept_from_the_controller():
    kinds = ["raise", "nan", "shape", "quat", "time", "workspace", "future", "not_a_chunk",
             "late"]
    # every other call is good, so that no failing streak triggers the back-off / stop
    faults = {2 * i + 1: k for i, k in enumerate(kinds)}
    pol = FaultyPolicy(faults)
    sched = Scheduler(pol, config=SchedulerConfig(dtw_time=1e-3, retry_s=0.05))
    lat = lambda i: 1.2 if faults.get(i) == "late" else 0.1  # noqa: E731 - deadline is 1.0 s
    runner = SimulatedRunner(sched, global_latency=lat)
    runner.reset()
    outs = drive(sched, runner, Kinematic(start_pose()), 8.0)
    assert pol.calls > 2 * len(kinds), "every fault was injected"
    st = sched.stats
    assert st["inference_errors"] == 1
    assert st["nonfinite"] == 1
    assert st["malformed"] == 5  # shape, quaternion, time order, future t_obs, not a chunk
    assert st["workspace"] == 1
    assert st["deadline_misses"] == 1
    assert st["global_failed"] == 8 and st["global_late"] == 1 and sched.stop_reason is None
    kinds_logged = {e[1] for e in sched.events}
    assert {"inference_error", "nonfinite_output", "malformed_output", "workspace_output",
            "deadline_miss"} <= kinds_logged
    # Nothing non-finite or out of the workspace was ever commanded, and no jump.
    P = np.array([o.command.pose for o in outs])
    assert np.all(np.isfinite(P)) and P[:, 2].max() < 1.0
    assert jumps_mm(outs).max() < 1.0
    assert st["global_applied"] >= 3  # it recovered with the good chunks after the faults


def test_last_valid_plan_is_executed_then_the_pose_held():
    pol = FaultyPolicy(lambda i: None if i == 0 else "raise")
    sched = Scheduler(pol, config=SchedulerConfig(dtw_time=1e-3))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.05)
    runner.reset()
    outs = drive(sched, runner, Kinematic(start_pose()), 3.0)
    # 0.55 s, then backed off 0.1, 0.2, 0.4, 0.8 s: five errors in 3 s, not one per retry_s
    assert sched.stats["global_applied"] == 1 and sched.stats["inference_errors"] == 5
    assert sched.stats["hold_steps"] > 50
    # The first chunk (1 s long, observed at t = 0) was played to its end, then held there.
    first = pol.inner.path.poses(0.1 * np.arange(10))[-1]
    end = outs[-1].command
    assert np.linalg.norm(end.pose[:3] - first[:3]) < 1e-4
    assert np.abs(end.twist).max() < 1e-6
    assert any(e[1] == "queue_empty" for e in sched.events)


def test_sequential_baseline_holds_still_while_the_policy_runs():
    pol = InconsistentChunkPolicy(seed=0, latency_s=(0.3, 0.3))
    sched = Scheduler(pol, config=SchedulerConfig(mode="sequential", interpolation="linear"))
    runner = SimulatedRunner(sched, global_latency=pol.latency)
    runner.reset()
    outs = drive(sched, runner, Kinematic(start_pose()), 2.0)
    v = np.array([np.linalg.norm(o.command.twist[:3]) for o in outs])
    # Waits 0.3 s for the first chunk (the result is used at the next 50 Hz step, 0.32 s), plays
    # its 0.92 s on the grid without waiting, then waits 0.3 s again for the next inference.
    moving = np.nonzero(np.diff((v > 0).astype(int)))[0] + 1
    assert moving.tolist() == [320, 1240, 1540]
    assert sched.stats["global_launched"] == 2


def test_real_threads_never_block_the_control_loop():
    """Behaviour, not the clock: the first global inference blocks until the control loop has
    completed 300 more ticks; a tick that waited for inference would deadlock (the policy would
    return only at its 10 s safety timeout, and ``released_by_loop`` would stay False)."""
    import threading

    class Gated:
        def __init__(self):
            self.inner = InconsistentChunkPolicy(seed=0)
            self.entered, self.gate = threading.Event(), threading.Event()
            self.released_by_loop = False

        def reset(self):
            self.inner.reset()

        def __call__(self, obs):
            if not self.entered.is_set():
                self.entered.set()
                self.released_by_loop = self.gate.wait(10.0)
            return self.inner(obs)

    policy = Gated()
    sched = Scheduler(policy, config=SchedulerConfig())
    robot = Kinematic(start_pose())
    outs, k, ticks_while_blocked = [], 0, 0
    with ThreadedRunner(sched):
        while k < 5000 and sched.stats["global_applied"] < 3:
            t = k * 1e-3  # the scheduler's clock: one tick per ms of episode time
            out = sched.tick(t, robot.pose, robot.twist, robot.wrench)
            robot.apply(out.command)
            outs.append(out)
            k += 1
            if policy.entered.is_set() and not policy.gate.is_set():
                ticks_while_blocked += 1
                if ticks_while_blocked >= 300:
                    policy.gate.set()
            time.sleep(2e-4)  # let the inference worker run (its pacing, not an assertion)
    st = sched.stats
    assert policy.released_by_loop and ticks_while_blocked == 300
    assert st["global_applied"] >= 3 and st["inference_errors"] == 0
    assert st["deadline_misses"] == 0 and st["malformed"] == 0
    assert jumps_mm(outs).max() < 1.0


class ScriptedLocal:
    """A local policy stand-in: force on the TCP z axis (5 N, pointing into the floor) flagged
    between 1.0 s and 2.5 s, its motion chunk a slow slide along TCP x."""

    def __init__(self, mask_from=1.0, mask_to=2.5, p_on=0.9):
        self.mask_from, self.mask_to, self.p_on = mask_from, mask_to, p_on

    def reset(self):
        pass

    def __call__(self, obs):
        on = self.mask_from <= obs.t < self.mask_to
        p = np.array([0.05, 0.05, self.p_on if on else 0.05, 0.05, 0.05, 0.05])
        n = 10
        d = np.zeros((n, 7))
        d[:, 0] = 0.01 * 0.02 * np.arange(n)  # 1 cm/s along TCP x
        d[:, 3] = 1.0
        return LocalAction.from_deltas(obs.t, obs.tcp_pose, obs.t + 0.02 * np.arange(n), d,
                                       frame=[1, 0, 0, 0], mask_prob=p, wrench=[0, 0, 5, 0, 0, 0])


class Descend:
    """Global policy: go down at 1 cm/s from wherever the robot is (it will meet the floor)."""

    def reset(self):
        pass

    def __call__(self, obs):
        t = obs.t + 0.1 * np.arange(10)
        poses = np.tile(obs.tcp_pose, (10, 1))
        poses[:, 2] -= 0.01 * 0.1 * np.arange(10)
        poses[:, 3:] = DOWN_Q
        return ActionChunk(t=t, poses=poses, t_obs=obs.t)


def test_local_authority_hand_over_and_force_axes_reset():
    z_floor = 0.295
    robot = Kinematic(np.r_[0.5, 0.0, 0.30, DOWN_Q], z_floor=z_floor)
    cfg = SchedulerConfig(dtw_time=1e-3, router=RouterConfig(engage_s=0.2, release_s=0.5))
    sched = Scheduler(Descend(), ScriptedLocal(), config=cfg)
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.1, local_latency=lambda i: 0.01)
    runner.reset()
    outs, meas = [], []
    for k in range(4000):
        t = k * 1e-3
        meas.append(robot.pose.copy())
        out = sched.tick(t, robot.pose, robot.twist, robot.wrench)
        runner.poll(t)
        robot.apply(out.command)
        outs.append(out)
    ts = np.array([o.t for o in outs])
    local = np.array([o.authority == "local" for o in outs])
    t_on, t_off = ts[np.argmax(local)], ts[len(local) - 1 - np.argmax(local[::-1])]
    assert 1.2 <= t_on <= 1.3 and 2.95 <= t_off <= 3.1  # engage 0.2 s, release 0.5 s (+ latency)
    z_axis = (False, False, True, False, False, False)
    for o in outs:
        if o.authority == "local":
            assert o.command.force_axes == z_axis
            assert np.allclose(o.command.wrench, [0, 0, 5, 0, 0, 0])
            # the force frame is the TCP's: z along world -z
            assert np.allclose(o.command.force_frame, DOWN_Q, atol=1e-6) or \
                np.allclose(o.command.force_frame, -DOWN_Q, atol=1e-6)
        else:
            assert o.command.force_axes == (False,) * 6 and not np.any(o.command.wrench)
    st = sched.stats
    assert st["router_switches"] == 2 and st["local_applied"] > 50
    # Motion axes: no jump at either switch, accelerations continuous (jerk-limited).
    assert jumps_mm(outs, slice(0, 2)).max() < 0.5
    acc = np.array([o.command.accel[:2] for o in outs])
    assert np.abs(np.diff(acc, axis=0)).max() <= 20.0 * 1e-3 * (1 + 1e-6)
    # The force axis target tracked the measured pose, so the release starts where the robot is.
    i_off = int(np.argmax(ts > t_off))
    cmd_z = np.array([o.command.pose[2] for o in outs])
    assert abs(cmd_z[i_off] - meas[i_off][2]) < 0.5e-3
    assert abs(cmd_z[i_off] - cmd_z[i_off - 1]) < 0.5e-3


def _local_span_x(motion: str) -> tuple[list, dict]:
    """The hand-over run above with ``RouterConfig.motion``: the outputs under local authority
    and the scheduler's counters."""
    robot = Kinematic(np.r_[0.5, 0.0, 0.30, DOWN_Q], z_floor=0.295)
    cfg = SchedulerConfig(dtw_time=1e-3, router=RouterConfig(engage_s=0.2, release_s=0.5,
                                                             motion=motion))
    sched = Scheduler(Descend(), ScriptedLocal(), config=cfg)
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.1, local_latency=lambda i: 0.01)
    runner.reset()
    outs = []
    for k in range(4000):
        t = k * 1e-3
        out = sched.tick(t, robot.pose, robot.twist, robot.wrench)
        runner.poll(t)
        robot.apply(out.command)
        outs.append(out)
    return [o for o in outs if o.authority == "local"], dict(sched.stats)


def test_global_motion_router_keeps_the_global_chunks_on_the_motion_axes():
    """Under local authority the paper's router plays the local chunk (a 1 cm/s slide along x);
    ``motion="global"`` keeps the global policy's (x held) and still takes the local policy's
    frame, mask and wrench."""
    local_outs, local_st = _local_span_x("local")
    glob_outs, glob_st = _local_span_x("global")
    assert len(glob_outs) == len(local_outs) > 1000  # the same hand-over times
    slide = lambda outs: outs[-1].command.pose[0] - outs[0].command.pose[0]  # noqa: E731
    assert slide(local_outs) > 0.01 and abs(slide(glob_outs)) < 1e-3
    assert local_st["local_applied"] > 50 and glob_st["local_applied"] == 0
    assert glob_st["global_applied"] > local_st["global_applied"]
    for o in glob_outs:
        assert o.command.force_axes == (False, False, True, False, False, False)
        assert np.allclose(o.command.wrench, [0, 0, 5, 0, 0, 0])
    assert RouterConfig(motion="global").name == "global-motion"
    assert router_config("global-motion").contact_gate_n == 1.0
    with pytest.raises(ValueError, match="motion must be one of"):
        RouterConfig(motion="both")


def test_unintended_contact_keeps_authority_global():
    # A hard contact is felt (30 N) but the local policy does not flag it: no force control.
    robot = Kinematic(start_pose(), wrench=[0, 0, -30.0, 0, 0, 0])
    pol = InconsistentChunkPolicy(seed=0)
    sched = Scheduler(pol, ScriptedLocal(p_on=0.3), config=SchedulerConfig(dtw_time=1e-3))
    runner = SimulatedRunner(sched, global_latency=pol.latency, local_latency=lambda i: 0.01)
    runner.reset()
    outs = drive(sched, runner, robot, 3.0)
    assert sched.stats["local_received"] > 100
    assert all(o.authority == "global" and not any(o.command.force_axes) for o in outs)


def test_bad_local_outputs_are_rejected():
    class BadLocal(ScriptedLocal):
        def __call__(self, obs):
            a = super().__call__(obs)
            k = int(round(obs.t / 0.02)) % 4
            if k == 1:
                return LocalAction(a.t_obs, a.frame, np.full(6, 1.5), a.wrench, a.motion)
            if k == 2:
                return LocalAction(a.t_obs, a.frame, a.mask_prob, np.r_[0, 0, np.nan, 0, 0, 0],
                                   a.motion)
            if k == 3:
                return LocalAction(a.t_obs, a.frame, a.mask_prob, np.r_[0, 0, 500.0, 0, 0, 0],
                                   a.motion)
            return a
    robot = Kinematic(np.r_[0.5, 0.0, 0.30, DOWN_Q])
    # a flat 20 ms retry (no back-off growth): every output class keeps being exercised
    sched = Scheduler(Descend(), BadLocal(), config=SchedulerConfig(dtw_time=1e-3, retry_s=0.02,
                                                                    retry_max_s=0.02))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.1, local_latency=lambda i: 0.005)
    runner.reset()
    drive(sched, runner, robot, 2.0)
    st = sched.stats
    assert st["malformed"] > 20 and st["nonfinite"] > 10
    assert st["local_received"] - st["malformed"] - st["nonfinite"] > 10  # the good ones pass


def test_pybullet_replay_closes_the_loop_without_rejections():
    r = run_replay("dtw", backend="pybullet", duration_s=2.5)
    assert r["controller_rejections"] == 0 and not r["controller_fault"]
    assert r["max_step_jump_mm"] < 1.0
    assert r["stats"]["global_applied"] >= 4
    assert r["path_error_mm"] < 3.0
    assert r["tick_overhead_ms_p99"] < 3.0  # the bench reports the figure; this is a sanity bound


class Dash:
    """Asks to reach x = 0.6 m within 0.1 s from wherever the robot is (up to 1 m/s): beyond the
    planner's 0.3 m/s, so toppra re-times the chunk."""

    def reset(self):
        pass

    def __call__(self, obs):
        poses = np.tile(obs.tcp_pose, (6, 1))
        x0 = obs.tcp_pose[0]
        poses[:, 0] = [x0, 0.5 * (x0 + 0.6), 0.6, 0.6, 0.6, 0.6]
        return ActionChunk(t=obs.t + np.r_[0.0, 0.05, 0.1, 0.5, 1.0, 1.5], poses=poses,
                           t_obs=obs.t)


def test_a_chunk_beyond_the_limits_is_retimed_not_clipped():
    robot = Kinematic(np.r_[0.5, 0.0, 0.30, DOWN_Q])
    sched = Scheduler(Dash(), config=SchedulerConfig(dtw_time=1e-3))
    runner = SimulatedRunner(sched, global_latency=lambda i: 0.05)
    runner.reset()
    outs = drive(sched, runner, robot, 2.0)
    assert sched.stats["retimed"] >= 1 and sched.stats["infeasible"] == 0
    v = np.array([o.command.twist[0] for o in outs])
    assert v.max() <= 0.3 * (1 + 1e-6) and v.max() > 0.2  # used, but within the limit
    x = np.array([o.command.pose[0] for o in outs])
    assert abs(x[-1] - 0.6) < 1e-4 and x.max() <= 0.6 + 1e-4  # reached, without overshoot


def test_threaded_faults_are_counted_and_execution_goes_on():
    """Real threads on the scheduler's clock (1 ms of episode time per tick), no wall-clock
    assertion: the second call raises, the third returns only once the loop has run 0.4 s of
    scheduler time past its launch (deadline 0.25 s); every call returns before the loop's next
    tick once it is let go, and a due call starts before the next tick (the loop waits for both,
    so that a slow or loaded test machine changes neither when a call starts nor when it ends)."""
    import threading

    class Flaky:
        def __init__(self):
            self.inner = InconsistentChunkPolicy(seed=0)
            self.calls = 0
            self.gate = threading.Event()

        def reset(self):
            self.inner.reset()
            self.calls = 0

        def __call__(self, obs):
            self.calls += 1
            if self.calls == 2:
                raise ValueError("injected")
            if self.calls == 3:
                self.gate.wait(10.0)
            return self.inner(obs)

    def wait_for(cond, what: str) -> None:
        for _ in range(100_000):
            if cond():
                return
            time.sleep(1e-4)
        pytest.fail(f"{what} did not happen within 10 s of wall time")

    policy = Flaky()
    sched = Scheduler(policy, config=SchedulerConfig(global_deadline_s=0.25, retry_s=0.02))
    robot = Kinematic(start_pose())
    with ThreadedRunner(sched):
        for k in range(1200):
            t = k * 1e-3
            robot.apply(sched.tick(t, robot.pose, robot.twist, robot.wrench).command)
            launched = sched.stats["global_launched"]
            # a due call starts before the next tick (launch_due is re-read: a call that has just
            # failed is briefly due until finish() has set its back-off)
            wait_for(lambda n=launched, t=t: (sched.stats["global_launched"] > n
                                              or not sched.launch_due("global", t)),
                     "a due launch")
            req = sched._inflight["global"]
            if req is None:
                continue
            if req.rid == 3:  # the slow call: held while the loop runs on, then let go
                if t - req.t_launch < 0.4:
                    continue
                policy.gate.set()
            wait_for(lambda r=req: sched._inflight["global"] is not r, f"inference {req.rid}")
    st = sched.stats
    assert policy.gate.is_set() and policy.calls >= 4
    assert st["inference_errors"] == 1 and st["deadline_misses"] == 1
    assert st["global_applied"] >= 2  # call 1 and a call after the late one
    assert any(e[1] == "deadline_miss" for e in sched.events)
