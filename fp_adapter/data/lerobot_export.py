"""``fp-adapter export lerobot``: demonstration episodes -> a LeRobotDataset v3, written with
LeRobot's own dataset library (the optional extra ``fp-adapter[lerobot]``: the standalone
``lerobot-dataset`` package, imported as ``ledataset``).

LeRobot has one frame rate for every feature; our episodes have a stream per rate (1 kHz state,
15 Hz images, 50 Hz labels). The export samples them all at the frame times
``t_k = k / fps`` (s from episode start, k = 0, 1, ... while ``t_k + action_dt`` lies inside the
state stream) with a zero-order hold (the latest sample at or before ``t_k``). The conventions,
which the adapters (``--policy lerobot:PATH``, :mod:`fp_adapter.serving.lerobot_policy`) assume:

* ``observation.state`` (8,) float32: TCP pose ``[x, y, z, qw, qx, qy, qz]`` (m, world; scalar
  first, as everywhere in fp_adapter, *not* scipy's ``[x, y, z, w]``) and the gripper width (m);
  the quaternion lies in one hemisphere, the one of :data:`QUAT_REFERENCE` (``q . ref >= 0``),
  so that a tool pointing down does not flip sign between frames.
* ``observation.environment_state`` (6,) float32: the wrench ``[f, m]`` (N, N*m) the robot
  applies to the environment, about the TCP, world axes, gravity-compensated (LeRobot's slot for
  non-visual environment input: policies such as ACT read it).
* ``observation.images.<camera>`` (H, W, 3) uint8 images: the latest frame of each camera.
* ``action`` (8,) float32: the *commanded* TCP pose at ``t_k + action_dt`` (the command stream's
  target, absolute, same quaternion hemisphere) and the gripper width then. The k-th action of a
  chunk predicted at ``t`` is therefore due at ``t + (k + 1) * action_dt``.
* ``fp.wrench_window`` (n, 6) float32, n = state rate / fps: the 1 kHz wrench over the frame's
  interval ``(t_k - 1/fps, t_k]`` (oldest first; the first frame repeats the first sample), the
  multi-rate stream LeRobot cannot hold otherwise. ``fp.t`` (1,) float64: ``t_k``;
  ``fp.camera.<camera>.t`` / ``.K`` (9,, row-major px) / ``.pose`` (7,, camera in world, OpenCV
  axes): when the frame was taken and with which calibration. With labels, ``fp.if.rot6d`` (6,,
  interaction frame relative to the TCP, its first two columns), ``fp.if.mask`` (6,, 1 = force
  control), ``fp.if.wrench_ref`` (6,, IF axes; 0 where the axis is position-controlled).
  The ``fp.`` prefix keeps them out of LeRobot policies' inputs (which take every other
  ``observation.*`` key).
* ``task``: the task name. Episode metadata (source file, seed, success, stages, stage events,
  backend, label method) and these conventions go to ``meta/fp_adapter.json``.

The dataset is written into a temporary directory beside ``OUT`` and renamed into place, so an
error leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.data.command_stream import require_commands
from fp_adapter.data.reader import Episode, list_episodes, load_episode
from fp_adapter.learning.local_dataset import hold_index
from fp_adapter.spatial import matrices_to_rot6d

__all__ = [
    "ExportSettings",
    "QUAT_REFERENCE",
    "STATE_KEY",
    "ENV_KEY",
    "ACTION_KEY",
    "WINDOW_KEY",
    "META_FILE",
    "EXPORT_FORMAT",
    "image_key",
    "hemisphere",
    "frame_times",
    "episode_frames",
    "features_for",
    "export_lerobot",
    "require_lerobot_dataset",
]

STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
ACTION_KEY = "action"
WINDOW_KEY = "fp.wrench_window"
TIME_KEY = "fp.t"
META_FILE = "meta/fp_adapter.json"
EXPORT_FORMAT = "fp_adapter.data.lerobot_export"
EXPORT_VERSION = 1
#: Quaternion hemisphere of the export and the adapters: ``q . QUAT_REFERENCE >= 0``. The tasks'
#: tools point down (about 180 deg about world x), whose quaternions are near +-[0, 1, 0, 0].
QUAT_REFERENCE = (0.0, 1.0, 0.0, 0.0)
_STATE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
_WRENCH_NAMES = ["fx", "fy", "fz", "mx", "my", "mz"]


def image_key(camera: str) -> str:
    """The LeRobot feature of ``camera``'s images."""
    return f"observation.images.{camera}"


