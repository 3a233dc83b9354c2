"""A robot in another process drives a trial through the public Robot protocol.

``fp_adapter_sims.robot_server`` serves a simulated task over the loopback protocol of
``fp_adapter.runtime.robot_wire``; the ``socket`` robot (registered by the built-in plug-in) is its
client. In stepped mode a trial over the socket must be the same, bit for bit, as the same trial
on ``SimRobot`` in this process; in realtime mode the server ticks at 1 kHz on its own clock and
the scheduler runs with the threaded runner.
"""

from __future__ import annotations

import socket

import numpy as np
import pytest

from fp_adapter.evaluation.rollout import RolloutConfig, make_robot, run_trial
from fp_adapter.plugins.manager import make_from_registry
from fp_adapter.runtime.action_chunk import ActionChunk
from fp_adapter.runtime.controller_types import CommandRejected, MotionForceCommand
from fp_adapter.runtime.robot_interface import RobotInterface, evaluator_of
from fp_adapter.runtime.robot_wire import (
    Message,
    WireError,
    command_arrays,
    command_from_arrays,
    encode,
    recv_message,
)
from fp_adapter_sims.robot_server import spawn_sim_server

LIMITS = {"stiffness": (3000.0,) * 3 + (200.0,) * 3,
          "max_contact_wrench": (50.0,) * 3 + (10.0,) * 3, "max_force_axis_speed": (0.05, 0.5)}


class Descend:
    """A global policy moving 3 cm/s in x and -5 cm/s in z from each observed pose."""

    def reset(self) -> None:
        pass

    def __call__(self, obs):
        t = obs.t + np.linspace(0.05, 0.5, 10)
        poses = np.repeat(obs.tcp_pose[None], 10, axis=0)
        poses[:, 0] += 0.03 * (t - obs.t)
        poses[:, 2] -= 0.05 * (t - obs.t)
        return ActionChunk(t=t, poses=poses, t_obs=obs.t)


def _config(**kw) -> RolloutConfig:
    base = dict(task="push-and-flip", image_size=32, cameras=("global",), max_duration_s=0.4,
                trace=True, controller_limits=LIMITS)
    return RolloutConfig(**{**base, **kw})


def test_messages_round_trip_bit_for_bit_and_bad_ones_are_named():
    a, b = socket.socketpair()
    try:
        x = np.array([0.1, 1 / 3, np.nextafter(1.0, 2.0)])
        a.sendall(encode(Message("state", {"t": 0.001}, {"x": x, "m": np.eye(2, dtype=bool)})))
        got = recv_message(b)
        assert got.type == "state" and got.meta == {"t": 0.001}
        assert got.arrays["x"].tobytes() == x.tobytes() and got.arrays["m"].dtype == bool
        a.sendall(b"\x00\x00\x00\x02\x00\x00\x00\x00{]")
        with pytest.raises(WireError, match="malformed header"):
            recv_message(b)
    finally:
        a.close()
        b.close()
    with pytest.raises(WireError, match="dtype"):
        encode(Message("x", {}, {"o": np.array(["a"])}))


def test_a_command_survives_the_wire_exactly():
    cmd = MotionForceCommand(pose=np.array([0.5, 0.1, 0.2, 0.6, 0.8, 0.0, 1e-9]),
                             force_axes=(False, False, True, False, False, False),
                             wrench=np.array([0, 0, 5.0, 0, 0, 0]))
    back = command_from_arrays(command_arrays(cmd))
    for name, v in command_arrays(cmd).items():
        assert np.asarray(getattr(back, name)).tobytes() == v.tobytes(), name
    bad = {**command_arrays(cmd), "wrench": np.array([0, 0, 500.0, 0, 0, 0])}
    with pytest.raises(CommandRejected, match="wrench"):
        command_from_arrays(bad)
    with pytest.raises(WireError, match="missing fields \\['pose'\\]"):
        command_from_arrays({k: v for k, v in command_arrays(cmd).items() if k != "pose"})


def test_run_trial_needs_a_robot_and_a_duration_without_an_evaluator():
    class NoEval:
        dt = 0.001

    with pytest.raises(TypeError, match="needs a RobotInterface.*SimRobot\\(env\\)"):
        run_trial(Descend(), NoEval(), 0, _config())
    with pytest.raises(ValueError, match="max_duration_s"):
        run_trial(Descend(), NoEval(), 0, _config(max_duration_s=None))


@pytest.mark.slow  # two 0.4 s trials and a server start: ~40 s on 2 loaded cores
def test_a_stepped_trial_over_the_socket_is_the_local_trial_bit_for_bit():
    cfg = _config(latency_s=0.05)
    robot = make_robot(cfg)
    try:
        local = run_trial(Descend(), robot, 3, cfg)
    finally:
        robot.close()
    with spawn_sim_server("push-and-flip", "stepped", 32, ("global",)) as srv:
        remote = make_from_registry("robots", "socket", port=srv.port, seed=3)
        try:
            assert isinstance(remote, RobotInterface) and evaluator_of(remote) is None
            assert remote.observation()["images"]["global"]["rgb"].shape == (32, 32, 3)
            res = run_trial(Descend(), remote, 3, cfg)
        finally:
            remote.close()
    assert res.stages == {} and res.success is None, "no evaluator: not scored"
    assert local.stages and local.success is False
    moved = local.trace["tcp_pose"][-1, :3] - local.trace["tcp_pose"][0, :3]
    assert moved[0] > 0.005 and moved[2] < -0.005, "the policy moved the arm"
    for key, value in local.trace.items():
        assert value.dtype == res.trace[key].dtype and np.array_equal(value, res.trace[key]), key
    for key in ("sim_s", "max_contact_force_n", "scheduler", "inference_calls",
                "command_rejections", "controller_limits"):
        assert getattr(local, key) == getattr(res, key), key


def test_a_realtime_server_drives_the_threaded_scheduler_on_the_wall_clock():
    cfg = _config(runner="threaded", max_duration_s=0.3, trace=True)
    with spawn_sim_server("push-and-flip", "realtime", 32, ("global",), render=False) as srv:
        robot = make_from_registry("robots", "socket", port=srv.port)
        try:
            t_start = robot.read().t
            res = run_trial(Descend(), robot, 0, cfg)
        finally:
            robot.close()
    loop = res.control_loop
    assert res.sim_s >= 0.3 - 1e-6 and t_start >= 0.0
    assert loop["ticks"] >= 2 and loop["period_ms"]["max"] >= loop["period_ms"]["p50"] > 0
    assert 0 <= loop["missed_ticks"] <= round(res.sim_s / 0.001) + round(t_start / 0.001) + 1
    assert res.scheduler["global_applied"] >= 1, "a chunk of the threaded inference arrived"
