"""The demonstration format: round trip, validation, atomicity, inspect rates, labels, plot."""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from fp_adapter import atomic_io as aio
from fp_adapter.data import writer
from fp_adapter.data.inspection import inspect_dir
from fp_adapter.data.labels import load_labels, write_labels
from fp_adapter.data.plots import plot_episode
from fp_adapter.data.reader import list_episodes, list_temp_files, load_episode
from fp_adapter.data.schema import SCHEMA_VERSION, DemoFormatError, episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import axis_angle_to_matrix, frame_with_z, matrix_to_quat

REPO = Path(__file__).resolve().parents[1]
K_CAM = np.array([[110.9, 0.0, 64.0], [0.0, 110.9, 64.0], [0.0, 0.0, 1.0]])


def _meta(seed: int = 0, mass: float = 0.2, material: str = "wood") -> dict:
    return {"task": "push_and_flip", "backend": "pybullet", "seed": seed,
            "parameters": {"object": {"mass": mass, "size": [0.05, 0.04 + 0.01 * seed]},
                           "material": material, "friction": np.float64(0.4 + 0.1 * seed)},
            "expert": "scripted-v1"}


def _motion(t: float) -> tuple[np.ndarray, np.ndarray]:
    """TCP on a 5 cm circle (1 rad/s) while turning about world z at 0.5 rad/s: pose7 and the
    matching world twist [v, w] of the TCP point."""
    R = axis_angle_to_matrix([0, 0, 1], 0.5 * t) @ frame_with_z([0.0, 0.0, -1.0])
    p = np.array([0.5 + 0.05 * math.cos(t), 0.05 * math.sin(t), 0.2])
    v = np.array([-0.05 * math.sin(t), 0.05 * math.cos(t), 0.0])
    return np.concatenate([p, matrix_to_quat(R)]), np.concatenate([v, [0.0, 0.0, 0.5]])


def _command(pose: np.ndarray, twist: np.ndarray | None = None) -> MotionForceCommand:
    """A pure motion command to ``pose`` with feed-forward ``twist`` (default none)."""
    return MotionForceCommand(pose=pose, twist=np.zeros(6) if twist is None else twist)


def _image(k: int, h: int = 96, w: int = 128) -> np.ndarray:
    """Smooth test pattern whose channels differ (R ramps in x, G in y, B constant), so a
    swapped channel order cannot round-trip."""
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([(xx * 2 + k) % 256, (yy * 2) % 256, np.full_like(xx, 40)],
                    axis=-1).astype(np.uint8)


def _depth(k: int, h: int = 96, w: int = 128) -> np.ndarray:
    d = (0.3 + 0.0007 * np.arange(w)[None, :] + 0.0001 * k + np.zeros((h, 1))).astype(np.float32)
    d[0, 0] = np.inf  # no return
    d[0, 1] = 0.0  # no depth
    return d


