"""`fp-adapter export lerobot`: the frames' values against the HDF5 episode (pure numpy), and the
round trip through LeRobot's own `LeRobotDataset` (with `delta_timestamps`) when the extra
`fp-adapter[lerobot]` is installed (scripts/install.sh installs it; skipped otherwise)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fp_adapter.data.lerobot_export import (
    ACTION_KEY,
    ENV_KEY,
    QUAT_REFERENCE,
    STATE_KEY,
    WINDOW_KEY,
    ExportSettings,
    episode_frames,
    hemisphere,
    image_key,
)
from fp_adapter.data.reader import load_episode
from fp_adapter.data.schema import episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

DURATION = 1.6  # s


def _tcp(t: float) -> np.ndarray:
    """Tool down, wobbling about z so that the raw quaternion's sign flips; the stored sign is
    flipped on alternate ticks on purpose (what a recorder may do)."""
    R = axis_angle_to_matrix([1, 0, 0], np.pi) @ axis_angle_to_matrix([0, 0, 1], 0.05 * np.sin(9 * t))
    q = matrix_to_quat(R)
    k = int(round(t * 1000))
    return np.concatenate([[0.5 + 0.03 * t, 0.01 * t, 0.1], q if k % 2 else -q])


def _write(path: Path, seed: int) -> Path:
    meta = {"task": "push-and-flip", "backend": "pybullet", "seed": seed, "parameters": {}}
    with EpisodeWriter(path, meta) as w:
        for k in range(int(round(DURATION * 1000))):
            t = k * 1e-3
            wrench = [k * 1e-3, -2.0, -5.0 - seed, 0.1, 0.0, 0.01 * k]
            w.add_state(t, _tcp(t), [0.03, 0.01, 0, 0, 0, 0], wrench, np.zeros(7), np.zeros(7),
                        0.0)
            if k % 20 == 0:
                pose = _tcp(t) + np.concatenate([[0.0, 0.0, -0.004], np.zeros(4)])
                w.add_command(t, MotionForceCommand(pose=pose, twist=[0.03, 0.01, 0, 0, 0, 0]))
        K = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
        for k in range(int(DURATION * 15)):
            for cam, base in (("global", 0), ("wrist", 100)):
                Kk = K + np.diag([0.1 * k, 0.1 * k, 0.0])
                w.add_image(cam, k / 15.0, np.full((16, 16, 3), base + 5 * k, np.uint8), None,
                            Kk, np.array([1, 0, 0.5, 1, 0, 0, 0.0]), "test")
        w.add_stage(0.8, "push")
        w.finish(seed % 2 == 0, {"push": 1.0, "flip": 0.0})
    return path


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("lerobot_demos")
    for i in range(2):
        _write(d / episode_filename(i), seed=7 + i)
    return d


def test_frames_follow_the_documented_conventions(demos):
    ep = load_episode(demos / episode_filename(0))
    s = ExportSettings()
    f = episode_frames(ep, s)
    t = f["fp.t"][:, 0]
    assert np.allclose(t, np.arange(len(t)) / 10) and t[-1] + 0.1 <= ep.state.t[-1] + 1e-9
    i = np.round(t * 1000).astype(int)  # 1 kHz ticks exactly on the frame times
    q = f[STATE_KEY][:, 3:7]
    assert np.all(q @ np.asarray(QUAT_REFERENCE) >= 0)  # one hemisphere, although raw flips
    raw = ep.state.tcp_pose[i, 3:]
    assert np.any(raw @ np.asarray(QUAT_REFERENCE) < 0)
    assert np.allclose(np.abs(q), np.abs(raw), atol=1e-6)
    assert np.allclose(f[STATE_KEY][:, :3], ep.state.tcp_pose[i, :3], atol=1e-6)
    assert np.allclose(f[ENV_KEY], ep.state.wrench[i], atol=1e-5)
    # action: the command's target 0.1 s later (it leads 4 mm down), same hemisphere
    target = ep.commands.pose_at(t + 0.1)
    assert np.allclose(f[ACTION_KEY][:, :3], target[:, :3], atol=1e-6)
    assert np.allclose(f[ACTION_KEY][:, 2], 0.096, atol=1e-6)
    assert np.all(f[ACTION_KEY][:, 3:7] @ np.asarray(QUAT_REFERENCE) >= 0)
    # 100 wrench samples of (t - 0.1, t], oldest first
    win = f[WINDOW_KEY]
    assert win.shape == (len(t), 100, 6)
    assert np.allclose(win[3, :, 0], ep.state.wrench[i[3] - 99:i[3] + 1, 0], atol=1e-6)
    assert np.allclose(win[0, :, 0], ep.state.wrench[0, 0])  # first frame: first sample repeated
    # images: the latest 15 Hz frame at or before t, with its calibration
    j, ti = f["frame_index.global"], ep.images("global").t
    assert np.all(ti[j] <= t + 1e-9)
    assert np.all((j == len(ti) - 1) | (np.append(ti, np.inf)[j + 1] > t + 1e-9))
    assert np.allclose(f["fp.camera.global.K"][5].reshape(3, 3), ep.images("global").K[j[5]])


def test_hemisphere_rejects_nothing_and_flips_only_the_far_side():
    q = np.array([[0.0, -1.0, 0.0, 0.0], [0.1, 0.99, 0.0, 0.0], [0.7, 0.0, 0.7, 0.0]])
    h = hemisphere(q)
    assert np.allclose(h[0], [0, 1, 0, 0]) and np.allclose(h[1], q[1]) and np.allclose(h[2], q[2])


def test_bad_settings_are_errors_naming_the_option():
    with pytest.raises(ValueError, match="--action-dt 0.15 s is not a multiple"):
        ExportSettings(action_dt=0.15).check()
    with pytest.raises(ValueError, match="--fps 0"):
        ExportSettings(fps=0).check()


def test_export_round_trips_through_lerobot_dataset(demos, tmp_path):
    from fp_adapter.cli import main
    from fp_adapter.data.lerobot_export import require_lerobot_dataset

    try:  # the standalone library (fp-adapter[lerobot]) or LeRobot's own environment
        LeRobotDataset = require_lerobot_dataset()
    except RuntimeError as exc:
        pytest.skip(f"needs the extra: pip install 'fp-adapter[lerobot]' ({exc})")

    out = tmp_path / "lerobot"
    assert main(["export", "lerobot", str(demos), str(out), "--json"]) == 0
    meta = json.loads((out / "meta" / "fp_adapter.json").read_text())
    assert [e["seed"] for e in meta["episodes"]] == [7, 8]
    assert [e["success"] for e in meta["episodes"]] == [False, True]
    assert meta["episodes"][0]["stages"] == {"push": 1.0, "flip": 0.0}
    assert meta["quat_reference"] == list(QUAT_REFERENCE) and meta["action_dt"] == 0.1

    deltas = {ACTION_KEY: [0.0, 0.1, 0.2], STATE_KEY: [-0.1, 0.0]}
    ds = LeRobotDataset("fp_adapter/demos", root=out, delta_timestamps=deltas)
    assert ds.fps == 10 and ds.num_episodes == 2
    eps = [load_episode(demos / episode_filename(k)) for k in range(2)]
    frames = [episode_frames(ep, ExportSettings()) for ep in eps]
    assert len(ds) == sum(len(f["fp.t"]) for f in frames)
    n0 = len(frames[0]["fp.t"])
    for idx in (0, 4, n0 - 1, n0 + 2):
        e, k = (0, idx) if idx < n0 else (1, idx - n0)
        f, item = frames[e], ds[idx]
        assert item["task"] == "push-and-flip"
        assert np.allclose(item[ENV_KEY].numpy(), f[ENV_KEY][k])
        assert np.allclose(item[WINDOW_KEY].numpy(), f[WINDOW_KEY][k])
        assert item["fp.t"].item() == pytest.approx(f["fp.t"][k, 0])
        # delta_timestamps: actions k, k+1, k+2 (padded at the episode's end), states k-1, k
        n = len(f["fp.t"])
        want = f[ACTION_KEY][np.minimum(np.arange(k, k + 3), n - 1)]
        assert np.allclose(item[ACTION_KEY].numpy(), want, atol=1e-6)
        assert item[f"{ACTION_KEY}_is_pad"].tolist() == [k + d >= n for d in range(3)]
        assert np.allclose(item[STATE_KEY].numpy(), f[STATE_KEY][[max(k - 1, 0), k]], atol=1e-6)
        img = (item[image_key("wrist")].numpy() * 255).round()
        j = f["frame_index.wrist"][k]
        assert img.shape == (3, 16, 16) and np.all(img == 100 + 5 * j)
        assert np.allclose(item["fp.camera.wrist.K"].numpy(), f["fp.camera.wrist.K"][k])