@dataclass(frozen=True)
class ExportSettings:
    """``fps``: frames per s (LeRobot's single rate); ``action_dt``: s from a frame to its action
    (a multiple of 1/fps, so that LeRobot's ``delta_timestamps`` hit frames); ``labels``: label
    method to export (None: none; ``"auto"``: ``adaptive`` when every episode has it);
    ``repo_id``: the dataset's name in its metadata; ``quat_reference``: the hemisphere."""

    fps: int = 10
    action_dt: float = 0.1
    labels: str | None = "auto"
    repo_id: str = "fp_adapter/demos"
    quat_reference: tuple[float, float, float, float] = QUAT_REFERENCE

    def check(self) -> None:
        """``ValueError`` naming the bad setting."""
        if not 1 <= int(self.fps) <= 1000:
            raise ValueError(f"--fps {self.fps}: expected 1..1000 frames per s")
        if not (np.isfinite(self.action_dt) and self.action_dt > 0):
            raise ValueError(f"--action-dt {self.action_dt}: expected a time > 0 s")
        steps = self.action_dt * self.fps
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"--action-dt {self.action_dt} s is not a multiple of 1/fps = "
                             f"{1 / self.fps:g} s (LeRobot's delta_timestamps must hit frames)")
        ref = np.asarray(self.quat_reference, float)
        if ref.shape != (4,) or not np.isfinite(ref).all() or abs(np.linalg.norm(ref) - 1) > 1e-6:
            raise ValueError(f"quat_reference {self.quat_reference}: expected a unit quaternion "
                             f"[w, x, y, z]")


def hemisphere(q: np.ndarray, ref: Sequence[float] = QUAT_REFERENCE) -> np.ndarray:
    """Quaternions ``q`` (..., 4) ``[w, x, y, z]`` negated where ``q . ref < 0`` (a copy)."""
    q = np.array(q, dtype=float)
    s = np.where(q @ np.asarray(ref, float) < 0.0, -1.0, 1.0)
    return q * s[..., None]


def frame_times(ep: Episode, settings: ExportSettings) -> np.ndarray:
    """The frame times ``k / fps`` (s) from the first time every camera has a frame while the
    action time ``t + action_dt`` stays inside the state stream; ``ValueError`` naming the file
    when there is none."""
    t_state = ep.state.t
    start = max([float(t_state[0])] + [float(c.t[0]) for c in ep.cameras.values() if len(c)])
    if any(len(c) == 0 for c in ep.cameras.values()):
        raise ValueError(f"{ep.path}: a camera has no frames")
    k0 = int(np.ceil(start * settings.fps - 1e-9))
    k1 = int(np.floor((float(t_state[-1]) - settings.action_dt) * settings.fps + 1e-9))
    if k1 < k0:
        raise ValueError(f"{ep.path}: {ep.duration_s:.3f} s of state is too short for one frame "
                         f"with --action-dt {settings.action_dt} s")
    return np.arange(k0, k1 + 1) / settings.fps


def _state_rate_window(ep: Episode, fps: int) -> int:
    dt = np.diff(ep.state.t)
    med = float(np.median(dt))
    n = int(round(1.0 / (fps * med)))
    if n < 1:
        raise ValueError(f"{ep.path}: state stream at {1 / med:.1f} Hz is slower than --fps {fps}")
    return n


def _label_arrays(ep: Episode, method: str, t: np.ndarray) -> dict[str, np.ndarray]:
    lab = ep.labels.get(method)
    if lab is None:
        raise ValueError(f"{ep.path}: no labels /labels/{method} (run `fp-adapter label`)")
    if lab.attrs.get("frame") != "tcp":
        raise ValueError(f"{ep.path}: /labels/{method} has frame {lab.attrs.get('frame')!r}, "
                         f"expected 'tcp'")
    i = hold_index(lab.t, t)
    mask = np.asarray(lab.arrays["mask"])[i].astype(np.float32)
    wref = np.asarray(lab.arrays["wrench_ref"], float)[i]
    wref = np.where(mask > 0, wref, 0.0)  # NaN ("-" in the paper) only on position axes
    if not np.isfinite(wref).all():
        raise ValueError(f"{ep.path}: /labels/{method}/wrench_ref is not finite on a force axis")
    return {"fp.if.rot6d": matrices_to_rot6d(np.asarray(lab.arrays["R"], float)[i]).astype(np.float32),
            "fp.if.mask": mask, "fp.if.wrench_ref": wref.astype(np.float32)}