def write_episode(path: Path, seed: int = 0, duration: float = 2.0, jitter: bool = True,
                  success: bool = True, codec: str = "png", mass: float = 0.2,
                  material: str = "wood", **writer_kw) -> dict:
    """Synthetic episode: 1 kHz state, two 15 Hz cameras (one with depth), 50 Hz ground truth
    ("none" before contact at 0.5 s), two stage events. Returns what was written."""
    rng = np.random.default_rng(seed)
    n = int(round(duration * 1000))
    t = np.arange(n) * 1e-3
    if jitter:
        t = t + rng.uniform(-2e-4, 2e-4, n)
        t[0] = 0.0
    m = int(duration * 15)
    t_img = np.arange(m) / 15.0 + (rng.uniform(0.0, 3e-3, m) if jitter else 0.0)
    rows = []
    with EpisodeWriter(path, _meta(seed, mass, material), image_codec=codec, **writer_kw) as w:
        for k in range(n):
            pose, twist = _motion(t[k])
            wrench = np.array([0.3, -0.2, -10.0 - math.sin(t[k]), 0.01, -0.02, 0.0])
            q = np.linspace(-1.0, 1.0, 7) + 0.01 * t[k]
            dq = np.full(7, 0.01)
            w.add_state(t[k], pose, twist, wrench, q, dq, 0.04)
            rows.append((pose, twist, wrench, q, dq))
            if k % 20 == 0:  # a 50 Hz command stream leading the TCP by 5 mm along x
                w.add_command(t[k], _command(pose + [0.005, 0, 0, 0, 0, 0, 0], twist))
        for k in range(m):
            cam_pose, _ = _motion(t_img[k])
            renderer = "pybullet-tiny" if k < m // 2 else "pybullet-tiny-mirror"
            w.add_image("front", t_img[k], _image(k), None, K=K_CAM, pose=cam_pose,
                        renderer=renderer)
            w.add_image("wrist", t_img[k] + 1e-4, _image(k + 7), _depth(k), K_CAM, cam_pose,
                        "pybullet-tiny")
        for tg in np.arange(0.0, duration - 1e-3, 0.02):
            if tg < 0.25:
                w.add_gt_frame(tg)
            elif tg < 0.5:  # sims' GTFrame passes a placeholder identity with "none"
                w.add_gt_frame(tg, [0.5, 0.0, 0.1], np.eye(3), "none")
            else:
                w.add_gt_frame(tg, [0.5, 0.0, 0.1], frame_with_z([0, 0, 1]), "surface_normal")
        w.add_stage(0.5 * duration + 0.3, "flip")  # detected late: stored in time order
        w.add_stage(0.5, "push")
        w.finish(success, {"push": True, "flip": 1.0 if success else 0.0})
    return {"t": t, "t_img": t_img, "rows": rows}


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("ep") / episode_filename(0)
    return path, write_episode(path)


def _copy(src: Path, dst_dir: Path, name: str = "episode_000001.h5") -> Path:
    dst = dst_dir / name
    dst.write_bytes(src.read_bytes())
    return dst


# ---------------------------------------------------------------------------------------------
# Round trip
# ---------------------------------------------------------------------------------------------
def test_round_trip_state_meta_gt_stages(episode):
    path, src = episode
    ep = load_episode(path)
    assert ep.schema_version == SCHEMA_VERSION and ep.success
    assert ep.meta == json.loads(json.dumps({**_meta(0), "parameters": {
        **_meta(0)["parameters"], "friction": 0.4}}))
    assert (ep.task, ep.backend, ep.seed) == ("push_and_flip", "pybullet", 0)
    assert ep.stages == {"push": 1.0, "flip": 1.0}
    assert ep.stage_events == [(0.5, "push"), (1.3, "flip")]
    np.testing.assert_array_equal(ep.state.t, src["t"])  # float64, bit-exact
    pose, twist, wrench, q, dq = (np.array(c) for c in zip(*src["rows"], strict=True))
    np.testing.assert_array_equal(ep.state.tcp_pose, pose)
    np.testing.assert_array_equal(ep.state.tcp_twist, twist)
    np.testing.assert_array_equal(ep.state.wrench, wrench)
    np.testing.assert_array_equal(ep.state.q, q)
    np.testing.assert_array_equal(ep.state.dq, dq)
    np.testing.assert_array_equal(ep.state.gripper, np.full(len(src["t"]), 0.04))
    g = ep.gt_frames
    assert g is not None and len(g.t) == 100
    assert list(g.valid[:25]) == [False] * 25 and g.valid[25:].all()
    assert np.isnan(g.R[:25]).all() and np.isnan(g.origin[:25]).all()
    np.testing.assert_allclose(g.R[-1][:, 2], [0, 0, 1])
    assert set(g.kind[25:]) == {"surface_normal"}
    with h5py.File(path) as f:  # the wrench's convention is recorded next to it
        a = f["state/wrench"].attrs
        assert (a["frame"], a["point"], a["sign"]) == ("world", "tcp", "robot_on_environment")


