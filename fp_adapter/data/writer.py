"""Writing episodes: :class:`EpisodeWriter` records one episode in memory (state ticks, images,
ground-truth frames, stage events, the command stream) and writes it atomically as one file of
:mod:`fp_adapter.data.schema`'s format, validated first, never over another writer's file."""

from __future__ import annotations

import json
import os
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from fp_adapter import __version__
from fp_adapter.atomic_io import commit_new, commit_replace, temp_path
from fp_adapter.data.command_stream import (
    _COMMAND_WIDTH,
    _command_arrays,
    _command_row,
    _write_commands,
)
from fp_adapter.data.schema import (
    _CAMERA_ATTRS,
    _CRC_ATTRS,
    _GT_ATTRS,
    _METHOD_RE,
    _STATE_ATTRS,
    _STATE_FIELDS,
    _STATE_SHAPES,
    _STATE_WIDTH,
    DEPTH_UNIT_M,
    EPISODE_SUFFIX,
    FORMAT_NAME,
    GT_NONE,
    SCHEMA_VERSION,
    DemoFormatError,
    _check_meta,
    _dataset,
    _FieldError,
    _plain,
    _to_bytes_array,
    claim_path,
    depth_to_mm,
    episode_filename,
    episode_index,
)
from fp_adapter.data.validation import _validate_episode_arrays

__all__ = ["EpisodeWriter"]


# ---------------------------------------------------------------------------------------------
# Image codecs
# ---------------------------------------------------------------------------------------------
def _encode_rgb(rgb: np.ndarray, codec: str, jpeg_quality: int, png_level: int) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if codec == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, png_level])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError(f"cv2 failed to encode a {rgb.shape} image as {codec}")
    return buf.tobytes()


def _encode_depth(depth: np.ndarray, png_level: int) -> bytes:
    ok, buf = cv2.imencode(".png", depth_to_mm(depth), [cv2.IMWRITE_PNG_COMPRESSION, png_level])
    if not ok:
        raise RuntimeError(f"cv2 failed to encode a {depth.shape} depth image")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
@dataclass
class _CameraBuffer:
    height: int
    width: int
    has_depth: bool
    t: list[float] = field(default_factory=list)
    K: list[np.ndarray] = field(default_factory=list)
    pose: list[np.ndarray] = field(default_factory=list)
    renderer: list[str] = field(default_factory=list)
    rgb: list[bytes] = field(default_factory=list)
    depth: list[bytes] = field(default_factory=list)


