"""The command stream (/commands, schema 3): writer, validation, "the command in force at t",
migration of schema-1 files, the env's recording, and commanded vs measured learning targets."""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from fp_adapter.cli import main
from fp_adapter.data.command_stream import (
    _COMMAND_ATTRS,
    CommandStream,
    episodes_without_commands,
    require_command_streams,
    require_commands,
)
from fp_adapter.data.inspection import inspect_dir
from fp_adapter.data.labels import write_labels
from fp_adapter.data.reader import load_episode
from fp_adapter.data.schema import SCHEMA_VERSION, DemoFormatError, episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.learning.local_dataset import PoseStream, action_targets, target_stream
from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import axis_angle_to_matrix, frame_with_z, matrix_to_quat, quat_to_matrix

META = {"task": "plug", "backend": "pybullet", "seed": 3, "parameters": {}}
DOWN = frame_with_z([0.0, 0.0, -1.0])
LEAD = np.array([0.0, 0.0, -0.005])  # m: the command leads the TCP 5 mm down (into contact)


def _tcp(t: float) -> np.ndarray:
    """Measured TCP: 2 cm/s along +x, tool down."""
    return np.concatenate([[0.5 + 0.02 * t, 0.0, 0.1], matrix_to_quat(DOWN)])


def _press(t: float) -> MotionForceCommand:
    """A 50 Hz command 5 mm below the TCP, force control along the frame's z, a custom
    impedance and limits (every field differs from its default)."""
    return MotionForceCommand(
        pose=_tcp(t) + np.concatenate([LEAD, np.zeros(4)]), wrench=[0, 0, 8.0, 0, 0, 0],
        force_frame=matrix_to_quat(axis_angle_to_matrix([1, 0, 0], 0.1)),
        force_axes=(False, False, True, False, False, False), twist=[0.02, 0, 0, 0, 0, 0],
        accel=[0.1, 0, 0, 0, 0, 0], stiffness=[4000, 4000, 6000, 200, 200, 250],
        damping_ratio=[0.7] * 6, max_contact_wrench=[40, 40, 110, 20, 20, 20],
        max_force_axis_speed=(0.03, 0.4))


def write_episode(path: Path, duration: float = 0.5, commands: bool = True,
                  image: bool = False) -> Path:
    """1 kHz state on :func:`_tcp`, 50 Hz :func:`_press` commands (with their first-order hold),
    optionally a 15 Hz global camera."""
    with EpisodeWriter(path, META) as w:
        for k in range(int(round(duration * 1000))):
            t = k * 1e-3
            w.add_state(t, _tcp(t), [0.02, 0, 0, 0, 0, 0], np.zeros(6), np.zeros(7),
                        np.zeros(7), 0.0)
            if commands and k % 20 == 0:
                w.add_command(t, _press(t))
        if image:
            K = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
            for k in range(int(duration * 15)):
                w.add_image("global", k / 15.0, np.full((16, 16, 3), 9 * k, np.uint8), None, K,
                            np.array([1, 0, 0.5, 1, 0, 0, 0.0]), "test")
        w.finish(True, {})
    return path


def downgrade_to_schema_1(path: Path) -> Path:
    """What a file written before the command stream looks like: no /commands, schema 1."""
    with h5py.File(path, "r+") as f:
        del f["commands"]
        f.attrs["schema_version"] = np.int64(1)
    return path


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    return write_episode(tmp_path_factory.mktemp("cmd") / episode_filename(0))