def test_round_trip_images_png_lossless_depth_to_half_mm(episode):
    path, src = episode
    ep = load_episode(path)
    front, wrist = ep.images("front"), ep.images("wrist")
    assert len(front) == len(wrist) == 30 and (front.height, front.width) == (96, 128)
    np.testing.assert_array_equal(front.t, src["t_img"])
    assert list(front.renderer[:15]) == ["pybullet-tiny"] * 15
    assert front[20].renderer == "pybullet-tiny-mirror"
    for k, fr in enumerate(front):
        np.testing.assert_array_equal(fr.rgb, _image(k))
        assert fr.depth is None
    fr = wrist[-1]
    np.testing.assert_array_equal(fr.rgb, _image(29 + 7))
    np.testing.assert_allclose(fr.K, K_CAM)
    np.testing.assert_array_equal(fr.pose, _motion(src["t_img"][-1])[0])
    want = _depth(29)
    assert np.isnan(fr.depth[0, 0]) and np.isnan(fr.depth[0, 1])
    err = np.abs(fr.depth - want)[1:]
    assert err.max() <= 0.5e-3 + 1e-6 and err.max() > 0  # quantised to 1 mm, rounded
    with pytest.raises(KeyError, match="cameras"):
        ep.images("top")
    with pytest.raises(IndexError):
        front[30]


def test_jpeg_codec_is_lossy_but_keeps_channel_order(tmp_path):
    path = tmp_path / "episode_000000.h5"
    write_episode(path, duration=0.5, codec="jpeg", jpeg_quality=95)
    fr = load_episode(path).images("front")[3]
    diff = np.abs(fr.rgb.astype(int) - _image(3).astype(int))
    assert diff.mean() < 3.0
    # R ramps along x and B is constant 40: a BGR mix-up would put the ramp in channel 2
    assert abs(fr.rgb[:, :, 2].astype(float).mean() - 40.0) < 3.0


def test_state_buffer_grows_without_losing_rows(tmp_path):
    path = tmp_path / "episode_000000.h5"
    w = EpisodeWriter(path, _meta(), capacity=16)
    for k in range(1000):
        pose, twist = _motion(k * 1e-3)
        w.add_state(k * 1e-3, pose, twist, np.full(6, k), np.zeros(7), np.zeros(7), 0.0)
        w.add_command(k * 1e-3, _command(pose))  # the command buffer (256 rows) grows too
    w.finish(True, {})
    ep = load_episode(path)
    np.testing.assert_array_equal(ep.state.wrench[:, 0], np.arange(1000))
    np.testing.assert_array_equal(ep.commands.t, ep.state.t)
    np.testing.assert_allclose(ep.commands.pose[:, :3], ep.state.tcp_pose[:, :3], atol=1e-12)
    assert ep.gt_frames is None and ep.cameras == {} and ep.stage_events == []


def test_add_state_is_cheap(tmp_path):
    """What keeps add_state at ~2 µs (see ``fp-adapter`` benchmarks for the figure; tests assert
    no wall-clock time): no file I/O while recording, no per-row validation, and rows copied into
    a preallocated buffer that is not reallocated below its capacity."""
    w = EpisodeWriter(tmp_path / "episode_000000.h5", _meta(), capacity=4096)
    buf = w._state
    pose, twist = _motion(0.0)
    z6, z7 = np.zeros(6), np.zeros(7)
    for k in range(3000):
        w.add_state(k * 1e-3, pose, twist, z6, z7, z7, 0.0)
    w.add_state(3.0, pose, twist, np.full(6, np.nan), z7, z7, 0.0)  # checked at finish only
    assert w._state is buf and w.n_states == 3001
    assert list(tmp_path.iterdir()) == []  # nothing touched the disk
    with pytest.raises(DemoFormatError, match="row 3000"):
        w.finish(True, {})


# ---------------------------------------------------------------------------------------------
# Writer-side checks
# ---------------------------------------------------------------------------------------------
def test_writer_rejects_bad_meta_and_existing_file(episode, tmp_path):
    with pytest.raises(ValueError, match=r"meta\.seed"):
        EpisodeWriter(tmp_path / "a.h5", {"task": "x", "backend": "b", "parameters": {}})
    with pytest.raises(ValueError, match=r"meta\.parameters\.k"):
        EpisodeWriter(tmp_path / "a.h5", {**_meta(), "parameters": {"k": float("nan")}})
    with pytest.raises(ValueError, match="is not storable"):
        EpisodeWriter(tmp_path / "a.h5", {**_meta(), "extra": object()})
    with pytest.raises(FileExistsError):
        EpisodeWriter(episode[0], _meta())
    with pytest.raises(ValueError, match=r"end with \.h5"):
        EpisodeWriter(tmp_path / "a.hdf", _meta())