def episode_frames(ep: Episode, settings: ExportSettings,
                   labels: str | None = None) -> dict[str, np.ndarray]:
    """Every non-image feature of ``ep``'s frames (module docstring), as arrays with one row per
    frame, and per camera the index of its frame (``"frame_index.<camera>"``). Pure numpy: what
    the export writes and its test compares with."""
    t = frame_times(ep, settings)
    st = ep.state
    i = hold_index(st.t, t)
    ref = settings.quat_reference
    pose = st.tcp_pose[i].copy()
    pose[:, 3:] = hemisphere(pose[:, 3:], ref)
    out: dict[str, np.ndarray] = {
        TIME_KEY: t[:, None],
        STATE_KEY: np.concatenate([pose, st.gripper[i, None]], axis=1).astype(np.float32),
        ENV_KEY: st.wrench[i].astype(np.float32)}
    cmds = require_commands(ep)
    ta = t + settings.action_dt
    target = cmds.pose_at(ta)
    target[:, 3:] = hemisphere(target[:, 3:], ref)
    grip = st.gripper[hold_index(st.t, ta)]
    out[ACTION_KEY] = np.concatenate([target, grip[:, None]], axis=1).astype(np.float32)
    n = _state_rate_window(ep, settings.fps)
    win = np.clip(i[:, None] + np.arange(-n + 1, 1)[None, :], 0, len(st.t) - 1)
    out[WINDOW_KEY] = st.wrench[win].astype(np.float32)
    for cam, seq in sorted(ep.cameras.items()):
        j = hold_index(seq.t, t)
        out[f"frame_index.{cam}"] = j
        out[f"fp.camera.{cam}.t"] = seq.t[j][:, None]
        out[f"fp.camera.{cam}.K"] = seq.K[j].reshape(-1, 9).astype(np.float32)
        out[f"fp.camera.{cam}.pose"] = seq.pose[j].astype(np.float32)
    if labels is not None:
        out.update(_label_arrays(ep, labels, t))
    return out