class EpisodeWriter:
    """Records one episode in memory and writes it atomically on :meth:`finish`.

    ``meta`` must hold ``task`` (str), ``backend`` (str), ``seed`` (int) and ``parameters`` (a
    nested dict of numbers, str, bools, lists); any other JSON-able keys are kept. It is copied
    at construction (later changes by the caller are not recorded). ``image_codec`` is ``"png"``
    (lossless) or ``"jpeg"`` (``jpeg_quality`` 1..100); depth is always 16-bit PNG in mm.
    Refuses an existing ``path`` unless ``overwrite``. Without ``overwrite`` the file is created
    exclusively at :meth:`finish`: if another writer took ``path`` in the meantime, ``finish``
    raises ``FileExistsError`` (nothing is overwritten, nothing written), or with ``renumber``
    (only for ``episode_<index>.h5`` names) takes the next free, unclaimed index and updates
    :attr:`path`.

    As a context manager it aborts on an exception, and also when the block ends without
    :meth:`finish` or :meth:`abort` (then it raises, so data is never dropped silently).
    """

    def __init__(self, path: str | os.PathLike, meta: Mapping[str, Any], *,
                 image_codec: str = "png", jpeg_quality: int = 90, png_compression: int = 3,
                 overwrite: bool = False, renumber: bool = False,
                 capacity: int = 16384) -> None:
        self.path = Path(path)
        if self.path.suffix != EPISODE_SUFFIX:
            raise ValueError(f"{self.path}: episode files end with {EPISODE_SUFFIX}")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path.parent}: directory does not exist")
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path}: exists (pass overwrite=True to replace it)")
        if renumber and (overwrite or episode_index(self.path) is None):
            raise ValueError(f"{self.path}: renumber needs an episode_<index>.h5 name and no "
                             "overwrite")
        if image_codec not in ("png", "jpeg"):
            raise ValueError(f"image_codec must be 'png' or 'jpeg', got {image_codec!r}")
        if not 1 <= int(jpeg_quality) <= 100 or not 0 <= int(png_compression) <= 9:
            raise ValueError("jpeg_quality must be 1..100 and png_compression 0..9")
        plain = _plain(dict(meta), "meta")
        try:
            _check_meta(plain)
        except _FieldError as e:
            raise ValueError(f"{self.path}: {e.field}: {e.reason}") from None
        self.meta: dict[str, Any] = plain
        self.image_codec = image_codec
        self.jpeg_quality = int(jpeg_quality)
        self.png_compression = int(png_compression)
        self.overwrite = overwrite
        self.renumber = renumber
        self._state = np.empty((max(16, int(capacity)), _STATE_WIDTH))
        self._n = 0
        self._gt = np.empty((1024, 13))
        self._n_gt = 0
        self._gt_kind: list[str] = []
        self._cams: dict[str, _CameraBuffer] = {}
        self._stage_t: list[float] = []
        self._stage_name: list[str] = []
        self._cmd = np.empty((256, _COMMAND_WIDTH))
        self._n_cmd = 0
        self._open = True

    # -- recording (cheap) -----------------------------------------------------------------
    def add_state(self, t: float, tcp_pose, tcp_twist, wrench, q, dq, gripper: float) -> None:
        """Append one control tick (units and frames: module docstring, ``/state``).

        About 2 µs: one row copied into a preallocated buffer that doubles when full. Shapes are
        checked here; finiteness, time order and unit quaternions at :meth:`finish`.
        """
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        i = self._n
        if i == len(self._state):
            self._state = np.concatenate([self._state, np.empty_like(self._state)])
        try:
            if (len(tcp_pose) != 7 or len(tcp_twist) != 6 or len(wrench) != 6 or len(q) != 7
                    or len(dq) != 7):
                raise ValueError
            self._state[i] = np.concatenate(((t,), tcp_pose, tcp_twist, wrench, q, dq,
                                             (gripper,)))
        except (ValueError, TypeError):
            self._raise_state_shape(t, tcp_pose, tcp_twist, wrench, q, dq, gripper)
        self._n = i + 1

    def _raise_state_shape(self, *values) -> None:
        for name, v in zip(_STATE_FIELDS, values, strict=True):
            shape = np.shape(v)
            if shape != _STATE_SHAPES[name]:
                raise ValueError(f"{self.path}: add_state: {name} has shape {shape}, expected "
                                 f"{_STATE_SHAPES[name]}")
        raise ValueError(f"{self.path}: add_state: values are not numeric")

    def add_gt_frame(self, t: float, origin=None, R=None, kind: str = GT_NONE) -> None:
        """Append a ground-truth interaction frame: ``origin`` (m, world), ``R`` (world, columns
        = frame axes). ``kind=GT_NONE`` ("none") records "no frame known": whatever origin / R
        is passed with it (None, or a placeholder such as the identity) is discarded and stored
        as NaN, so it can never be mistaken for a frame. Any other kind needs both."""
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"{self.path}: add_gt_frame: kind must be a non-empty str")
        if kind == GT_NONE:
            row = np.full(13, np.nan)
            row[0] = t
        else:
            if np.shape(origin) != (3,) or np.shape(R) != (3, 3):
                raise ValueError(f"{self.path}: add_gt_frame({kind!r}): origin must be (3,) and "
                                 f"R (3, 3), got {np.shape(origin)} and {np.shape(R)}")
            row = np.concatenate(((t,), origin, np.ravel(R)))
        i = self._n_gt
        if i == len(self._gt):
            self._gt = np.concatenate([self._gt, np.empty_like(self._gt)])
        self._gt[i] = row
        self._gt_kind.append(kind)
        self._n_gt = i + 1

    def add_stage(self, t: float, name: str) -> None:
        """Record that stage ``name`` was reached at time ``t`` (s, >= 0). Calls may come out of
        time order (a stage reached earlier but detected later); events are stored sorted by t
        (stable)."""
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.path}: add_stage: name must be a non-empty str")
        self._stage_t.append(float(t))
        self._stage_name.append(name)

    def add_command(self, t: float, cmd: Any, pose: Any = None, target_hold: bool = True) -> None:
        """Record that the controller starts executing ``cmd`` (a ``MotionForceCommand``-like
        object: pose, twist, accel, wrench, force_frame, force_axes, stiffness, damping_ratio,
        max_contact_wrench, max_force_axis_speed) at tick time ``t`` (s). ``pose`` (7,) is the
        controller's pose target at ``t`` when it differs from ``cmd.pose`` (a target already
        advanced along the twist); ``target_hold``: whether the target advances along
        ``cmd.twist`` until the next row (the env's first-order hold). Call it once per change;
        shapes are checked here, values and time order at :meth:`finish`."""
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        try:
            row = _command_row(t, cmd, pose, target_hold)
        except ValueError as exc:
            raise ValueError(f"{self.path}: {exc}") from None
        i = self._n_cmd
        if i == len(self._cmd):
            self._cmd = np.concatenate([self._cmd, np.empty_like(self._cmd)])
        self._cmd[i] = row
        self._n_cmd = i + 1

    def add_image(self, camera: str, t: float, rgb: np.ndarray, depth: np.ndarray | None,
                  K: np.ndarray, pose: np.ndarray, renderer: str) -> None:
        """Encode and append one frame of ``camera``: ``rgb`` uint8 HxWx3, ``depth`` float32 HxW
        in m (or None; a camera either always or never has depth), intrinsics ``K`` (3x3 px),
        camera ``pose`` ``[x, y, z, qw, qx, qy, qz]`` in world (OpenCV axes), ``renderer`` the
        render path's name. Frame size is fixed per camera; times strictly increase."""
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        where = f"{self.path}: add_image({camera!r})"
        if not isinstance(camera, str) or not _METHOD_RE.match(camera):
            raise ValueError(f"{where}: camera names use letters, digits, '_', '.', '-'")
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"{where}: rgb must be uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
        cam = self._cams.get(camera)
        if cam is None:
            cam = self._cams[camera] = _CameraBuffer(rgb.shape[0], rgb.shape[1], depth is not None)
        if rgb.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"{where}: rgb {rgb.shape[:2]} differs from the camera's "
                             f"{(cam.height, cam.width)}")
        if (depth is not None) != cam.has_depth:
            raise ValueError(f"{where}: depth given on some frames only")
        if depth is not None and np.shape(depth) != (cam.height, cam.width):
            raise ValueError(f"{where}: depth shape {np.shape(depth)} != {(cam.height, cam.width)}")
        K = np.asarray(K, dtype=np.float64)
        pose = np.asarray(pose, dtype=np.float64)
        if K.shape != (3, 3) or pose.shape != (7,):
            raise ValueError(f"{where}: K must be (3, 3) and pose (7,), got {K.shape}, {pose.shape}")
        if not isinstance(renderer, str) or not renderer:
            raise ValueError(f"{where}: renderer must be a non-empty str")
        t = float(t)
        if cam.t and not t > cam.t[-1]:
            raise ValueError(f"{where}: t = {t} s does not follow the previous {cam.t[-1]} s")
        cam.rgb.append(_encode_rgb(rgb, self.image_codec, self.jpeg_quality,
                                   self.png_compression))
        if depth is not None:
            cam.depth.append(_encode_depth(depth, self.png_compression))
        cam.t.append(t)
        cam.K.append(K)
        cam.pose.append(pose)
        cam.renderer.append(renderer)

    def add_frame(self, frame: Any) -> None:
        """:meth:`add_image` from a :class:`~fp_adapter.data.camera.CameraImage` (or an object with
        its fields: camera, t, rgb, depth, K, pose, renderer)."""
        self.add_image(frame.camera, frame.t, frame.rgb, frame.depth, K=frame.K, pose=frame.pose,
                       renderer=frame.renderer)

    def update_meta(self, extra: Mapping[str, Any]) -> None:
        """Merge ``extra`` into the top level of the metadata (validated like the constructor's
        ``meta``), e.g. the task parameters once the environment has sampled them at reset."""
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        merged = {**self.meta, **_plain(dict(extra), "meta")}
        try:
            _check_meta(merged)
        except _FieldError as e:
            raise ValueError(f"{self.path}: {e.field}: {e.reason}") from None
        self.meta = merged

    @property
    def n_states(self) -> int:
        """State rows recorded so far."""
        return self._n

    # -- ending ----------------------------------------------------------------------------
    def finish(self, success: bool, stages: Mapping[str, float] | None = None) -> Path:
        """Validate everything, write the file atomically and return its path.

        ``stages`` maps stage names to numbers (e.g. 1.0 reached, 0.0 not; bools are stored as
        1.0 / 0.0). On any error (invalid data: :class:`~fp_adapter.data.schema.DemoFormatError`;
        ``path`` taken by another writer without ``renumber``: ``FileExistsError``; I/O) nothing is
        written and the writer is closed. With ``renumber`` the returned path (and :attr:`path`) may
        differ from the one given.
        """
        if not self._open:
            raise RuntimeError(f"{self.path}: writer already finished or aborted")
        self._open = False
        try:
            stages_plain = _plain(dict(stages or {}), "stages")
            for k, v in stages_plain.items():
                if not isinstance(v, (bool, int, float)):
                    raise ValueError(f"{self.path}: stages[{k!r}] must be a number, got {v!r}")
                stages_plain[k] = float(v)
            data = {**self._arrays(), "schema": SCHEMA_VERSION}
            try:
                _validate_episode_arrays(data)
            except _FieldError as e:
                raise DemoFormatError(self.path, e.field, e.reason) from None
            if self.path.exists() and not (self.overwrite or self.renumber):
                raise FileExistsError(f"{self.path}: appeared while recording; not overwritten")
            tmp = temp_path(self.path)
            try:
                with h5py.File(tmp, "w") as f:
                    _write_root(f, self.meta, bool(success), stages_plain)
                    _write_episode_arrays(f, data, self)
                if self.overwrite:
                    commit_replace(tmp, self.path)
                else:
                    self.path = self._link_new(tmp)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
        finally:
            self._release()
        return self.path

    def _link_new(self, tmp: Path) -> Path:
        """Link ``tmp`` to :attr:`path`, or with ``renumber`` to the first later
        ``episode_<index>.h5`` that neither exists nor is claimed; the final path."""
        final = self.path
        while True:
            try:
                commit_new(tmp, final)
                return final
            except FileExistsError:
                if not self.renumber:
                    raise FileExistsError(f"{final}: written by another writer while this one "
                                          "was recording; not overwritten") from None
            index = episode_index(final) + 1
            final = final.with_name(episode_filename(index))
            while final.exists() or claim_path(final).exists():
                index += 1
                final = final.with_name(episode_filename(index))

    def abort(self) -> None:
        """Discard the recording; nothing is written (idempotent)."""
        self._open = False
        self._release()

    def _release(self) -> None:
        self._state = np.empty((0, _STATE_WIDTH))
        self._gt = np.empty((0, 13))
        self._cmd = np.empty((0, _COMMAND_WIDTH))
        self._cams = {}

    def _arrays(self) -> dict[str, Any]:
        """The recording as the same nested dict of arrays the loader builds."""
        s = self._state[: self._n]
        state = {k: np.ascontiguousarray(s[:, a:b]).reshape((self._n, *_STATE_SHAPES[k]))
                 for k, (a, b) in _STATE_FIELDS.items()}
        cams = {}
        for name, c in self._cams.items():
            d: dict[str, Any] = {
                "t": np.array(c.t, dtype=np.float64),
                "K": np.array(c.K, dtype=np.float64).reshape(-1, 3, 3),
                "pose": np.array(c.pose, dtype=np.float64).reshape(-1, 7),
                "renderer": _to_bytes_array(c.renderer, f"cameras/{name}/renderer"),
                "height": c.height, "width": c.width, "has_depth": c.has_depth,
            }
            for kind in ("rgb", "depth") if c.has_depth else ("rgb",):
                blobs = getattr(c, kind)
                d[f"{kind}_offsets"] = np.cumsum([0, *map(len, blobs)], dtype=np.int64)
                d[f"{kind}_data"] = np.frombuffer(b"".join(blobs), dtype=np.uint8)
                d[f"{kind}_crc32"] = np.array([zlib.crc32(b) for b in blobs], dtype=np.uint32)
            cams[name] = d
        gt = None
        if self._n_gt:
            g = self._gt[: self._n_gt]
            gt = {"t": g[:, 0].copy(), "origin": g[:, 1:4].copy(),
                  "R": g[:, 4:13].reshape(-1, 3, 3).copy(),
                  "kind": _to_bytes_array(self._gt_kind, "gt_frames/kind")}
        order = sorted(range(len(self._stage_t)), key=self._stage_t.__getitem__)
        events = {"t": np.array([self._stage_t[i] for i in order], dtype=np.float64),
                  "name": _to_bytes_array([self._stage_name[i] for i in order],
                                          "stage_events/name")}
        return {"state": state, "cameras": cams, "gt_frames": gt, "stage_events": events,
                "commands": _command_arrays(self._cmd[: self._n_cmd]) if self._n_cmd else None}

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        if self._open:
            self.abort()
            raise RuntimeError(f"{self.path}: writer block ended without finish(); discarded")


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------
def _write_root(f: h5py.File, meta: Mapping[str, Any], success: bool,
                stages: Mapping[str, float]) -> None:
    a = f.attrs
    a["format"] = FORMAT_NAME
    a["schema_version"] = np.int64(SCHEMA_VERSION)
    a["task"] = meta["task"]
    a["backend"] = meta["backend"]
    a["seed"] = np.int64(meta["seed"])
    a["success"] = bool(success)
    a["meta_json"] = json.dumps(meta, allow_nan=False, sort_keys=True)
    a["stages_json"] = json.dumps(dict(stages), allow_nan=False, sort_keys=True)
    a["created_unix"] = time.time()
    a["fp_adapter_version"] = __version__