# -- I/O ----------------------------------------------------------------------------------------
def test_round_trip_keeps_every_field_with_units_and_frames(episode):
    ep = load_episode(episode)
    c = ep.commands
    assert ep.schema_version == SCHEMA_VERSION == 3 and ep.notes == []
    assert len(c) == 25
    np.testing.assert_array_equal(c.t, np.arange(25) * 0.02)
    ref = _press(0.2)
    k = 10
    np.testing.assert_allclose(c.pose[k], ref.pose, atol=1e-15)
    for name in ("twist", "accel", "wrench", "force_frame", "stiffness", "damping_ratio",
                 "max_contact_wrench"):
        np.testing.assert_array_equal(getattr(c, name)[k], getattr(ref, name), err_msg=name)
    assert c.force_axes.dtype == bool and c.force_axes[k].tolist() == list(ref.force_axes)
    assert c.max_force_axis_speed[k].tolist() == [0.03, 0.4] and c.target_hold.all()
    with h5py.File(episode) as f:
        g = f["commands"]
        assert g.attrs["sampling"].startswith("on change")
        assert g["force_axes"].dtype == np.uint8
        w = g["wrench"].attrs
        assert (w["frame"], w["point"], w["sign"]) == ("force_frame", "tcp", "robot_on_environment")
        assert g["stiffness"].attrs["frame"] == "tcp" and g["twist"].attrs["frame"] == "world"
        assert g["max_force_axis_speed"].attrs["unit"] == "m/s,rad/s"