def test_update_meta_merges_and_validates(tmp_path):
    path = tmp_path / "episode_000000.h5"
    w = _short_writer(path)
    w.update_meta({"parameters": {"mass": np.float32(0.5)}, "operator": "expert"})
    with pytest.raises(ValueError, match=r"meta\.parameters"):
        w.update_meta({"parameters": [1, 2]})
    w.finish(True, {})
    meta = load_episode(path).meta
    assert meta["parameters"] == {"mass": 0.5} and meta["operator"] == "expert"
    assert meta["task"] == "push_and_flip"


def test_add_state_names_the_wrong_field(tmp_path):
    w = EpisodeWriter(tmp_path / "episode_000000.h5", _meta())
    pose, twist = _motion(0.0)
    with pytest.raises(ValueError, match=r"wrench has shape \(\)"):
        w.add_state(0.0, pose, twist, 0.0, np.zeros(7), np.zeros(7), 0.0)
    with pytest.raises(ValueError, match=r"tcp_pose has shape \(6,\)"):
        w.add_state(0.0, pose[:6], twist, np.zeros(6), np.zeros(7), np.zeros(7), 0.0)
    with pytest.raises(ValueError, match=r"gripper has shape \(2,\)"):
        w.add_state(0.0, pose, twist, np.zeros(6), np.zeros(7), np.zeros(7), [0.0, 0.0])
    assert w.n_states == 0
    with pytest.raises(ValueError, match=r"origin must be \(3,\)"):
        w.add_gt_frame(0.0, None, np.eye(3), "surface_normal")
    with pytest.raises(ValueError, match="rgb must be uint8"):
        w.add_image("front", 0.0, np.zeros((4, 4, 3)), None, K_CAM, pose, "r")
    w.add_image("front", 0.0, np.zeros((4, 4, 3), np.uint8), None, K_CAM, pose, "r")
    with pytest.raises(ValueError, match="does not follow"):
        w.add_image("front", 0.0, np.zeros((4, 4, 3), np.uint8), None, K_CAM, pose, "r")
    with pytest.raises(ValueError, match="differs from the camera"):
        w.add_image("front", 0.1, np.zeros((5, 4, 3), np.uint8), None, K_CAM, pose, "r")
    w.abort()
    with pytest.raises(RuntimeError, match="finished or aborted"):
        w.add_state(0.0, pose, twist, np.zeros(6), np.zeros(7), np.zeros(7), 0.0)


def _short_writer(path: Path, n: int = 50) -> EpisodeWriter:
    w = EpisodeWriter(path, _meta())
    for k in range(n):
        pose, twist = _motion(k * 1e-3)
        w.add_state(k * 1e-3, pose, twist, np.zeros(6), np.zeros(7), np.zeros(7), 0.0)
        if k == 0:
            w.add_command(0.0, _command(pose))
    return w


@pytest.mark.parametrize("corrupt, field, reason", [
    (lambda w: w._state.__setitem__((10, 16), np.nan), "state/wrench", "row 10"),
    (lambda w: w._state.__setitem__((20, 0), 0.0), "state/t", "strictly increasing"),
    (lambda w: w._state.__setitem__((5, 4), 3.0), "state/tcp_pose", "norm"),
    (lambda w: w.add_gt_frame(0.01, np.zeros(3), 2 * np.eye(3), "surface_normal"),
     "gt_frames/R", "not a rotation"),
    (lambda w: w.add_gt_frame(-0.01), "gt_frames/t", ">= 0"),
])
def test_finish_validates_and_leaves_nothing(tmp_path, corrupt, field, reason):
    path = tmp_path / "episode_000000.h5"
    w = _short_writer(path)
    corrupt(w)
    with pytest.raises(DemoFormatError, match=reason) as ei:
        w.finish(True, {})
    assert ei.value.field == field and ei.value.path == str(path)
    assert list(tmp_path.iterdir()) == []


def test_finish_needs_two_state_samples(tmp_path):
    with pytest.raises(DemoFormatError, match="at least 2"):
        _short_writer(tmp_path / "episode_000000.h5", n=1).finish(True, {})


# ---------------------------------------------------------------------------------------------
# Load-side validation: every kind of corruption names the file and the field
# ---------------------------------------------------------------------------------------------
def _replace(f: h5py.File, name: str, data: np.ndarray) -> None:
    attrs = dict(f[name].attrs)
    del f[name]
    f[name] = data
    f[name].attrs.update(attrs)