def _write_episode_arrays(f: h5py.File, d: Mapping[str, Any], w: EpisodeWriter) -> None:
    g = f.create_group("state")
    for k in _STATE_FIELDS:
        _dataset(g, k, d["state"][k], _STATE_ATTRS[k])
    cams = f.create_group("cameras")
    for name, c in d["cameras"].items():
        cg = cams.create_group(name)
        cg.attrs["height"] = np.int64(c["height"])
        cg.attrs["width"] = np.int64(c["width"])
        cg.attrs["codec"] = w.image_codec
        cg.attrs["jpeg_quality"] = np.int64(w.jpeg_quality if w.image_codec == "jpeg" else -1)
        cg.attrs["channel_order"] = "RGB"
        cg.attrs["has_depth"] = bool(c["has_depth"])
        for k in ("t", "K", "pose"):
            _dataset(cg, k, c[k], _CAMERA_ATTRS[k])
        _dataset(cg, "renderer", c["renderer"])
        _dataset(cg, "rgb_data", c["rgb_data"], compress=False)
        _dataset(cg, "rgb_offsets", c["rgb_offsets"])
        _dataset(cg, "rgb_crc32", c["rgb_crc32"], _CRC_ATTRS)
        if c["has_depth"]:
            _dataset(cg, "depth_data", c["depth_data"], {"unit_m": DEPTH_UNIT_M, "invalid": 0,
                                                         "encoding": "png16"}, compress=False)
            _dataset(cg, "depth_offsets", c["depth_offsets"])
            _dataset(cg, "depth_crc32", c["depth_crc32"], _CRC_ATTRS)
    if d["gt_frames"] is not None:
        gg = f.create_group("gt_frames")
        for k, v in d["gt_frames"].items():
            _dataset(gg, k, v, _GT_ATTRS[k])
    eg = f.create_group("stage_events")
    _dataset(eg, "t", d["stage_events"]["t"], {"unit": "s", "time_base": "episode start"})
    _dataset(eg, "name", d["stage_events"]["name"])
    _write_commands(f, d["commands"])