def features_for(ep: Episode, frames: dict[str, np.ndarray]) -> dict[str, dict]:
    """LeRobot's ``features`` dict for frames of ``ep`` (dtype, shape, names)."""
    feats: dict[str, dict] = {
        STATE_KEY: {"dtype": "float32", "shape": (8,), "names": list(_STATE_NAMES)},
        ENV_KEY: {"dtype": "float32", "shape": (6,), "names": list(_WRENCH_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (8,), "names": list(_STATE_NAMES)},
        WINDOW_KEY: {"dtype": "float32", "shape": tuple(frames[WINDOW_KEY].shape[1:]),
                     "names": None},
        TIME_KEY: {"dtype": "float64", "shape": (1,), "names": None}}
    for cam, seq in sorted(ep.cameras.items()):
        feats[image_key(cam)] = {"dtype": "image", "shape": (seq.height, seq.width, 3),
                                 "names": ["height", "width", "channels"]}
        feats[f"fp.camera.{cam}.t"] = {"dtype": "float64", "shape": (1,), "names": None}
        feats[f"fp.camera.{cam}.K"] = {"dtype": "float32", "shape": (9,), "names": None}
        feats[f"fp.camera.{cam}.pose"] = {"dtype": "float32", "shape": (7,),
                                          "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]}
    for key in ("fp.if.rot6d", "fp.if.mask", "fp.if.wrench_ref"):
        if key in frames:
            feats[key] = {"dtype": "float32", "shape": (6,), "names": None}
    return feats


def require_lerobot_dataset():
    """LeRobot's dataset class: the standalone library's
    (``ledataset.datasets.lerobot_dataset.LeRobotDataset``) or, in LeRobot's own environment,
    ``lerobot.datasets.lerobot_dataset.LeRobotDataset`` (the same code); a ``RuntimeError``
    saying how to install the extra when neither imports."""
    errors = []
    for module in ("ledataset.datasets.lerobot_dataset", "lerobot.datasets.lerobot_dataset"):
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                return importlib.import_module(module).LeRobotDataset
        except ImportError as exc:
            errors.append(f"{module}: {exc}")
    raise RuntimeError(f"export lerobot needs LeRobot's dataset library: pip install "
                       f"'fp-adapter[lerobot]' ({'; '.join(errors)})")


def _resolve_labels(episodes: list[Episode], wanted: str | None) -> str | None:
    if wanted is None:
        return None
    if wanted == "auto":
        return "adaptive" if all("adaptive" in ep.labels for ep in episodes) else None
    for ep in episodes:
        if wanted not in ep.labels:
            raise ValueError(f"{ep.path}: no labels /labels/{wanted} (run `fp-adapter label "
                             f"--method {wanted}`, or export without --labels)")
    return wanted


def _episode_record(ep: Episode, index: int, frames: dict[str, np.ndarray],
                    labels: str | None) -> dict[str, Any]:
    return {"episode_index": index, "file": ep.path.name, "task": ep.task,
            "backend": ep.backend, "seed": int(ep.seed), "success": bool(ep.success),
            "stages": {k: float(v) for k, v in ep.stages.items()},
            "stage_events": [[float(t), str(n)] for t, n in ep.stage_events],
            "frames": int(frames[TIME_KEY].shape[0]), "t0": float(frames[TIME_KEY][0, 0]),
            "labels": labels}


def _conventions(settings: ExportSettings) -> dict[str, str]:
    return {
        STATE_KEY: "TCP pose [x, y, z, qw, qx, qy, qz] (m, world, scalar-first quaternion in "
                   "the hemisphere q . quat_reference >= 0) + gripper width (m)",
        ENV_KEY: "wrench [fx, fy, fz, mx, my, mz] (N, N*m) robot on environment, about the TCP, "
                 "world axes, gravity-compensated",
        ACTION_KEY: f"commanded TCP pose at t + {settings.action_dt} s (absolute, world, same "
                    f"hemisphere) + gripper width (m); action k of a chunk predicted at t is "
                    f"due at t + (k + 1) * action_dt",
        WINDOW_KEY: "1 kHz wrench over (t - 1/fps, t], oldest first, same frame as "
                    "observation.environment_state",
        "images": "the latest frame of each camera at or before t; fp.camera.<cam>.t/K/pose "
                  "give its time, intrinsics (px, row-major) and pose (world, OpenCV axes)",
        "time": "fp.t: s from episode start; timestamp = t - t0 of the episode"}


def export_lerobot(demos: str | os.PathLike, out: str | os.PathLike,
                   settings: ExportSettings = ExportSettings(),
                   progress: bool = False) -> dict[str, Any]:
    """Write the episodes of ``demos`` as a LeRobotDataset v3 into the new directory ``out``
    (module docstring). Returns a summary: out, episodes, frames, fps, action_dt, features,
    labels, cameras."""
    from fp_adapter.output_paths import ensure_new_dir

    settings.check()
    out = ensure_new_dir(out, "OUT")
    paths = list_episodes(demos)
    if not paths:
        raise ValueError(f"{demos}: no episode files (collect some with `fp-adapter collect`)")
    dataset_cls = require_lerobot_dataset()
    episodes = [load_episode(p) for p in paths]
    labels = _resolve_labels(episodes, settings.labels)
    first = episodes[0]
    frames0 = episode_frames(first, settings, labels)
    features = features_for(first, frames0)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    records = []
    try:
        root = tmp / "dataset"
        with contextlib.redirect_stdout(io.StringIO()):  # keep --json's stdout clean
            ds = dataset_cls.create(repo_id=settings.repo_id, fps=int(settings.fps),
                                    features=features, root=root, robot_type="fp_adapter",
                                    use_videos=False)
        for idx, ep in enumerate(episodes):
            frames = frames0 if idx == 0 else episode_frames(ep, settings, labels)
            got = features_for(ep, frames)
            if got != features:
                diff = sorted(k for k in set(got) | set(features) if got.get(k) != features.get(k))
                raise ValueError(f"{ep.path}: features {diff} differ from those of "
                                 f"{first.path.name} (cameras, image sizes or labels)")
            _add_episode(ds, ep, frames)
            records.append(_episode_record(ep, idx, frames, labels))
            if progress:
                print(f"exported {ep.path.name}: {records[-1]['frames']} frames", flush=True,
                      file=sys.stderr)
        with contextlib.redirect_stdout(io.StringIO()):
            ds.finalize()
        meta = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "fps": int(settings.fps),
                "action_dt": float(settings.action_dt), "settings": asdict(settings),
                "quat_reference": list(settings.quat_reference), "source": str(demos),
                "labels": labels, "cameras": sorted(first.cameras),
                "conventions": _conventions(settings), "episodes": records}
        (root / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
        if out.exists():
            out.rmdir()
        os.replace(root, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"out": str(out), "episodes": len(records),
            "frames": sum(r["frames"] for r in records), "fps": int(settings.fps),
            "action_dt": float(settings.action_dt), "labels": labels,
            "cameras": sorted(first.cameras), "features": sorted(features)}


def _add_episode(ds: Any, ep: Episode, frames: dict[str, np.ndarray]) -> None:
    """Add ``ep``'s frames to the LeRobot dataset ``ds`` and save the episode."""
    n = frames[TIME_KEY].shape[0]
    cams = sorted(ep.cameras)
    decoded = {cam: {} for cam in cams}  # frame index -> rgb: 15 Hz frames repeat at 10 Hz
    for k in range(n):
        frame: dict[str, Any] = {"task": ep.task}  # LeRobot's timestamp: k / fps = t - t0
        for key, arr in frames.items():
            if not key.startswith("frame_index."):
                frame[key] = arr[k]
        for cam in cams:
            j = int(frames[f"frame_index.{cam}"][k])
            if j not in decoded[cam]:
                decoded[cam] = {j: ep.images(cam)[j].rgb}
            frame[image_key(cam)] = decoded[cam][j]
        ds.add_frame(frame)
    with contextlib.redirect_stdout(io.StringIO()):
        ds.save_episode()