def _swap_times(f: h5py.File) -> None:
    t = f["state/t"][()]
    t[[10, 11]] = t[[11, 10]]
    f["state/t"][...] = t


def _set(name: str, index, value):
    def fn(f: h5py.File) -> None:
        a = f[name][()]
        a[index] = value
        f[name][...] = a
    return fn


CORRUPTIONS = {
    "missing dataset": (lambda f: f.__delitem__("state/wrench"), "state/wrench", "missing"),
    "missing group": (lambda f: f.__delitem__("stage_events"), "stage_events", "missing"),
    "wrong dtype": (lambda f: _replace(f, "state/q", f["state/q"][()].astype(np.float32)),
                    "state/q", "dtype float32 but the schema needs float64"),
    "wrong shape": (lambda f: _replace(f, "state/tcp_twist", f["state/tcp_twist"][:, :5]),
                    "state/tcp_twist", "shape"),
    "row count": (lambda f: _replace(f, "state/dq", f["state/dq"][1:]), "state/dq", "rows"),
    "non-monotonic time": (_swap_times, "state/t", "strictly increasing"),
    "repeated tick": (lambda f: _set("state/t", 11, f["state/t"][10])(f), "state/t",
                      r"t\[11\] = .* after t\[10\]"),
    "NaN": (_set("state/wrench", (100, 2), np.nan), "state/wrench", "row 100"),
    "inf camera pose": (_set("cameras/front/pose", (3, 0), np.inf), "cameras/front/pose",
                        "row 3"),
    "camera time": (_set("cameras/wrist/t", 4, 0.0), "cameras/wrist/t", "increasing"),
    "schema newer": (lambda f: f.attrs.__setitem__("schema_version", 99), "/@schema_version",
                     "newer"),
    "schema older": (lambda f: f.attrs.__setitem__("schema_version", 0), "/@schema_version",
                     "older"),
    "not an episode": (lambda f: f.attrs.__setitem__("format", "robomimic"), "/@format",
                       "robomimic"),
    "wrench frame": (lambda f: f["state/wrench"].attrs.__setitem__("frame", "flange"),
                     "state/wrench@frame", "flange"),
    "object dtype": (lambda f: _replace(f, "cameras/front/renderer",
                                        np.array(["a"] * 30, dtype=h5py.string_dtype())),
                     "cameras/front/renderer", "not allowed"),
    "offsets": (_set("cameras/front/rgb_offsets", -1, 10**9), "cameras/front/rgb_offsets",
                "len\\(rgb_data\\)"),
    "gt none row with a frame": (_set("gt_frames/R", 0, np.eye(3)), "gt_frames/R",
                                 "not NaN although kind is 'none'"),
    "meta json": (lambda f: f.attrs.__setitem__("meta_json", "{oops"), "/@meta_json",
                  "invalid JSON"),
    "meta disagrees": (lambda f: f.attrs.__setitem__("task", "other"), "/@task", "disagrees"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_load_rejects_corruption_naming_file_and_field(episode, tmp_path, case):
    corrupt, field, reason = CORRUPTIONS[case]
    path = _copy(episode[0], tmp_path)
    with h5py.File(path, "r+") as f:
        corrupt(f)
    with pytest.raises(DemoFormatError, match=reason) as ei:
        load_episode(path)
    assert ei.value.field == field
    assert str(path) in str(ei.value) and field in str(ei.value)


@pytest.mark.parametrize("how", ["truncated", "garbage"])
def test_load_rejects_truncated_or_foreign_file(episode, tmp_path, how):
    path = _copy(episode[0], tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2] if how == "truncated" else b"not hdf5 " * 100)
    with pytest.raises(DemoFormatError) as ei:
        load_episode(path)
    assert ei.value.path == str(path) and ei.value.field == "<file>"


def test_corrupt_image_bytes_fail_on_decode_with_field(episode, tmp_path):
    path = _copy(episode[0], tmp_path)
    with h5py.File(path, "r+") as f:
        off = f["cameras/front/rgb_offsets"][()]
        data = f["cameras/front/rgb_data"][()]
        data[off[3]:off[4]] = 7
        f["cameras/front/rgb_data"][...] = data
    seq = load_episode(path).images("front")
    seq[2]  # neighbours unaffected
    with pytest.raises(DemoFormatError, match=r"cameras/front/rgb_data\[3\]"):
        seq[3]


def test_error_pickles_across_processes(tmp_path):
    e = DemoFormatError(tmp_path / "x.h5", "state/t", "bad")
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.path, e2.field, e2.reason, str(e2)) == (e.path, e.field, e.reason, str(e))
    assert isinstance(e2, ValueError)


