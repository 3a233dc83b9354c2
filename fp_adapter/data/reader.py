"""Reading episodes: :func:`load_episode` opens, validates and loads one file into an
:class:`Episode` (state, metadata, labels and the command stream in memory; images decoded lazily
through :class:`ImageSequence`); :func:`list_episodes` lists a directory's episode files. The
format is :mod:`fp_adapter.data.schema`'s."""

from __future__ import annotations

import json
import os
import re
import zlib
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from fp_adapter.atomic_io import TEMP_RE
from fp_adapter.data.camera import CameraImage
from fp_adapter.data.command_stream import (
    CommandStream,
    _command_stream,
    _load_commands,
    no_command_reason,
)
from fp_adapter.data.labels import Labels, _load_label_group
from fp_adapter.data.schema import (
    _CAMERA_ATTRS,
    _CRC_ATTRS,
    _GT_ATTRS,
    _STATE_ATTRS,
    _STATE_FIELDS,
    COMMAND_SCHEMA,
    DEPTH_UNIT_M,
    EPISODE_SUFFIX,
    FORMAT_NAME,
    GT_NONE,
    READABLE_SCHEMAS,
    SCHEMA_VERSION,
    DemoFormatError,
    _attr,
    _check_meta,
    _decode_strings,
    _FieldError,
    _group,
    _need,
    _open,
    _read,
    mm_to_depth,
)
from fp_adapter.data.validation import _validate_episode_arrays

__all__ = [
    "Episode",
    "StateStream",
    "GroundTruthFrames",
    "ImageSequence",
    "load_episode",
    "list_episodes",
    "list_temp_files",
]


@dataclass
class StateStream:
    """The 1 kHz state (units and frames as in the module docstring's ``/state``)."""

    t: np.ndarray
    tcp_pose: np.ndarray
    tcp_twist: np.ndarray
    wrench: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    gripper: np.ndarray