def test_the_command_in_force_at_t_and_its_first_order_hold():
    """Known answers: a row at t = 1 s with twist [0.1 m/s x, 0.5 rad/s z] puts the target
    2 cm further along x and rotated 0.1 rad about z 0.2 s later; a held row stays put."""
    R0 = DOWN
    pose0 = np.concatenate([[0.4, 0.1, 0.2], matrix_to_quat(R0)])
    c = CommandStream(
        t=np.array([1.0, 2.0]), pose=np.stack([pose0, pose0]),
        twist=np.array([[0.1, 0, 0, 0, 0, 0.5]] * 2), accel=np.zeros((2, 6)),
        wrench=np.zeros((2, 6)), force_frame=np.array([[1.0, 0, 0, 0]] * 2),
        force_axes=np.zeros((2, 6), bool), stiffness=np.ones((2, 6)),
        damping_ratio=np.ones((2, 6)), max_contact_wrench=np.array([[50.0] * 6, [20.0] * 6]),
        max_force_axis_speed=np.ones((2, 2)), target_hold=np.array([True, False]))
    got = c.pose_at([1.2, 2.5])
    np.testing.assert_allclose(got[0, :3], [0.42, 0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(got[0, 3:]),
                               axis_angle_to_matrix([0, 0, 1], 0.1) @ R0, atol=1e-12)
    np.testing.assert_allclose(got[1], pose0, atol=1e-12)  # target_hold = 0: held
    assert c.index_at([1.0, 1.9999, 2.0, 9.0]).tolist() == [0, 0, 1, 1]
    assert c.at(2.5)["max_contact_wrench"].tolist() == [20.0] * 6 and c.at(1.5)["t_row"] == 1.0
    with pytest.raises(ValueError, match="before its first row"):
        c.pose_at(0.5)


def test_writer_requires_a_command_stream(tmp_path):
    path = tmp_path / "episode_000000.h5"
    with pytest.raises(DemoFormatError, match="missing group") as ei:
        write_episode(path, commands=False)
    assert ei.value.field == "commands" and list(tmp_path.iterdir()) == []


def test_add_command_names_the_wrong_field(tmp_path):
    w = EpisodeWriter(tmp_path / "episode_000000.h5", META)
    cmd = _press(0.0)
    with pytest.raises(ValueError, match=r"add_command: pose has shape \(6,\)"):
        w.add_command(0.0, cmd, pose=np.zeros(6))
    with pytest.raises(ValueError, match="add_command: the command has no field .pose."):
        w.add_command(0.0, object())
    w.abort()


def _with(name: str, index, value):
    def fn(f: h5py.File) -> None:
        a = f[name][()]
        a[index] = value
        del f[name]
        f.create_dataset(name, data=a)
        for k, v in _COMMAND_ATTRS[name.split("/")[1]].items():
            f[name].attrs[k] = v
    return fn


@pytest.mark.parametrize("corrupt, field, reason", [
    (lambda f: f.__delitem__("commands"), "commands", "missing group"),
    (lambda f: f.__delitem__("commands/stiffness"), "commands/stiffness", "missing dataset"),
    (_with("commands/force_frame", (3, 0), 2.0), "commands/force_frame", "norm"),
    (_with("commands/force_axes", (2, 1), 2), "commands/force_axes", "0 or 1"),
    (_with("commands/t", 0, 0.004), "commands/t", "after the first state sample"),
    (_with("commands/t", -1, 0.9), "commands/t", "after the state stream ends"),
    (_with("commands/t", 5, 0.06), "commands/t", "strictly increasing"),
    (_with("commands/pose", (4, 1), np.nan), "commands/pose", "row 4"),
    (_with("commands/max_contact_wrench", (6, 2), 0.0), "commands/max_contact_wrench", "> 0"),
    (lambda f: f["commands/wrench"].attrs.__setitem__("frame", "world"), "commands/wrench@frame",
     "world"),
])
def test_load_validates_the_command_stream(episode, tmp_path, corrupt, field, reason):
    bad = tmp_path / "episode_000001.h5"
    bad.write_bytes(episode.read_bytes())
    with h5py.File(bad, "r+") as f:
        corrupt(f)
    with pytest.raises(DemoFormatError, match=reason) as ei:
        load_episode(bad)
    assert ei.value.field == field and ei.value.path == str(bad)


def test_labels_keep_the_command_stream(episode, tmp_path):
    path = tmp_path / "episode_000000.h5"
    path.write_bytes(episode.read_bytes())
    t = np.arange(0.0, 0.4, 0.02)
    write_labels(path, "x", {"t": t, "mask": np.zeros((len(t), 6), np.uint8)}, {})
    np.testing.assert_array_equal(load_episode(path).commands.pose,
                                  load_episode(episode).commands.pose)


# -- migration ----------------------------------------------------------------------------------
def test_schema_1_files_load_with_a_note_and_no_command_stream(episode, tmp_path):
    downgrade = tmp_path / "episode_000001.h5"
    downgrade.write_bytes(episode.read_bytes())
    downgrade_to_schema_1(downgrade)
    ep = load_episode(downgrade)
    assert ep.schema_version == 1 and ep.commands is None
    assert len(ep.notes) == 1 and "no command stream" in ep.notes[0]
    assert "--targets measured" in ep.notes[0] and "recollect" in ep.notes[0]
    np.testing.assert_array_equal(ep.state.tcp_pose, load_episode(episode).state.tcp_pose)
    with pytest.raises(DemoFormatError, match="schema 1 has no command stream") as ei:
        require_commands(ep)
    assert ei.value.field == "commands"
    assert episodes_without_commands([episode, downgrade]) == {downgrade: 1}
    with pytest.raises(ValueError, match=r"1 of 2 episode\(s\) have no command stream"):
        require_command_streams([episode, downgrade])
    require_command_streams([episode])  # every file has one: no error
    rep = inspect_dir(tmp_path)
    assert [x["file"] for x in rep["without_command_stream"]] == [downgrade.name]
    # measured targets still work on the old file; commanded ones raise the same clear error
    assert len(target_stream(ep, "measured").t) == len(ep.state.t)
    with pytest.raises(DemoFormatError, match="--targets measured"):
        target_stream(ep, "commanded")
    with pytest.raises(ValueError, match="targets must be one of"):
        target_stream(ep, "leader")


def test_a_schema_3_file_without_the_group_says_what_is_required(episode, tmp_path):
    bad = tmp_path / "episode_000000.h5"
    bad.write_bytes(episode.read_bytes())
    with h5py.File(bad, "r+") as f:
        del f["commands"]
    with pytest.raises(DemoFormatError, match="required from schema 3"):
        load_episode(bad)


@pytest.mark.parametrize("command", ["train", "train-global"])
def test_cli_commanded_targets_on_old_demos_is_a_clear_error(tmp_path, capsys, command):
    d = tmp_path / "demos"
    d.mkdir()
    downgrade_to_schema_1(write_episode(d / episode_filename(0), image=True))
    rc = main([command, str(d), "--out", str(tmp_path / "ck"), "--epochs", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "no command stream" in err and "--targets measured" in err, err
    ck = tmp_path / "ck"  # the writability check may have created it: nothing is in it
    assert not ck.exists() or not any(ck.iterdir())


# -- the environment records what the controller executes ---------------------------------------
class _Tap:
    """Forwards to an EpisodeWriter and logs the controller's pose target on every tick."""

    def __init__(self, writer: EpisodeWriter, env) -> None:
        self.w, self.env, self.targets = writer, env, []

    def add_state(self, *a) -> None:
        self.w.add_state(*a)
        self.targets.append(self.env.ctl.pose_target)

    def add_image(self, *a) -> None:
        self.w.add_image(*a)

    def add_gt_frame(self, *a) -> None:
        self.w.add_gt_frame(*a)

    def add_stage(self, *a) -> None:
        self.w.add_stage(*a)

    def add_command(self, *a) -> None:
        self.w.add_command(*a)


def test_env_records_the_target_the_controller_executes_on_every_tick(tmp_path):
    """pose_at(t) of the recorded stream equals the controller's own (advanced) pose target at
    each 1 kHz tick, through 50 Hz commands with a twist feed-forward and a rejected command
    (its predecessor keeps advancing)."""
    from fp_adapter_sims.env import TaskEnv
    from fp_adapter_sims.tasks import make_task

    env = TaskEnv(make_task("plug"), "pybullet", render=False)
    w = EpisodeWriter(tmp_path / "episode_000000.h5", META)
    tap = _Tap(w, env)
    try:
        obs, _ = env.reset(seed=0, recorder=tap)
        p0, q0 = obs["tcp_pose"][:3], obs["tcp_pose"][3:]
        R0 = quat_to_matrix(q0)
        for k in range(8):
            t = obs["t"]
            if k == 4:  # outside the workspace: rejected, the previous command keeps running
                cmd = MotionForceCommand(pose=np.concatenate([[5.0, 0, 0], q0]))
            else:
                R = axis_angle_to_matrix([0, 0, 1], 0.2 * t) @ R0
                cmd = MotionForceCommand(pose=np.concatenate([p0 + [0.03 * t, 0, 0],
                                                              matrix_to_quat(R)]),
                                         twist=[0.03, 0, 0, 0, 0, 0.2])
            obs, *_ = env.step(cmd)
        assert len(env.faults) == 1 and "CommandRejected" in env.faults[0]
        w.finish(True, {})
    finally:
        env.close()
    ep = load_episode(tmp_path / "episode_000000.h5")
    assert len(ep.commands) == 8  # 7 accepted commands + the re-recorded one after the rejection
    np.testing.assert_allclose(ep.commands.t, np.arange(8) * 0.02, atol=1e-9)
    got = ep.commands.pose_at(ep.state.t)
    want = np.array(tap.targets)
    np.testing.assert_allclose(got[:, :3], want[:, :3], atol=1e-12)
    dot = np.abs((got[:, 3:] * want[:, 3:]).sum(axis=1))
    assert np.all(dot > 1 - 1e-12)
    # the target kept moving through the rejected step: 20 ticks at 3 cm/s = 0.6 mm, less the
    # step's first tick (no advance there): 0.57 mm
    i = int(np.argmin(np.abs(ep.state.t - 0.099)))
    j = int(np.argmin(np.abs(ep.state.t - 0.080)))
    assert math.isclose(got[i, 0] - got[j, 0], 0.03 * 0.019, abs_tol=1e-9)


# -- learning targets ---------------------------------------------------------------------------
def test_commanded_action_targets_lead_by_the_commanded_offset(episode):
    """The commanded chunk is the measured one plus the 5 mm lead, in TCP(t) axes."""
    ep = load_episode(episode)
    s = ep.state
    meas = PoseStream.from_pose7(s.t, s.tcp_pose, s.wrench)
    t = np.array([0.1, 0.25])
    a_meas = action_targets(meas, t, horizon=4, dt=0.02, targets=target_stream(ep, "measured"))
    a_cmd = action_targets(meas, t, horizon=4, dt=0.02, targets=target_stream(ep, "commanded"))
    np.testing.assert_array_equal(a_meas, action_targets(meas, t, horizon=4, dt=0.02))
    lead_tcp = DOWN.T @ LEAD  # 5 mm along the tool's z (down the tool)
    np.testing.assert_allclose(a_cmd[..., :3] - a_meas[..., :3],
                               np.broadcast_to(lead_tcp, (2, 4, 3)), atol=1e-6)
    np.testing.assert_allclose(a_cmd[..., 3:], a_meas[..., 3:], atol=1e-6)


def test_vision_dataset_learns_commanded_or_measured_targets(tmp_path):
    from fp_adapter.learning.vision_policy import build_dataset

    path = write_episode(tmp_path / episode_filename(0), image=True)
    cmd = build_dataset([path], horizon=3, dt=0.1, size=16)  # commanded by default
    meas = build_dataset([path], horizon=3, dt=0.1, size=16, targets="measured")
    # the last sample's waypoints run past the episode's end (held there): compare the others
    d = cmd["deltas"][:3, :, :3] - meas["deltas"][:3, :, :3]
    np.testing.assert_allclose(d, np.broadcast_to(LEAD, d.shape), atol=1e-6)
    np.testing.assert_allclose(meas["deltas"][0, :, 0], 0.002 * np.arange(1, 4), atol=1e-6)


def test_hybrid_targets_take_the_measured_position_on_force_axes_only():
    """A known answer on a tilted force frame: the target moves to the measured position along
    the frame's force-controlled z only; no force axis gives the commanded pose, all three the
    measured position; orientation stays commanded."""
    from fp_adapter.data.command_stream import CommandStream
    from fp_adapter.learning.local_dataset import hybrid_targets
    from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

    R = axis_angle_to_matrix([1.0, 0.0, 0.0], np.radians(30.0))  # z' = (0, -0.5, 0.866)
    q_cmd = matrix_to_quat(axis_angle_to_matrix([0.0, 1.0, 0.0], 0.2))

    def stream(axes):
        n = 2
        return CommandStream(
            t=np.array([0.0, 1.0]), pose=np.tile(np.r_[0.5, 0.0, 0.3, q_cmd], (n, 1)),
            twist=np.zeros((n, 6)), accel=np.zeros((n, 6)), wrench=np.zeros((n, 6)),
            force_frame=np.tile(matrix_to_quat(R), (n, 1)),
            force_axes=np.array([axes, [False] * 6]), stiffness=np.ones((n, 6)),
            damping_ratio=np.ones((n, 6)), max_contact_wrench=np.ones((n, 6)),
            max_force_axis_speed=np.ones((n, 2)), target_hold=np.zeros(n, bool))

    meas = np.tile(np.r_[0.52, 0.01, 0.1, 1.0, 0.0, 0.0, 0.0], (2, 1))
    t = np.array([0.5, 1.5])  # row 0 (force axes as given), row 1 (none)
    out = hybrid_targets(stream([False, False, True, False, False, False]), t, meas)
    z = R[:, 2]
    d = meas[0, :3] - np.array([0.5, 0.0, 0.3])
    np.testing.assert_allclose(out[0, :3], [0.5, 0.0, 0.3] + z * (z @ d), atol=1e-12)
    np.testing.assert_allclose(out[1, :3], [0.5, 0.0, 0.3])  # no force axis: commanded
    np.testing.assert_allclose(out[:, 3:], np.tile(q_cmd, (2, 1)))
    full = hybrid_targets(stream([True, True, True, True, False, False]), t[:1], meas[:1])
    np.testing.assert_allclose(full[0, :3], meas[0, :3], atol=1e-12)


# -- the episode's end ----------------------------------------------------------------------------
def test_extend_stream_continues_the_final_velocity_and_holds_the_orientation():
    from fp_adapter.learning.local_dataset import extend_stream

    t = np.arange(0, 501) * 1e-3
    s = PoseStream.from_pose7(t, np.stack([_tcp(x) for x in t]))
    ext = extend_stream(s, 0.3)
    assert extend_stream(s, 0.0) is s
    np.testing.assert_array_equal(ext.t[:501], t)
    assert ext.t[-1] == pytest.approx(0.8) and np.all(np.diff(ext.t) > 0)
    np.testing.assert_allclose(ext.p[501:, 0] - s.p[-1, 0], 0.02 * (ext.t[501:] - 0.5), atol=1e-12)
    np.testing.assert_allclose(ext.p[501:, 1:], np.broadcast_to(s.p[-1, 1:], (30, 2)), atol=1e-12)
    np.testing.assert_array_equal(ext.R[501:], np.broadcast_to(s.R[-1], (30, 3, 3)))
    one = PoseStream(t[:1], s.p[:1], s.R[:1])  # degenerate: no span to take a velocity over
    np.testing.assert_array_equal(extend_stream(one, 0.05).p, np.repeat(s.p[:1], 6, axis=0))


def test_episode_end_extend_keeps_the_chunk_moving_where_hold_stops_it(episode):
    """The episode (0.5 s, 2 cm/s along +x) ends in mid-motion: a chunk at 0.45 s reaches 30 ms
    past its end. Held, its last steps stand still; extended, every step advances 0.4 mm."""
    ep = load_episode(episode)
    s = ep.state
    meas = PoseStream.from_pose7(s.t, s.tcp_pose, s.wrench)
    t = np.array([0.45])
    kw = dict(horizon=4, dt=0.02)
    held = action_targets(meas, t, **kw, targets=target_stream(ep, "measured", "hold", 0.08))
    ext = action_targets(meas, t, **kw, targets=target_stream(ep, "measured", "extend", 0.08))
    x_tcp = DOWN.T @ np.array([1.0, 0, 0])  # world +x in TCP axes
    step_held = np.diff(held[0, :, :3] @ x_tcp)
    step_ext = np.diff(ext[0, :, :3] @ x_tcp)
    np.testing.assert_allclose(step_held[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(step_ext, 0.02 * 0.02, atol=2e-5)
    np.testing.assert_array_equal(held[0, :2], ext[0, :2])  # inside the episode: the same
    with pytest.raises(ValueError, match="episode_end must be one of"):
        target_stream(ep, "measured", "coast", 0.08)


def test_vision_dataset_extends_the_last_chunks_past_the_end(tmp_path):
    from fp_adapter.learning.training import TrainConfig
    from fp_adapter.learning.vision_policy import build_dataset

    path = write_episode(tmp_path / episode_filename(0), image=True)
    held = build_dataset([path], horizon=3, dt=0.1, size=16, targets="measured")
    ext = build_dataset([path], horizon=3, dt=0.1, size=16, targets="measured",
                        episode_end="extend")
    last = ext["deltas"][-1, :, 0] - ext["deltas"][-1, 0, 0]
    np.testing.assert_allclose(last, 0.002 * np.arange(3), atol=1e-5)  # 2 cm/s: 2 mm per step
    assert held["deltas"][-1, -1, 0] == pytest.approx(held["deltas"][-1, -2, 0])
    np.testing.assert_array_equal(held["deltas"][:3], ext["deltas"][:3])
    with pytest.raises(ValueError, match="episode_end"):
        TrainConfig(episode_end="coast")