# ---------------------------------------------------------------------------------------------
# Atomicity
# ---------------------------------------------------------------------------------------------
def test_exception_mid_write_leaves_no_file(tmp_path, monkeypatch):
    orig = writer._write_episode_arrays

    def boom(f, d, w):
        f.create_group("state")  # part of the file exists when the failure happens
        raise OSError("disk full")

    monkeypatch.setattr(writer, "_write_episode_arrays", boom)
    with pytest.raises(OSError, match="disk full"):
        _short_writer(tmp_path / "episode_000000.h5").finish(True, {})
    monkeypatch.setattr(writer, "_write_episode_arrays", orig)
    assert list(tmp_path.iterdir()) == []


def test_context_manager_aborts(tmp_path):
    path = tmp_path / "episode_000000.h5"
    with pytest.raises(ZeroDivisionError), _short_writer(path):
        1 / 0  # noqa: B018
    with pytest.raises(RuntimeError, match="without finish"), _short_writer(path):
        pass
    assert list(tmp_path.iterdir()) == []


def test_hard_crash_mid_write_keeps_finished_episodes(episode, tmp_path):
    """A process killed while writing leaves only a hidden temp file; finished episodes stay
    readable, listings and inspect ignore the temp (inspect reports it)."""
    done = _copy(episode[0], tmp_path, "episode_000000.h5")
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(REPO)!r})
        import numpy as np
        from fp_adapter.data import writer as dm
        def crash(f, d, w):
            f.create_dataset("state/t", data=d["state"]["t"])
            f.flush()
            os._exit(17)
        dm._write_episode_arrays = crash
        w = dm.EpisodeWriter({str(tmp_path / "episode_000001.h5")!r},
                            {{"task": "t", "backend": "b", "seed": 1, "parameters": {{}}}})
        for k in range(100):
            w.add_state(k * 1e-3, [0, 0, 0, 1, 0, 0, 0], np.zeros(6), np.zeros(6),
                        np.zeros(7), np.zeros(7), 0.0)
        from fp_adapter.runtime.controller_types import MotionForceCommand
        w.add_command(0.0, MotionForceCommand(pose=[0, 0, 0, 1, 0, 0, 0]))
        w.finish(True, {{}})
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert r.returncode == 17, r.stderr.decode()
    temps = list_temp_files(tmp_path)
    assert len(temps) == 1 and temps[0].name.startswith(".episode_000001.h5.")
    assert not (tmp_path / "episode_000001.h5").exists()
    assert list_episodes(tmp_path) == [done]
    load_episode(done)
    rep = inspect_dir(tmp_path)
    assert rep["episodes"] == 1 and rep["invalid"] == [] and rep["temp_files"] == [temps[0].name]


def test_list_episodes_natural_order_ignores_temp_and_others(tmp_path):
    for name in ("episode_10.h5", "episode_9.h5", "episode_100.h5", ".episode_2.h5.0123456789ab.tmp",
                 ".hidden.h5", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "sub.h5").mkdir()
    assert [p.name for p in list_episodes(tmp_path)] == [
        "episode_9.h5", "episode_10.h5", "episode_100.h5"]
    assert [p.name for p in list_temp_files(tmp_path)] == [".episode_2.h5.0123456789ab.tmp"]
    with pytest.raises(FileNotFoundError):
        list_episodes(tmp_path / "missing")