@dataclass
class GroundTruthFrames:
    """Ground-truth interaction frames: ``t`` (s), ``origin`` (m, world), ``R`` (world, columns
    = axes), ``kind`` (str array); rows with ``kind == "none"`` have NaN origin and R."""

    t: np.ndarray
    origin: np.ndarray
    R: np.ndarray
    kind: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of the rows where a frame is known."""
        return self.kind != GT_NONE


class ImageSequence:
    """The frames of one camera, decoded lazily from the file on indexing or iteration.

    ``t`` (s), ``K`` (M,3,3), ``pose`` (M,7), ``renderer`` (M,) are in memory; ``seq[i]`` reads
    and decodes frame ``i`` only. Iterating opens the file once.
    """

    def __init__(self, path: Path, name: str, c: Mapping[str, Any]) -> None:
        self.path = path
        self.camera = name
        self.t: np.ndarray = c["t"]
        self.K: np.ndarray = c["K"]
        self.pose: np.ndarray = c["pose"]
        self.renderer: np.ndarray = _decode_strings(c["renderer"])
        self.height = int(c["height"])
        self.width = int(c["width"])
        self.codec: str = c["codec"]
        self.has_depth = bool(c["has_depth"])
        kinds = ("rgb", "depth") if self.has_depth else ("rgb",)
        self._off = {k: c[f"{k}_offsets"] for k in kinds}
        self._crc = {k: c.get(f"{k}_crc32") for k in kinds}  # None: schema 1, no checksums

    @property
    def has_checksums(self) -> bool:
        """Whether every stream of this camera carries per-frame CRC-32s (schema >= 2)."""
        return all(v is not None for v in self._crc.values())

    def verify(self) -> list[DemoFormatError]:
        """Read, checksum and decode every frame (rgb and depth); the errors, one per bad
        frame (empty when all are good). Opens the file once."""
        errors = []
        if not len(self):
            return errors
        with _open(self.path) as f:
            for i in range(len(self)):
                try:
                    self._decode(f, i)
                except DemoFormatError as exc:
                    errors.append(exc)
        return errors

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, i: int) -> CameraImage:
        i = self._index(i)
        with _open(self.path) as f:
            return self._decode(f, i)

    def __iter__(self) -> Iterator[CameraImage]:
        if not len(self):
            return
        with _open(self.path) as f:
            for i in range(len(self)):
                yield self._decode(f, i)

    def _index(self, i: int) -> int:
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"{self.path}: camera {self.camera!r} has {n} frames, no index {i}")
        return j

    def _blob(self, f: h5py.File, kind: str, i: int) -> np.ndarray:
        off = self._off[kind]
        fld = f"cameras/{self.camera}/{kind}_data"
        try:
            blob = np.asarray(f[fld][off[i]:off[i + 1]])
        except (OSError, KeyError, ValueError) as exc:
            raise DemoFormatError(self.path, f"{fld}[{i}]", f"unreadable ({exc})") from None
        crc = self._crc[kind]
        if crc is not None:
            got = zlib.crc32(blob.tobytes())
            if got != int(crc[i]):
                raise DemoFormatError(self.path, f"{fld}[{i}]",
                                      f"CRC-32 {got:08x} differs from the recorded "
                                      f"{kind}_crc32[{i}] = {int(crc[i]):08x}: corrupt bytes")
        return blob

    def _decode(self, f: h5py.File, i: int) -> CameraImage:
        base = f"cameras/{self.camera}"
        bgr = cv2.imdecode(self._blob(f, "rgb", i), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape != (self.height, self.width, 3):
            raise DemoFormatError(self.path, f"{base}/rgb_data[{i}]",
                                  f"does not decode to a {self.height}x{self.width}x3 image")
        depth = None
        if self.has_depth:
            mm = cv2.imdecode(self._blob(f, "depth", i), cv2.IMREAD_UNCHANGED)
            if mm is None or mm.dtype != np.uint16 or mm.shape != (self.height, self.width):
                raise DemoFormatError(self.path, f"{base}/depth_data[{i}]",
                                      f"does not decode to a {self.height}x{self.width} uint16 PNG")
            depth = mm_to_depth(mm)
        return CameraImage(self.camera, float(self.t[i]), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                          depth, self.K[i], self.pose[i], str(self.renderer[i]))


@dataclass
class Episode:
    """A validated episode. ``meta`` is the writer's meta (task, backend, seed, parameters, ...);
    ``stage_events`` is ``[(t, name), ...]``; images decode lazily via :meth:`images`;
    ``commands`` is the controller's command stream (None in files of a schema before
    :data:`~fp_adapter.data.schema.COMMAND_SCHEMA`, which then carry a note in ``notes`` saying so)."""

    path: Path
    meta: dict[str, Any]
    schema_version: int
    success: bool
    stages: dict[str, float]
    state: StateStream
    cameras: dict[str, ImageSequence]
    gt_frames: GroundTruthFrames | None
    stage_events: list[tuple[float, str]]
    labels: dict[str, Labels]
    created_unix: float
    commands: CommandStream | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def backend(self) -> str:
        return self.meta["backend"]

    @property
    def seed(self) -> int:
        return self.meta["seed"]

    @property
    def imitation_from_s(self) -> float:
        """Episode time (s) from which the demonstration is an imitation target: 0 but in a
        recovery demonstration, whose operator errs on purpose before it (``meta``'s
        ``imitation_from_s``, checked on load)."""
        return float(self.meta.get("imitation_from_s", 0.0))

    @property
    def duration_s(self) -> float:
        """Span of the state stream (s)."""
        return float(self.state.t[-1] - self.state.t[0])

    def images(self, camera: str) -> ImageSequence:
        """Lazily decoded frames of ``camera`` (``seq.t`` holds their times)."""
        if camera not in self.cameras:
            raise KeyError(f"{self.path}: no camera {camera!r}; cameras: {sorted(self.cameras)}")
        return self.cameras[camera]


def _load_root(f: h5py.File) -> tuple[dict[str, Any], bool, dict[str, float], float, int]:
    fmt = _attr(f, "format", "/", (str,))
    _need(fmt == FORMAT_NAME, "/@format", f"is {fmt!r}, not {FORMAT_NAME!r}")
    ver = _attr(f, "schema_version", "/", (int,))
    _need(ver <= SCHEMA_VERSION, "/@schema_version",
          f"{ver} is newer than this fp_adapter's {SCHEMA_VERSION}; upgrade fp_adapter")
    _need(ver in READABLE_SCHEMAS, "/@schema_version",
          f"{ver} is older than the readable schemas {READABLE_SCHEMAS} and no migration exists")
    success = _attr(f, "success", "/", (bool,))
    try:
        meta = json.loads(_attr(f, "meta_json", "/", (str,)))
    except json.JSONDecodeError as exc:
        raise _FieldError("/@meta_json", f"invalid JSON ({exc})") from None
    _check_meta(meta, "/@meta_json")
    for key in ("task", "backend", "seed"):
        v = _attr(f, key, "/", (str, int))
        _need(v == meta[key], f"/@{key}", f"{v!r} disagrees with meta_json's {meta[key]!r}")
    try:
        stages = json.loads(_attr(f, "stages_json", "/", (str,)))
    except json.JSONDecodeError as exc:
        raise _FieldError("/@stages_json", f"invalid JSON ({exc})") from None
    _need(isinstance(stages, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                           for v in stages.values()),
          "/@stages_json", "must be an object of numbers")
    created = float(_attr(f, "created_unix", "/", (float, int)))
    return meta, success, {k: float(v) for k, v in stages.items()}, created, ver


def _load_camera(cg: h5py.Group, name: str, ver: int) -> dict[str, Any]:
    base = f"cameras/{name}"
    c: dict[str, Any] = {k: _read(cg, k, f"{base}/{k}", _CAMERA_ATTRS[k]) for k in _CAMERA_ATTRS}
    c["renderer"] = _read(cg, "renderer", f"{base}/renderer")
    c["height"] = _attr(cg, "height", base, (int,))
    c["width"] = _attr(cg, "width", base, (int,))
    c["has_depth"] = _attr(cg, "has_depth", base, (bool,))
    c["codec"] = _attr(cg, "codec", base, (str,))
    _need(c["codec"] in ("png", "jpeg"), f"{base}@codec", f"unknown codec {c['codec']!r}")
    order = _attr(cg, "channel_order", base, (str,))
    _need(order == "RGB", f"{base}@channel_order", f"is {order!r}, not 'RGB'")
    for kind in ("rgb", "depth") if c["has_depth"] else ("rgb",):
        c[f"{kind}_offsets"] = _read(cg, f"{kind}_offsets", f"{base}/{kind}_offsets")
        ds = cg.get(f"{kind}_data")
        _need(isinstance(ds, h5py.Dataset), f"{base}/{kind}_data", "missing dataset")
        _need(ds.dtype == np.uint8 and ds.ndim == 1, f"{base}/{kind}_data",
              f"must be 1-D uint8, got {ds.dtype} {ds.shape}")
        c[f"{kind}_data_len"] = int(ds.shape[0])  # bytes stay on disk until a frame is read
        c[f"{kind}_crc32"] = (_read(cg, f"{kind}_crc32", f"{base}/{kind}_crc32", _CRC_ATTRS)
                              if ver >= 2 else None)
    if c["has_depth"]:
        unit = _attr(cg["depth_data"], "unit_m", f"{base}/depth_data", (float,))
        _need(unit == DEPTH_UNIT_M, f"{base}/depth_data@unit_m", f"is {unit}, not {DEPTH_UNIT_M}")
    return c


def _load_arrays(f: h5py.File, ver: int) -> dict[str, Any]:
    sg = _group(f, "state", "state")
    state = {k: _read(sg, k, f"state/{k}", _STATE_ATTRS[k]) for k in _STATE_FIELDS}
    cg = _group(f, "cameras", "cameras")
    cams = {name: _load_camera(_group(cg, name, f"cameras/{name}"), name, ver) for name in cg}
    gt = None
    if "gt_frames" in f:
        gg = _group(f, "gt_frames", "gt_frames")
        gt = {k: _read(gg, k, f"gt_frames/{k}", _GT_ATTRS[k]) for k in _GT_ATTRS}
    eg = _group(f, "stage_events", "stage_events")
    events = {k: _read(eg, k, f"stage_events/{k}") for k in ("t", "name")}
    return {"state": state, "cameras": cams, "gt_frames": gt, "stage_events": events}


def load_episode(path: str | os.PathLike, skip_labels: Collection[str] = ()) -> Episode:
    """Open, validate and load an episode (state, metadata, labels; image bytes stay on disk).

    Raises :class:`~fp_adapter.data.schema.DemoFormatError` naming the file and the field for any schema
    violation: unreadable or truncated file (or a dataset whose checksum fails), wrong format or schema
    version, missing group / dataset / attribute, wrong dtype or shape, non-monotonic or negative
    time, non-finite values, non-unit quaternions, non-rotation matrices, inconsistent image
    offsets or labels. ``skip_labels``: label methods neither loaded nor validated (the ones a
    relabelling replaces, so broken old labels do not block their replacement).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such episode file")
    with _open(path) as f:
        try:
            meta, success, stages, created, ver = _load_root(f)
            d = {**_load_arrays(f, ver), "schema": ver, "commands": _load_commands(f, ver)}
            _validate_episode_arrays(d)
            labels = {}
            if "labels" in f:
                lg = _group(f, "labels", "labels")
                t = d["state"]["t"]
                labels = {m: _load_label_group(lg, m, (float(t[0]), float(t[-1]))) for m in lg
                          if m not in skip_labels}
        except _FieldError as e:
            raise DemoFormatError(path, e.field, e.reason) from None
    for c in d["cameras"].values():
        c.pop("rgb_data_len", None)
        c.pop("depth_data_len", None)
    s = d["state"]
    gt = d["gt_frames"]
    ev = d["stage_events"]
    return Episode(
        path=path, meta=meta, schema_version=ver, success=success, stages=stages,
        state=StateStream(**s),
        cameras={n: ImageSequence(path, n, c) for n, c in d["cameras"].items()},
        gt_frames=None if gt is None else GroundTruthFrames(
            gt["t"], gt["origin"], gt["R"], _decode_strings(gt["kind"])),
        stage_events=list(zip(ev["t"].tolist(), _decode_strings(ev["name"]).tolist(),
                              strict=True)),
        labels=labels, created_unix=created,
        commands=None if d["commands"] is None else _command_stream(d["commands"]),
        notes=[] if ver >= COMMAND_SCHEMA else [no_command_reason(ver)])


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def list_episodes(directory: str | os.PathLike, required: bool = False) -> list[Path]:
    """Episode files (``*.h5``, not hidden) of ``directory``, in natural name order; temp files
    of interrupted writes (``.<name>.<token>.tmp``) are never listed. ``FileNotFoundError`` when
    ``directory`` is none; with ``required``, ``ValueError`` when it holds no episode (for the
    commands that need demonstrations)."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such directory")
    eps = [p for p in d.iterdir()
           if p.suffix == EPISODE_SUFFIX and not p.name.startswith(".") and p.is_file()]
    if required and not eps:
        raise ValueError(f"{d}: no episode files (episode_*.h5; collect some with "
                         "`fp-adapter collect`)")
    return sorted(eps, key=_natural_key)


def list_temp_files(directory: str | os.PathLike) -> list[Path]:
    """Leftover temp files of interrupted writes in ``directory`` (safe to delete when no writer
    is running)."""
    return sorted(p for p in Path(directory).iterdir() if TEMP_RE.match(p.name))