# ---------------------------------------------------------------------------------------------
# Inspect
# ---------------------------------------------------------------------------------------------
def test_inspect_measures_rates_and_summarises(tmp_path):
    for k, (mass, mat, ok) in enumerate([(0.1, "wood", True), (0.3, "foam", False),
                                         (0.2, "wood", True)]):
        write_episode(tmp_path / episode_filename(k), seed=k, mass=mass, material=mat,
                      success=ok)
    bad = tmp_path / episode_filename(3)
    _copy(tmp_path / episode_filename(0), tmp_path, bad.name)
    with h5py.File(bad, "r+") as f:
        _set("state/wrench", (7, 0), np.nan)(f)
    rep = inspect_dir(tmp_path)
    json.dumps(rep, allow_nan=False)  # JSON-ready
    assert rep["files"] == 4 and rep["episodes"] == 3
    assert rep["success_rate"] == pytest.approx(2 / 3)
    assert len(rep["invalid"]) == 1 and rep["invalid"][0]["file"] == bad.name
    assert "state/wrench" in rep["invalid"][0]["error"]
    s = rep["streams"]
    assert abs(s["state"]["rate_hz"] - 1000.0) < 10.0
    assert abs(s["cameras/front"]["rate_hz"] - 15.0) < 0.3
    assert abs(s["gt_frames"]["rate_hz"] - 50.0) < 0.5
    assert abs(s["commands"]["rate_hz"] - 50.0) < 0.5 and rep["without_command_stream"] == []
    # the rate is (n - 1) / span: n / span would read 15.5 Hz for these 30 frames in ~1.93 s
    t = load_episode(tmp_path / episode_filename(0)).images("front").t
    per_ep = (len(t) - 1) / (t[-1] - t[0])
    assert s["cameras/front"]["rate_hz_range"][0] <= per_ep <= s["cameras/front"]["rate_hz_range"][1]
    assert s["state"]["count"] == 3 and s["state"]["duration_s"]["max"] == pytest.approx(2.0, abs=2e-3)
    p = rep["parameters"]
    assert p["object.mass"] == {"min": 0.1, "max": 0.3}
    assert p["object.size[1]"] == {"min": pytest.approx(0.04), "max": pytest.approx(0.06)}
    assert p["material"] == {"values": ["foam", "wood"]}
    assert rep["stages"] == {"flip": pytest.approx(2 / 3), "push": 1.0}
    assert rep["tasks"] == {"push_and_flip": 3} and rep["backends"] == {"pybullet": 3}


def test_inspect_empty_dir(tmp_path):
    rep = inspect_dir(tmp_path)
    assert rep["episodes"] == 0 and rep["success_rate"] is None and rep["streams"] == {}


# ---------------------------------------------------------------------------------------------
# Labels
# ---------------------------------------------------------------------------------------------
def _labels(span: float = 2.0, fz: float = -10.0) -> dict:
    t = np.arange(0.0, span - 0.02, 0.02)  # 50 Hz
    n = len(t)
    R = np.stack([axis_angle_to_matrix([0, 1, 0], 0.1 * k / n) for k in range(n)])
    mask = np.zeros((n, 6), np.uint8)
    mask[n // 4:, 2] = 1
    wref = np.full((n, 6), np.nan)
    wref[:, 2] = fz
    return {"t": t, "R": R, "rot6d": np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1),
            "mask": mask.astype(bool), "wrench_ref": wref,
            "mode": ["free" if k < n // 4 else "surface" for k in range(n)],
            "power_source": ["none" if k < n // 4 else "dissipative" for k in range(n)],
            "confidence": np.linspace(0.0, 1.0, n)}


PROV = {"recovery": "adaptive", "frame": "tcp", "rate_hz": 50.0, "code_version": "0.1.0"}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_labels_write_load_replace(episode, tmp_path):
    path = _copy(episode[0], tmp_path)
    before = load_episode(path)
    write_labels(path, "adaptive", _labels(), PROV)
    write_labels(path, "wrench_only", _labels(fz=-5.0), {**PROV, "recovery": "wrench_only"})
    lab = load_labels(path, "adaptive")
    want = _labels()
    np.testing.assert_array_equal(lab.t, want["t"])
    np.testing.assert_array_equal(lab.arrays["R"], want["R"])
    assert lab.arrays["mask"].dtype == np.uint8 and lab.arrays["mask"][-1, 2] == 1
    assert [b.decode() for b in lab.arrays["mode"][:1]] == ["free"]
    assert lab.attrs["recovery"] == "adaptive" and lab.attrs["method"] == "adaptive"
    assert lab.attrs["schema_version"] == SCHEMA_VERSION
    size_once = path.stat().st_size
    for fz in (-11.0, -12.0, -13.0):  # replacement: new content, the other method untouched
        write_labels(path, "adaptive", _labels(fz=fz), PROV)
    ep = load_episode(path)
    assert sorted(ep.labels) == ["adaptive", "wrench_only"]
    assert ep.labels["adaptive"].arrays["wrench_ref"][0, 2] == -13.0
    assert ep.labels["wrench_only"].arrays["wrench_ref"][0, 2] == -5.0
    assert path.stat().st_size <= size_once + 4096  # replaced groups do not pile up
    np.testing.assert_array_equal(ep.state.wrench, before.state.wrench)
    np.testing.assert_array_equal(ep.images("wrist")[5].rgb, before.images("wrist")[5].rgb)
    assert ep.meta == before.meta and ep.created_unix == before.created_unix
    assert list_temp_files(tmp_path) == []
    with pytest.raises(KeyError, match="present"):
        load_labels(path, "power_min")


@pytest.mark.parametrize("change, field, reason", [
    (lambda a, p: a.__setitem__("rot6d", a["rot6d"][:, [3, 4, 5, 0, 1, 2]]), "rot6d",
     "differs from"),
    (lambda a, p: p.pop("frame"), "@frame", "need frame"),
    (lambda a, p: a.__setitem__("mode", ["screw"] * len(a["t"])), "mode", "unknown values"),
    (lambda a, p: a.__setitem__("t", a["t"] + 1.0), "t", "leaves the state span"),
    (lambda a, p: a["wrench_ref"].__setitem__((-1, 2), np.nan), "wrench_ref",
     "force-controlled"),
    (lambda a, p: a.__setitem__("R", a["R"] * 1.01), "R", "not a rotation"),
    (lambda a, p: a.__setitem__("mask", np.full((len(a["t"]), 6), 2)), "mask", "0 and 1"),
    (lambda a, p: a.__setitem__("confidence", a["confidence"][:-1]), "confidence", "rows"),
])
def test_bad_labels_rejected_file_untouched(episode, tmp_path, change, field, reason):
    path = _copy(episode[0], tmp_path)
    arrays, prov = _labels(), dict(PROV)
    change(arrays, prov)
    digest = _sha(path)
    with pytest.raises(DemoFormatError, match=reason) as ei:
        write_labels(path, "adaptive", arrays, prov)
    assert ei.value.field == f"labels/adaptive/{field}".replace("/@", "@")
    assert _sha(path) == digest and list_temp_files(tmp_path) == []


def test_labels_crash_before_rename_keeps_old_file(episode, tmp_path, monkeypatch):
    path = _copy(episode[0], tmp_path)
    write_labels(path, "adaptive", _labels(), PROV)
    digest = _sha(path)

    def fail(tmp, final):
        raise OSError("power cut")

    monkeypatch.setattr(aio, "commit_replace", fail)
    with pytest.raises(OSError, match="power cut"):
        write_labels(path, "adaptive", _labels(fz=-20.0), PROV)
    assert _sha(path) == digest and list_temp_files(tmp_path) == []
    assert load_labels(path, "adaptive").arrays["wrench_ref"][0, 2] == -10.0


def test_corrupt_labels_make_the_episode_invalid(episode, tmp_path):
    path = _copy(episode[0], tmp_path)
    write_labels(path, "adaptive", _labels(), PROV)
    with h5py.File(path, "r+") as f:
        _set("labels/adaptive/t", 3, 0.0)(f)
    with pytest.raises(DemoFormatError, match="labels/adaptive/t"):
        load_episode(path)
    with pytest.raises(DemoFormatError, match="labels/adaptive/t"):
        load_labels(path, "adaptive")


# ---------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------
def test_plot_episode_writes_a_png_atomically(episode, tmp_path):
    out = plot_episode(episode[0], tmp_path / "ep0.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (800, 1000, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # curves and bars, not a blank page
    assert [p.name for p in tmp_path.iterdir()] == ["ep0.png"]
    bad = _copy(episode[0], tmp_path)
    with h5py.File(bad, "r+") as f:
        del f["state/t"]
    with pytest.raises(DemoFormatError, match="state/t"):
        plot_episode(bad, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()
