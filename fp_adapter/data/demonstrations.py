"""Demonstration episodes: one HDF5 file per episode, multi-rate, validated on load.

Why HDF5 (h5py): one self-describing file per episode holding streams of different rates and
lengths side by side, attributes for units and frames, partial reads of single datasets and
slices (an image is decoded without reading the others), and readers in every language that
LeRobot / robomimic exporters or a user's own tools may use. Nothing is ever pickled: every
dataset is numeric or fixed-length byte strings, attributes are str / int / float / bool, and
nested metadata is a JSON string.

Conventions (``shared/DESIGN.md``, :mod:`fp_adapter.spatial`): time in seconds (float64) from
episode start, each stream with its own timestamps (never assume a rate: measure it, see
:func:`inspect_dir`); quaternions ``[w, x, y, z]``; twist ``[v, w]``; wrench ``[f, m]`` applied by
the robot on the environment, moment about the TCP, world axes; lengths in m, angles in rad.

File layout (schema version :data:`SCHEMA_VERSION`; files of every version in
:data:`READABLE_SCHEMAS` load)::

    /                         root attributes
        format                "fp_adapter.episode"
        schema_version        int, one of READABLE_SCHEMAS (written: SCHEMA_VERSION; 1 has no
                              checksums, 1-2 no command stream)
        task, backend         str (copies of meta["task"], meta["backend"])
        seed                  int (copy of meta["seed"])
        success               bool
        meta_json             JSON object: the writer's meta (task, backend, seed, parameters, ...)
        stages_json           JSON object {stage name: float}, e.g. 1.0 reached / 0.0 not
        created_unix          float, wall clock at finish (s since 1970; NOT the episode time base)
        fp_adapter_version    str
    /state                    one row per control tick (1 kHz nominal), N >= 2 rows
        t          (N,)   f8  s, strictly increasing, >= 0
        tcp_pose   (N,7)  f8  [x, y, z, qw, qx, qy, qz], TCP in world, m; unit quaternion
        tcp_twist  (N,6)  f8  [v, w], m/s and rad/s, world axes, velocity of the TCP point
        wrench     (N,6)  f8  [f, m], N and N*m, robot on environment, about the TCP, world axes
        q, dq      (N,7)  f8  joint angles (rad) and velocities (rad/s)
        gripper    (N,)   f8  finger width in m (0 for a rigid tool)
        (every dataset carries attributes saying its units, frame, reference point, layout;
        the frame-defining ones are checked on load, so a flange-frame wrench cannot slip in)
    /cameras/<name>           one group per camera (15 Hz nominal), M >= 0 frames
        attrs: height, width (px), codec "png" | "jpeg", jpeg_quality (int, -1 for png),
               channel_order "RGB" (of the decoded array), has_depth (bool)
        t            (M,)    f8  s, strictly increasing, >= 0
        K            (M,3,3) f8  pinhole intrinsics in px, K[2] = [0, 0, 1]
        pose         (M,7)   f8  camera in world, OpenCV axes (x right, y down, z forward)
        renderer     (M,)    S   render path that produced the frame ("pybullet-tiny", ...)
        rgb_data     (B,)    u1  encoded images, concatenated
        rgb_offsets  (M+1,)  i8  frame i is rgb_data[rgb_offsets[i]:rgb_offsets[i+1]]
        rgb_crc32    (M,)    u4  (schema >= 2) CRC-32 (zlib) of each frame's encoded bytes,
                                 checked whenever a frame is decoded; depth_crc32 likewise
        depth_data, depth_offsets   (only when has_depth) 16-bit single-channel PNG of depth in
                     mm (attr unit_m = 0.001): quantised to 1 mm (error <= 0.5 mm), range
                     1 mm .. 65.535 m (saturated beyond), 0 = no depth, decoded as NaN
    /gt_frames                ground-truth interaction frames, only where the task knows them
        t       (G,)    f8  s, strictly increasing
        origin  (G,3)   f8  m, world
        R       (G,3,3) f8  world; columns are the frame's x, y, z axes (x: intended motion,
                            z: intended wrench direction, as in the paper)
        kind    (G,)    S   e.g. "surface_normal", "insertion_axis"; "none" = no frame known
                            (not in contact): origin and R are NaN on exactly those rows
    /stage_events             always present, E >= 0 events
        t       (E,)    f8  s, non-decreasing
        name    (E,)    S   stage reached at t ("push", "flip_partial", "flip", ...)
    /commands                 schema >= 3 (:data:`COMMAND_SCHEMA`): the controller's command
                              stream, the role of a teleoperator's leader-device command (it
                              leads the measured TCP while the environment pushes back). One row
                              per command the controller starts executing (new 50 Hz command, a
                              fault's hold, a re-sent target after a rejected command), K >= 1,
                              the first at the first state tick. attrs: source, sampling
        t            (K,)   f8  s, strictly increasing, inside the state span
        pose         (K,7)  f8  TCP pose target at t, world, [x, y, z, qw, qx, qy, qz], m
        twist        (K,6)  f8  feed-forward [v, w] of the target, m/s and rad/s, world axes
        accel        (K,6)  f8  feed-forward acceleration, m/s^2 and rad/s^2, world axes
        wrench       (K,6)  f8  reference [f, m], N and N*m, robot on environment, about the
                                TCP, in force_frame axes (used on force_axes only)
        force_frame  (K,4)  f8  rotation of the force-control frame in the world, [w, x, y, z]
        force_axes   (K,6)  u1  1 = force-controlled axis of force_frame, 0 = motion
        stiffness    (K,6)  f8  Cartesian impedance, N/m x3 and N*m/rad x3, TCP axes
        damping_ratio (K,6) f8  dimensionless, TCP axes
        max_contact_wrench (K,6) f8  N x3, N*m x3, force_frame axes
        max_force_axis_speed (K,2) f8  speed cap on force axes, m/s and rad/s
        target_hold  (K,)   u1  1: the pose target advances along twist until the next row
                                (the env's first-order hold between 50 Hz commands), 0: held
        The command in force at t is row i = max{i: t[i] <= t} (:meth:`CommandStream.at`, its
        pose target :meth:`CommandStream.pose_at`). Files of schema 1 (and 2) have no
        /commands; they load with ``Episode.commands = None`` and a note in ``Episode.notes``.
    /labels/<method>          optional, written by :func:`write_labels` (frame recovery, 50 Hz)
        attrs: method, schema_version, written_unix, frame ("tcp" | "world": parent of R,
               required with R / rot6d), plus the caller's provenance (str/int/float/bool)
        t            (L,)    f8  s, strictly increasing, inside the state time span
        R            (L,3,3) f8  interaction-frame rotation relative to ``frame``
        rot6d        (L,6)   f8  first two columns of R, [R[:,0], R[:,1]] (Zhou et al.)
        mask         (L,6)   u1  selection mask S in IF axes, 1 = force control, 0 = position
        wrench_ref   (L,6)   f8  reference wrench in IF axes (robot on environment, about the
                                 TCP); NaN allowed only where mask == 0 ("-" in the paper)
        mode         (L,)    S   one of TASK_MODES
        power_source (L,)    S   one of POWER_SOURCES
        <other>      (L,...) any numeric / bool / byte-string array with L rows

Checksums (schema >= 2): every dataset is written with HDF5's Fletcher-32 chunk checksum (HDF5
verifies it on every read, so a flipped byte anywhere is an "unreadable" error naming the
dataset), and every encoded image additionally carries its CRC-32 (``rgb_crc32`` /
``depth_crc32``), which :class:`ImageSequence` checks before decoding. Schema-1 files have
neither; ``fp-adapter inspect --verify`` says so instead of failing them.

Atomicity: :meth:`EpisodeWriter.finish` writes ``.<name>.<pid>-<host>-<token>.tmp`` in the
destination directory, fsyncs it, hard-links it to the final name (``os.link`` fails if that name
exists, so two writers can never overwrite each other; ``renumber=True`` then moves on to the next
free ``episode_<index>.h5``), removes the temp name and fsyncs the directory, so a crash leaves
either the complete episode or a hidden temp file that :func:`list_episodes` ignores (and
:func:`inspect_dir` reports under ``temp_files``; :mod:`fp_adapter.data.recording_safety` removes stale
ones). :func:`write_labels` rebuilds the file into such a temp file (copying every other group,
which also reclaims the space of replaced labels) and ``os.replace``-s it over the original.
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
import time
import zlib
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from fp_adapter import __version__
from fp_adapter.atomic_io import (
    TEMP_RE,
    atomic_write_with,
    commit_new,
    commit_replace,
    save_figure_atomic,
    temp_path,
)
from fp_adapter.data.camera import CameraImage

__all__ = [
    "SCHEMA_VERSION",
    "READABLE_SCHEMAS",
    "COMMAND_SCHEMA",
    "CommandStream",
    "require_commands",
    "require_command_streams",
    "episodes_without_commands",
    "no_command_reason",
    "FORMAT_NAME",
    "TASK_MODES",
    "POWER_SOURCES",
    "GT_NONE",
    "DEPTH_UNIT_M",
    "DemoFormatError",
    "EpisodeWriter",
    "Episode",
    "StateStream",
    "GroundTruthFrames",
    "ImageSequence",
    "Labels",
    "episode_filename",
    "episode_index",
    "claim_path",
    "load_episode",
    "list_episodes",
    "list_temp_files",
    "write_labels",
    "load_labels",
    "inspect_dir",
    "duplicate_seeds",
    "plot_episode",
    "depth_to_mm",
    "mm_to_depth",
]

SCHEMA_VERSION = 3
# 1: no checksums (no Fletcher-32 filters, no rgb_crc32 / depth_crc32); 1-2: no /commands stream
READABLE_SCHEMAS = (1, 2, 3)
COMMAND_SCHEMA = 3  # first schema with the /commands stream; earlier files load without it
FORMAT_NAME = "fp_adapter.episode"
EPISODE_SUFFIX = ".h5"
TASK_MODES = ("free", "surface", "insertion", "rotation")
POWER_SOURCES = ("none", "structural", "dissipative")
GT_NONE = "none"
DEPTH_UNIT_M = 0.001
QUAT_TOL = 1e-4  # | |q| - 1 | allowed for stored quaternions
ROT_TOL = 1e-4  # max |R^T R - I| and |det R - 1| allowed for stored rotations

_EPISODE_RE = re.compile(r"^episode_(\d+)\.h5$")
CLAIM_SUFFIX = ".claim"
_METHOD_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

# Column slices of the writer's state buffer, and each field's per-row shape.
_STATE_FIELDS: dict[str, tuple[int, int]] = {
    "t": (0, 1), "tcp_pose": (1, 8), "tcp_twist": (8, 14), "wrench": (14, 20),
    "q": (20, 27), "dq": (27, 34), "gripper": (34, 35),
}
_STATE_WIDTH = 35
_STATE_SHAPES: dict[str, tuple[int, ...]] = {
    "t": (), "tcp_pose": (7,), "tcp_twist": (6,), "wrench": (6,), "q": (7,), "dq": (7,),
    "gripper": (),
}
# Dataset attributes; all of them are written and checked on load (they define the schema).
_STATE_ATTRS: dict[str, dict[str, str]] = {
    "t": {"unit": "s", "time_base": "episode start"},
    "tcp_pose": {"unit": "m", "layout": "x,y,z,qw,qx,qy,qz", "frame": "world",
                 "quaternion": "wxyz"},
    "tcp_twist": {"unit": "m/s,rad/s", "layout": "vx,vy,vz,wx,wy,wz", "frame": "world",
                  "point": "tcp"},
    "wrench": {"unit": "N,N*m", "layout": "fx,fy,fz,mx,my,mz", "frame": "world", "point": "tcp",
               "sign": "robot_on_environment", "gravity": "compensated"},
    "q": {"unit": "rad"},
    "dq": {"unit": "rad/s"},
    "gripper": {"unit": "m", "meaning": "finger width; 0 for a rigid tool"},
}
_CAMERA_ATTRS: dict[str, dict[str, str]] = {
    "t": {"unit": "s", "time_base": "episode start"},
    "K": {"unit": "px"},
    "pose": {"unit": "m", "layout": "x,y,z,qw,qx,qy,qz", "frame": "world", "quaternion": "wxyz",
             "camera_axes": "opencv: x right, y down, z forward"},
}
_CRC_ATTRS: dict[str, str] = {"algorithm": "crc32 (zlib)", "of": "each frame's encoded bytes"}
_GT_ATTRS: dict[str, dict[str, str]] = {
    "t": {"unit": "s", "time_base": "episode start"},
    "origin": {"unit": "m", "frame": "world"},
    "R": {"frame": "world", "columns": "frame x, y, z axes (x motion, z wrench)"},
    "kind": {"none": "no frame known: origin and R are NaN"},
}
_LABEL_SHAPES: dict[str, tuple[tuple[int, ...], str]] = {
    "t": ((), "f8"), "R": ((3, 3), "f8"), "rot6d": ((6,), "f8"), "mask": ((6,), "u1"),
    "wrench_ref": ((6,), "f8"), "mode": ((), "S"), "power_source": ((), "S"),
}
_LABEL_DATASET_ATTRS: dict[str, dict[str, str]] = {
    "t": {"unit": "s", "time_base": "episode start"},
    "rot6d": {"layout": "R[:,0], R[:,1]"},
    "mask": {"meaning": "1 force control, 0 position control, IF axes"},
    "wrench_ref": {"unit": "N,N*m", "frame": "interaction", "point": "tcp",
                   "sign": "robot_on_environment"},
}


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------
class DemoFormatError(ValueError):
    """An episode file (or the data bound for one) breaks the schema.

    ``path`` is the file, ``field`` the HDF5 path of the offending group, dataset or attribute
    (``"<file>"`` when the file itself cannot be read), ``reason`` what is wrong with it.
    """

    def __init__(self, path: str | os.PathLike, field: str, reason: str) -> None:
        self.path = str(path)
        self.field = field
        self.reason = reason
        super().__init__(f"{self.path}: {field}: {reason}")

    def __reduce__(self):  # picklable across process pools despite the custom signature
        return (DemoFormatError, (self.path, self.field, self.reason))


class _FieldError(Exception):
    """Internal: a schema violation at ``field``; turned into :class:`DemoFormatError`."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(field, reason)
        self.field = field
        self.reason = reason


def _need(cond: bool, fld: str, reason: str) -> None:
    if not cond:
        raise _FieldError(fld, reason)


# ---------------------------------------------------------------------------------------------
# Array checks (shared by the writer before it writes and by the loader)
# ---------------------------------------------------------------------------------------------
_KIND_NAMES = {"f8": "float64", "u1": "uint8", "u4": "uint32", "i8": "int64",
               "S": "fixed-length bytes",
               "num": "a numeric or bool dtype"}


def _check_array(a: np.ndarray, fld: str, kind: str, tail: tuple[int, ...],
                 n: int | None = None) -> None:
    """dtype (``"f8"``, ``"u1"``, ``"i8"``, ``"S"`` any width, ``"num"`` any numeric/bool) and
    shape ``(n, *tail)``."""
    dt = a.dtype
    if kind == "S":
        ok = dt.kind == "S"
    elif kind == "num":
        ok = dt.kind in "biuf" and not dt.hasobject
    else:
        ok = dt == np.dtype(kind)
    _need(ok, fld, f"dtype {dt} but the schema needs {_KIND_NAMES.get(kind, kind)}")
    _need(a.ndim == 1 + len(tail) and tuple(a.shape[1:]) == tail, fld,
          f"shape {a.shape} but the schema needs {('n', *tail)}".replace("'n'", "n"))
    if n is not None:
        _need(a.shape[0] == n, fld, f"{a.shape[0]} rows but the stream's t has {n}")


def _check_finite(a: np.ndarray, fld: str, t: np.ndarray | None = None) -> None:
    """All values finite; the error names the first bad row (and its time when known)."""
    ok = np.isfinite(a).reshape(a.shape[0], -1).all(axis=1) if a.ndim > 1 else np.isfinite(a)
    if not ok.all():
        i = int(np.argmin(ok))
        at = f" (t = {t[i]:.6f} s)" if t is not None and i < len(t) else ""
        raise _FieldError(fld, f"non-finite value at row {i}{at}")


def _check_time(t: np.ndarray, fld: str, strict: bool = True) -> None:
    """Finite, >= 0 (seconds from episode start), strictly (or weakly) increasing."""
    _check_finite(t, fld)
    if len(t) == 0:
        return
    _need(t[0] >= 0.0, fld, f"starts at {t[0]} s; times are seconds from episode start (>= 0)")
    d = np.diff(t)
    bad = d <= 0.0 if strict else d < 0.0
    if bad.any():
        i = int(np.argmax(bad))
        word = "strictly increasing" if strict else "non-decreasing"
        raise _FieldError(fld, f"not {word}: t[{i + 1}] = {float(t[i + 1])!r} after "
                               f"t[{i}] = {float(t[i])!r}")


def _check_quats(pose: np.ndarray, fld: str) -> None:
    """Rows ``[x, y, z, qw, qx, qy, qz]`` carry unit quaternions (within :data:`QUAT_TOL`)."""
    if len(pose) == 0:
        return
    err = np.abs(np.linalg.norm(pose[:, 3:7], axis=1) - 1.0)
    if (err > QUAT_TOL).any():
        i = int(np.argmax(err > QUAT_TOL))
        raise _FieldError(fld, f"quaternion of row {i} has norm {1.0 + err[i]:.6g}, not 1")


def _check_rotations(R: np.ndarray, fld: str, rows: np.ndarray | None = None) -> None:
    """``R[rows]`` are proper rotations: orthonormal and det +1 (within :data:`ROT_TOL`)."""
    Rs = R if rows is None else R[rows]
    if len(Rs) == 0:
        return
    ortho = np.abs(np.einsum("nji,njk->nik", Rs, Rs) - np.eye(3)).max(axis=(1, 2))
    det = np.abs(np.linalg.det(Rs) - 1.0)
    bad = (ortho > ROT_TOL) | (det > ROT_TOL)
    if bad.any():
        idx = np.arange(len(R)) if rows is None else np.flatnonzero(rows)
        i = int(idx[int(np.argmax(bad))])
        raise _FieldError(fld, f"row {i} is not a rotation (|R^T R - I| = "
                               f"{ortho[bad][0]:.3g}, det - 1 = {det[bad][0]:.3g})")


def _check_attrs(attrs: Mapping[str, Any], expected: Mapping[str, str], fld: str) -> None:
    """Every expected attribute is present with exactly the expected string value."""
    for key, want in expected.items():
        got = attrs.get(key)
        _need(got is not None, f"{fld}@{key}", f"missing attribute (expected {want!r})")
        _need(got == want, f"{fld}@{key}", f"is {got!r}; the schema requires {want!r}")


def _to_bytes_array(values: Sequence[str] | np.ndarray, fld: str) -> np.ndarray:
    """UTF-8 fixed-width byte strings (``S`` dtype) from str values (or pass ``S`` through)."""
    arr = np.asarray(values)
    if arr.dtype.kind == "S":
        return arr
    if arr.size and arr.dtype.kind != "U":
        raise _FieldError(fld, f"expected strings, got dtype {arr.dtype}")
    enc = [str(s).encode("utf-8") for s in arr.tolist()]
    return np.array(enc, dtype=f"S{max([1, *map(len, enc)])}")


def _decode_strings(arr: np.ndarray) -> np.ndarray:
    """``S`` array -> numpy ``U`` array (UTF-8)."""
    return np.array([b.decode("utf-8") for b in arr.tolist()], dtype=str).reshape(arr.shape)


# ---------------------------------------------------------------------------------------------
# JSON metadata
# ---------------------------------------------------------------------------------------------
def _plain(obj: Any, where: str) -> Any:
    """Deep copy of ``obj`` as plain JSON types (numpy scalars/arrays converted); raises
    ``ValueError`` naming ``where`` for non-finite floats, non-str keys or unsupported types."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{where}: non-finite float {obj!r} cannot be stored")
        return obj
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: key {k!r} is not a str")
            out[k] = _plain(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise ValueError(f"{where}: {type(obj).__name__} is not storable (use numbers, str, lists, "
                     "dicts)")


def _check_meta(meta: Any, fld: str = "meta") -> None:
    """``meta`` has task (str), backend (str), seed (int) and parameters (dict)."""
    _need(isinstance(meta, dict), fld, "must be a JSON object")
    for key, typ in (("task", str), ("backend", str), ("seed", int), ("parameters", dict)):
        _need(key in meta, f"{fld}.{key}", "missing")
        ok = isinstance(meta[key], typ) and not (typ is int and isinstance(meta[key], bool))
        _need(ok, f"{fld}.{key}", f"must be {typ.__name__}, got {type(meta[key]).__name__}")


def _check_scalar_attrs(attrs: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Label provenance attributes: str / int / float (finite) / bool only."""
    out: dict[str, Any] = {}
    for k, v in attrs.items():
        v = v.item() if isinstance(v, np.generic) else v
        ok = isinstance(v, (str, bool, int)) or (isinstance(v, float) and math.isfinite(v))
        if not isinstance(k, str) or not ok:
            raise ValueError(f"{where}[{k!r}]: attributes must be str, int, finite float or "
                             f"bool (JSON-encode anything nested), got {type(v).__name__}")
        out[k] = v
    return out


def claim_path(final: str | os.PathLike) -> Path:
    """The claim file of episode name ``final``: ``.<name>.claim`` (hidden; see
    :func:`fp_adapter.data.recording_safety.claim_episode`). A writer renumbering its episode skips
    names that are claimed."""
    final = Path(final)
    return final.with_name(f".{final.name}{CLAIM_SUFFIX}")


def episode_filename(index: int) -> str:
    """Canonical episode file name, ``episode_000042.h5`` (sorts in collection order)."""
    return f"episode_{int(index):06d}{EPISODE_SUFFIX}"


def episode_index(path: str | os.PathLike) -> int | None:
    """The index of a canonical episode name (``episode_000042.h5`` -> 42), else None."""
    m = _EPISODE_RE.match(Path(path).name)
    return None if m is None else int(m[1])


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


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Depth (m, float) -> uint16 mm: rounded (error <= 0.5 mm), valid depths clipped to
    1..65535 mm; non-finite or <= 0 -> 0 (no depth)."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0.0)
    mm = np.clip(np.rint(np.where(valid, d, 0.0) / DEPTH_UNIT_M), 1, 65535)
    return np.where(valid, mm, 0).astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    """uint16 mm -> float32 metres, 0 -> NaN (no depth)."""
    d = mm.astype(np.float32) * np.float32(DEPTH_UNIT_M)
    d[mm == 0] = np.nan
    return d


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
        1.0 / 0.0). On any error (invalid data: :class:`DemoFormatError`; ``path`` taken by
        another writer without ``renumber``: ``FileExistsError``; I/O) nothing is written and the
        writer is closed. With ``renumber`` the returned path (and :attr:`path`) may differ from
        the one given.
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
# Validation of the nested arrays (writer and loader)
# ---------------------------------------------------------------------------------------------
def _validate_state(s: Mapping[str, np.ndarray]) -> None:
    t = s["t"]
    _check_array(t, "state/t", "f8", ())
    _need(len(t) >= 2, "state/t", f"{len(t)} samples; an episode needs at least 2")
    _check_time(t, "state/t")
    for k in _STATE_FIELDS:
        if k != "t":
            _check_array(s[k], f"state/{k}", "f8", _STATE_SHAPES[k], len(t))
            _check_finite(s[k], f"state/{k}", t)
    _check_quats(s["tcp_pose"], "state/tcp_pose")


def _validate_camera(name: str, c: Mapping[str, Any]) -> None:
    base = f"cameras/{name}"
    t = c["t"]
    _check_array(t, f"{base}/t", "f8", ())
    _check_time(t, f"{base}/t")
    m = len(t)
    _check_array(c["K"], f"{base}/K", "f8", (3, 3), m)
    _check_finite(c["K"], f"{base}/K", t)
    K = c["K"]
    if m:
        ok = (np.abs(K[:, 2, :] - [0.0, 0.0, 1.0]).max(axis=1) < 1e-9) & (K[:, 0, 0] > 0) & (
            K[:, 1, 1] > 0)
        _need(bool(ok.all()), f"{base}/K", f"row {int(np.argmin(ok))} is not a pinhole matrix "
                                           "(need fx, fy > 0 and last row [0, 0, 1])")
    _check_array(c["pose"], f"{base}/pose", "f8", (7,), m)
    _check_finite(c["pose"], f"{base}/pose", t)
    _check_quats(c["pose"], f"{base}/pose")
    _check_array(c["renderer"], f"{base}/renderer", "S", (), m)
    for key in ("height", "width"):
        v = c[key]
        _need(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0,
              f"{base}@{key}", f"must be a positive int, got {v!r}")
    for kind in ("rgb", "depth") if c["has_depth"] else ("rgb",):
        off = c[f"{kind}_offsets"]
        size = c.get(f"{kind}_data_len")  # the loader leaves the bytes on disk
        size = len(c[f"{kind}_data"]) if size is None else size
        _check_array(off, f"{base}/{kind}_offsets", "i8", (), m + 1)
        _need(off[0] == 0 and bool((np.diff(off) > 0).all()) and off[-1] == size,
              f"{base}/{kind}_offsets", f"must rise strictly from 0 to len({kind}_data) = {size}")
        if c.get(f"{kind}_crc32") is not None:  # absent only in schema-1 files
            _check_array(c[f"{kind}_crc32"], f"{base}/{kind}_crc32", "u4", (), m)


def _validate_gt(g: Mapping[str, np.ndarray]) -> None:
    t = g["t"]
    _check_array(t, "gt_frames/t", "f8", ())
    _check_time(t, "gt_frames/t")
    n = len(t)
    _check_array(g["origin"], "gt_frames/origin", "f8", (3,), n)
    _check_array(g["R"], "gt_frames/R", "f8", (3, 3), n)
    _check_array(g["kind"], "gt_frames/kind", "S", (), n)
    known = g["kind"] != GT_NONE.encode()
    for key in ("origin", "R"):
        a = g[key].reshape(n, -1)
        fin = np.isfinite(a)
        ok = np.where(known, fin.all(axis=1), np.isnan(a).all(axis=1))
        if not ok.all():
            i = int(np.argmin(ok))
            what = "non-finite" if known[i] else "not NaN although kind is 'none'"
            raise _FieldError(f"gt_frames/{key}", f"row {i} (t = {t[i]:.6f} s) is {what}")
    _check_rotations(g["R"], "gt_frames/R", known)


def _validate_events(e: Mapping[str, np.ndarray]) -> None:
    _check_array(e["t"], "stage_events/t", "f8", ())
    _check_time(e["t"], "stage_events/t", strict=False)
    _check_array(e["name"], "stage_events/name", "S", (), len(e["t"]))


def _validate_episode_arrays(d: Mapping[str, Any]) -> None:
    """All stream checks of one episode (shapes, dtypes, time order, finiteness, rotations)."""
    _validate_state(d["state"])
    for name, c in d["cameras"].items():
        _validate_camera(name, c)
    if d["gt_frames"] is not None:
        _validate_gt(d["gt_frames"])
    _validate_events(d["stage_events"])
    if d["schema"] >= COMMAND_SCHEMA:
        _validate_commands(d["commands"], d["state"]["t"])


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------
def _dataset(g: h5py.Group, name: str, data: np.ndarray, attrs: Mapping[str, Any] | None = None,
             compress: bool = True) -> None:
    """A chunked dataset with HDF5's Fletcher-32 checksum per chunk (verified by HDF5 on every
    read), gzip-compressed unless ``compress`` is False (encoded images)."""
    kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if compress else {}
    ds = g.create_dataset(name, data=data, chunks=True, fletcher32=True, **kw)
    for k, v in (attrs or {}).items():
        ds.attrs[k] = v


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


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------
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


@dataclass
class Labels:
    """One ``/labels/<method>`` group: arrays with ``L`` rows keyed by name, and attributes."""

    method: str
    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]

    @property
    def t(self) -> np.ndarray:
        """Label times (s from episode start)."""
        return self.arrays["t"]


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
    :data:`COMMAND_SCHEMA`, which then carry a note in ``notes`` saying so)."""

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
    def duration_s(self) -> float:
        """Span of the state stream (s)."""
        return float(self.state.t[-1] - self.state.t[0])

    def images(self, camera: str) -> ImageSequence:
        """Lazily decoded frames of ``camera`` (``seq.t`` holds their times)."""
        if camera not in self.cameras:
            raise KeyError(f"{self.path}: no camera {camera!r}; cameras: {sorted(self.cameras)}")
        return self.cameras[camera]


def _open(path: Path) -> h5py.File:
    """Open read-only; an unreadable / truncated file becomes a :class:`DemoFormatError`."""
    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise DemoFormatError(path, "<file>", f"not a readable HDF5 file ({exc})") from None


def _group(parent: h5py.Group, name: str, fld: str) -> h5py.Group:
    obj = parent.get(name)
    _need(obj is not None, fld, "missing group")
    _need(isinstance(obj, h5py.Group), fld, "is not a group")
    return obj


def _read(g: h5py.Group, name: str, fld: str, attrs: Mapping[str, str] | None = None) -> np.ndarray:
    """Read dataset ``name`` of ``g`` (checking it exists, has no object dtype and its schema
    attributes); I/O errors become field errors."""
    try:
        obj = g.get(name)
        _need(obj is not None, fld, "missing dataset")
        _need(isinstance(obj, h5py.Dataset), fld, "is not a dataset")
        _need(not obj.dtype.hasobject and obj.dtype.kind in "biufS", fld,
              f"dtype {obj.dtype} is not allowed (numeric or fixed-length bytes only)")
        if attrs:
            _check_attrs(obj.attrs, attrs, fld)
        return obj[()]
    except _FieldError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise _FieldError(fld, f"unreadable ({exc})") from None


def _attr(obj: h5py.HLObject, key: str, fld: str, types: tuple[type, ...]) -> Any:
    try:
        v = obj.attrs.get(key)
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise _FieldError(f"{fld}@{key}", f"unreadable ({exc})") from None
    _need(v is not None, f"{fld}@{key}", "missing attribute")
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    bad_bool = isinstance(v, bool) and bool not in types
    _need(isinstance(v, types) and not bad_bool, f"{fld}@{key}",
          f"must be {'/'.join(t.__name__ for t in types)}, got {type(v).__name__}")
    return v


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

    Raises :class:`DemoFormatError` naming the file and the field for any schema violation:
    unreadable or truncated file (or a dataset whose checksum fails), wrong format or schema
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


# ---------------------------------------------------------------------------------------------
# Command stream (schema >= 3): what the controller was told to do, next to what it measured
# ---------------------------------------------------------------------------------------------
# Column slices of the writer's command buffer, each field's per-row shape and stored dtype.
_COMMAND_FIELDS: dict[str, tuple[int, int]] = {
    "t": (0, 1), "pose": (1, 8), "twist": (8, 14), "accel": (14, 20), "wrench": (20, 26),
    "force_frame": (26, 30), "force_axes": (30, 36), "stiffness": (36, 42),
    "damping_ratio": (42, 48), "max_contact_wrench": (48, 54), "max_force_axis_speed": (54, 56),
    "target_hold": (56, 57),
}
_COMMAND_WIDTH = 57
_COMMAND_SHAPES: dict[str, tuple[int, ...]] = {
    k: (() if b - a == 1 else (b - a,)) for k, (a, b) in _COMMAND_FIELDS.items()}
_COMMAND_FLAGS = ("force_axes", "target_hold")  # stored as uint8 0 / 1
_COMMAND_ATTRS: dict[str, dict[str, str]] = {
    "t": {"unit": "s", "time_base": "episode start",
          "meaning": "first 1 kHz tick that executed the row; in force until the next row"},
    "pose": {"unit": "m", "layout": "x,y,z,qw,qx,qy,qz", "frame": "world", "quaternion": "wxyz",
             "meaning": "TCP pose target at t"},
    "twist": {"unit": "m/s,rad/s", "layout": "vx,vy,vz,wx,wy,wz", "frame": "world",
              "point": "tcp", "meaning": "feed-forward twist of the target"},
    "accel": {"unit": "m/s^2,rad/s^2", "layout": "ax,ay,az,alx,aly,alz", "frame": "world",
              "point": "tcp", "meaning": "feed-forward acceleration of the target"},
    "wrench": {"unit": "N,N*m", "layout": "fx,fy,fz,mx,my,mz", "frame": "force_frame",
               "point": "tcp", "sign": "robot_on_environment",
               "meaning": "reference wrench; used on force_axes only"},
    "force_frame": {"layout": "qw,qx,qy,qz", "frame": "world", "quaternion": "wxyz",
                    "meaning": "rotation of the force-control frame; origin at the TCP"},
    "force_axes": {"layout": "x,y,z,rx,ry,rz", "frame": "force_frame",
                   "meaning": "1 force control, 0 motion control"},
    "stiffness": {"unit": "N/m,N*m/rad", "layout": "x,y,z,rx,ry,rz", "frame": "tcp"},
    "damping_ratio": {"unit": "1", "layout": "x,y,z,rx,ry,rz", "frame": "tcp"},
    "max_contact_wrench": {"unit": "N,N*m", "layout": "fx,fy,fz,mx,my,mz",
                           "frame": "force_frame"},
    "max_force_axis_speed": {"unit": "m/s,rad/s", "layout": "linear,angular",
                             "meaning": "speed cap on force axes"},
    "target_hold": {"meaning": "1: the pose target advances along twist until the next row "
                               "(first-order hold), 0: it stays at pose"},
}
COMMAND_GROUP_ATTRS = {"source": "controller",
                       "sampling": "on change: a row per command the controller starts executing"}


def _command_row(t: float, cmd: Any, pose: Any, target_hold: bool) -> np.ndarray:
    """One buffer row from a ``MotionForceCommand``-like ``cmd`` (``pose`` overrides its pose);
    raises ``ValueError`` naming the field with the wrong shape or a non-numeric value."""
    values: dict[str, Any] = {"t": t, "target_hold": target_hold}
    for k in _COMMAND_FIELDS:
        if k not in values:
            if not hasattr(cmd, k):
                raise ValueError(f"add_command: the command has no field {k!r} (expected a "
                                 f"MotionForceCommand, got {type(cmd).__name__})")
            values[k] = getattr(cmd, k)
    if pose is not None:
        values["pose"] = pose
    row = np.empty(_COMMAND_WIDTH)
    for k, (a, b) in _COMMAND_FIELDS.items():
        try:
            v = np.asarray(values[k], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"add_command: {k} is not numeric ({values[k]!r})") from None
        if v.shape != _COMMAND_SHAPES[k]:
            raise ValueError(f"add_command: {k} has shape {v.shape}, expected "
                             f"{_COMMAND_SHAPES[k]}")
        row[a:b] = v.reshape(-1)
    return row


def _command_arrays(buf: np.ndarray) -> dict[str, np.ndarray]:
    """Buffer rows -> the stored arrays (flags as uint8)."""
    out = {}
    for k, (a, b) in _COMMAND_FIELDS.items():
        col = np.ascontiguousarray(buf[:, a:b]).reshape((len(buf), *_COMMAND_SHAPES[k]))
        out[k] = col.astype(np.uint8) if k in _COMMAND_FLAGS else col
    return out


def _validate_commands(c: Mapping[str, np.ndarray] | None, state_t: np.ndarray) -> None:
    """The command stream: at least one row, the first at or before the first state sample (so
    a command is in force at every state time), times strictly increasing inside the state
    span, finite values, unit quaternions, 0 / 1 flags, gains and limits in range."""
    _need(c is not None, "commands", f"missing group (required from schema {COMMAND_SCHEMA}: "
                                     "the command stream the controller executed)")
    t = c["t"]
    _check_array(t, "commands/t", "f8", ())
    _need(len(t) >= 1, "commands/t", "no rows: record at least the first command")
    _check_time(t, "commands/t")
    tol = 1e-6
    _need(t[0] <= state_t[0] + tol, "commands/t",
          f"first row at {t[0]:.6f} s, after the first state sample ({state_t[0]:.6f} s): no "
          "command is known in force there")
    _need(t[-1] <= state_t[-1] + tol, "commands/t",
          f"last row at {t[-1]:.6f} s, after the state stream ends ({state_t[-1]:.6f} s)")
    for k in _COMMAND_FIELDS:
        if k == "t":
            continue
        fld = f"commands/{k}"
        _check_array(c[k], fld, "u1" if k in _COMMAND_FLAGS else "f8", _COMMAND_SHAPES[k],
                     len(t))
        if k in _COMMAND_FLAGS:
            _need(bool(np.isin(c[k], (0, 1)).all()), fld, "values must be 0 or 1")
        else:
            _check_finite(c[k], fld, t)
    _check_quats(c["pose"], "commands/pose")
    _check_quats(np.concatenate([np.zeros((len(t), 3)), c["force_frame"]], axis=1),
                 "commands/force_frame")
    for k, lo, strict in (("stiffness", 0.0, False), ("damping_ratio", 0.0, False),
                          ("max_contact_wrench", 0.0, True), ("max_force_axis_speed", 0.0, True)):
        bad = c[k] <= lo if strict else c[k] < lo
        if bad.any():
            i = int(np.argmax(bad.reshape(len(t), -1).any(axis=1)))
            raise _FieldError(f"commands/{k}", f"row {i} (t = {t[i]:.6f} s) has "
                                               f"{c[k][i].tolist()}; values must be "
                                               f"{'>' if strict else '>='} {lo}")


def _write_commands(f: h5py.File, c: Mapping[str, np.ndarray]) -> None:
    g = f.create_group("commands")
    for k, v in COMMAND_GROUP_ATTRS.items():
        g.attrs[k] = v
    for k in _COMMAND_FIELDS:
        _dataset(g, k, c[k], _COMMAND_ATTRS[k])


def _load_commands(f: h5py.File, schema: int) -> dict[str, np.ndarray] | None:
    """The ``/commands`` arrays, or None for a file of a schema before :data:`COMMAND_SCHEMA`."""
    if schema < COMMAND_SCHEMA:
        return None
    _need("commands" in f, "commands", f"missing group (required from schema {COMMAND_SCHEMA}; "
                                       f"this file says schema {schema})")
    g = _group(f, "commands", "commands")
    return {k: _read(g, k, f"commands/{k}", _COMMAND_ATTRS[k]) for k in _COMMAND_FIELDS}


@dataclass
class CommandStream:
    """The controller's command stream (module docstring, ``/commands``): row ``i`` is the
    atomic ``MotionForceCommand`` the controller executed from ``t[i]`` (s) until ``t[i + 1]``.
    Arrays as stored; ``force_axes`` (K, 6) and ``target_hold`` (K,) as bools."""

    t: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    wrench: np.ndarray
    force_frame: np.ndarray
    force_axes: np.ndarray
    stiffness: np.ndarray
    damping_ratio: np.ndarray
    max_contact_wrench: np.ndarray
    max_force_axis_speed: np.ndarray
    target_hold: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def index_at(self, t: Any) -> np.ndarray:
        """Row in force at each time ``t`` (s): the latest row with ``t[i] <= t`` (1 ns slack).
        ``ValueError`` for a time before the first row (no command was in force yet)."""
        q = np.atleast_1d(np.asarray(t, dtype=np.float64))
        idx = np.searchsorted(self.t, q + 1e-9, side="right") - 1
        if (idx < 0).any():
            bad = float(q[int(np.argmax(idx < 0))])
            raise ValueError(f"command stream: t = {bad} s is before its first row at "
                             f"{float(self.t[0])} s")
        return idx

    def pose_at(self, t: Any) -> np.ndarray:
        """(N, 7) TCP pose target ``[x, y, z, qw, qx, qy, qz]`` (world, m) in force at each time
        ``t`` (s): the row's pose, advanced along its twist for ``t - t[i]`` where
        ``target_hold`` is set (``p + v dt``, ``exp(w dt) R``: the first-order hold of
        ``sims.env``, exact at the 1 kHz ticks), the row's pose where it is not."""
        from fp_adapter.runtime.action_chunk import matrices_to_quats, rotvecs_to_matrices
        from fp_adapter.spatial import unit_quats_to_matrices

        q = np.atleast_1d(np.asarray(t, dtype=np.float64))
        i = self.index_at(q)
        dt = np.where(self.target_hold[i], q - self.t[i], 0.0)[:, None]
        tw = self.twist[i]
        p = self.pose[i, :3] + tw[:, :3] * dt
        R = rotvecs_to_matrices(tw[:, 3:] * dt) @ unit_quats_to_matrices(self.pose[i, 3:])
        quat = matrices_to_quats(R)
        flip = (quat * self.pose[i, 3:]).sum(axis=1) < 0  # keep the row's hemisphere
        quat[flip] *= -1.0
        return np.concatenate([p, quat], axis=1)

    def at(self, t: float) -> dict[str, Any]:
        """The command in force at time ``t`` (s) as a dict of its fields (units and frames:
        module docstring), ``pose`` being the target at ``t`` (:meth:`pose_at`) and ``t_row``
        the time its row started."""
        i = int(self.index_at(t)[0])
        out: dict[str, Any] = {k: getattr(self, k)[i].copy() for k in _COMMAND_FIELDS
                               if k not in ("t", "pose")}
        out["force_axes"] = tuple(bool(a) for a in self.force_axes[i])
        out["target_hold"] = bool(self.target_hold[i])
        out["pose"] = self.pose_at(t)[0]
        out["t_row"] = float(self.t[i])
        return out


def _command_stream(c: Mapping[str, np.ndarray]) -> CommandStream:
    return CommandStream(**{k: (c[k].astype(bool) if k in _COMMAND_FLAGS else c[k])
                            for k in _COMMAND_FIELDS})


def no_command_reason(schema: int) -> str:
    """Why a file of ``schema`` has no commanded targets, and what to do (the note such an
    episode carries, and the error commanded targets raise on it)."""
    return (f"schema {schema} has no command stream (recorded from schema {COMMAND_SCHEMA} on): "
            "commanded targets are unavailable; learn from measured poses (--targets measured) "
            "or recollect the demonstrations")


def require_commands(ep: Episode) -> CommandStream:
    """``ep.commands``, or :class:`DemoFormatError` (field ``commands``) saying to use measured
    targets or recollect when the episode predates the command stream."""
    if ep.commands is None:
        raise DemoFormatError(ep.path, "commands", no_command_reason(ep.schema_version))
    return ep.commands


def episodes_without_commands(paths: Sequence[str | os.PathLike]) -> dict[Path, int]:
    """``{file: schema}`` of the files among ``paths`` whose schema predates the command stream
    (reads the root attribute only; the full validation happens on load)."""
    out = {}
    for p in map(Path, paths):
        with _open(p) as f:
            try:
                ver = _attr(f, "schema_version", "/", (int,))
            except _FieldError as e:
                raise DemoFormatError(p, e.field, e.reason) from None
        if ver < COMMAND_SCHEMA:
            out[p] = int(ver)
    return out


def require_command_streams(paths: Sequence[str | os.PathLike]) -> None:
    """``ValueError`` naming the files without a command stream (the error of commanded targets
    on old demonstrations, raised before any loading); nothing when every file has one."""
    old = episodes_without_commands(paths)
    if old:
        first, ver = next(iter(old.items()))
        raise ValueError(f"{len(old)} of {len(paths)} episode(s) have no command stream, "
                         f"e.g. {first}: {no_command_reason(ver)}")


# ---------------------------------------------------------------------------------------------
# Labels
# ---------------------------------------------------------------------------------------------
def _normalise_labels(arrays: Mapping[str, Any], base: str) -> dict[str, np.ndarray]:
    """Cast caller arrays to the stored dtypes (mask from bool/int, strings to UTF-8 bytes)."""
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        fld = f"{base}/{k}"
        if not isinstance(k, str) or not _METHOD_RE.match(k):
            raise _FieldError(fld, "dataset names use letters, digits, '_', '.', '-'")
        a = np.asarray(v)
        spec = _LABEL_SHAPES.get(k)
        if a.dtype.kind in "US" or (spec and spec[1] == "S"):
            out[k] = _to_bytes_array(a, fld)
        elif k == "mask":
            _need(a.dtype.kind in "biu" and bool(np.isin(a, (0, 1)).all()), fld,
                  "must hold only 0 and 1 (or bools)")
            out[k] = a.astype(np.uint8)
        elif spec:
            _need(a.dtype.kind in "biuf", fld, f"must be numeric, got {a.dtype}")
            out[k] = a.astype(np.float64)
        else:
            _need(a.dtype.kind in "biuf", fld, f"extra label arrays must be numeric, bool or "
                                               f"str, got {a.dtype}")
            out[k] = a
    return out


def _validate_labels(a: Mapping[str, np.ndarray], attrs: Mapping[str, Any], base: str,
                     span: tuple[float, float]) -> None:
    """Label checks: shapes, time inside the state span, rotations, rot6d == R[:, :2], mask
    values, wrench_ref finite where force-controlled, modes and power sources known."""
    _need("t" in a, f"{base}/t", "missing dataset")
    t = a["t"]
    _check_array(t, f"{base}/t", "f8", ())
    _check_time(t, f"{base}/t")
    n = len(t)
    tol = 1e-6
    if n:
        _need(t[0] >= span[0] - tol and t[-1] <= span[1] + tol, f"{base}/t",
              f"[{t[0]:.6f}, {t[-1]:.6f}] s leaves the state span [{span[0]:.6f}, {span[1]:.6f}] s")
    for k, arr in a.items():
        tail, kind = _LABEL_SHAPES.get(k, (tuple(arr.shape[1:]), "S" if arr.dtype.kind == "S"
                                           else "num"))
        _check_array(arr, f"{base}/{k}", kind, tail, n)
        if arr.dtype.kind == "f" and k != "wrench_ref":
            _check_finite(arr, f"{base}/{k}", t)
    if "R" in a:
        _check_rotations(a["R"], f"{base}/R")
    if "rot6d" in a:
        _check_rotations(_rot6d_columns_as_matrix(a["rot6d"]), f"{base}/rot6d")
        if "R" in a:
            err = np.abs(a["rot6d"] - np.concatenate([a["R"][:, :, 0], a["R"][:, :, 1]], axis=1))
            _need(bool((err < 1e-6).all()), f"{base}/rot6d", "differs from [R[:,0], R[:,1]]")
    if "R" in a or "rot6d" in a:
        fr = attrs.get("frame")
        _need(fr in ("tcp", "world"), f"{base}@frame",
              f"is {fr!r}; R / rot6d need frame 'tcp' or 'world' (the parent of R)")
    if "mask" in a:
        _need(bool(np.isin(a["mask"], (0, 1)).all()), f"{base}/mask", "values must be 0 or 1")
    if "wrench_ref" in a:
        # NaN in wrench_ref means "position-controlled axis": meaningless without the mask
        _need("mask" in a, f"{base}/mask", "missing dataset (wrench_ref needs the selection "
                                           "mask: NaN is allowed only where mask == 0)")
        w = a["wrench_ref"]
        bad = ~np.isfinite(w) & (a["mask"] == 1)
        if bad.any():
            i = int(np.argmax(bad.any(axis=1)))
            raise _FieldError(f"{base}/wrench_ref", f"non-finite at row {i} on a force-controlled "
                                                    "axis (NaN is allowed only where mask == 0)")
    for k, vocab in (("mode", TASK_MODES), ("power_source", POWER_SOURCES)):
        if k in a:
            vals = set(_decode_strings(a[k]).tolist())
            _need(vals <= set(vocab), f"{base}/{k}",
                  f"unknown values {sorted(vals - set(vocab))}; allowed {list(vocab)}")


def _rot6d_columns_as_matrix(r6: np.ndarray) -> np.ndarray:
    """Columns [x, y, x cross y] of the stored rot6d (no re-orthogonalisation: it is a check)."""
    x, y = r6[:, :3], r6[:, 3:]
    return np.stack([x, y, np.cross(x, y)], axis=2)


def _load_label_group(lg: h5py.Group, method: str, span: tuple[float, float]) -> Labels:
    base = f"labels/{method}"
    g = _group(lg, method, base)
    arrays = {k: _read(g, k, f"{base}/{k}", _LABEL_DATASET_ATTRS.get(k)) for k in g}
    attrs = {}
    for k in g.attrs:
        attrs[k] = _attr(g, k, base, (str, bool, int, float))
    _validate_labels(arrays, attrs, base, span)
    return Labels(method, arrays, attrs)


def load_labels(path: str | os.PathLike, method: str) -> Labels:
    """Load and validate ``/labels/<method>`` of an episode; ``KeyError`` if it has none."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such episode file")
    with _open(path) as f:
        try:
            if "labels" not in f or method not in f["labels"]:
                have = sorted(f["labels"]) if "labels" in f else []
                raise KeyError(f"{path}: no labels {method!r}; present: {have}")
            t = _read(_group(f, "state", "state"), "t", "state/t")
            _check_array(t, "state/t", "f8", ())
            _need(len(t) >= 2, "state/t", "fewer than 2 samples")
            return _load_label_group(f["labels"], method, (float(t[0]), float(t[-1])))
        except _FieldError as e:
            raise DemoFormatError(path, e.field, e.reason) from None


def write_labels(path: str | os.PathLike, method: str, arrays: Mapping[str, Any],
                 attrs: Mapping[str, Any]) -> Path:
    """Create or replace ``/labels/<method>`` of an episode, atomically.

    ``arrays``: ``t`` (L,) s plus any of the reserved fields (module docstring: R, rot6d, mask,
    wrench_ref, mode, power_source) and extra numeric / str arrays with L rows. ``attrs``: the
    labeller's provenance (str / int / float / bool), e.g. ``{"recovery": "adaptive",
    "frame": "tcp", "rate_hz": 50.0, "code_version": ...}``; ``frame`` is required with R/rot6d.

    The episode is validated first (except the old ``method`` group: broken labels are
    replaced, never copied); the new file is built as a hidden temp copy (every other group
    copied, the old ``method`` group dropped, the new one written), fsynced and renamed over the
    original, so a crash leaves the old or the new file, never a mix. Concurrent labelling of
    the same file is detected (it raises) but not serialised: run one labeller per file at a
    time.
    """
    path = Path(path)
    if not isinstance(method, str) or not _METHOD_RE.match(method):
        raise ValueError(f"{path}: label method {method!r}: use letters, digits, '_', '.', '-'")
    before = os.stat(path)
    ep = load_episode(path, skip_labels={method})
    attrs_ok = _check_scalar_attrs(attrs, f"{path}: labels/{method} attrs")
    base = f"labels/{method}"
    try:
        arr = _normalise_labels(arrays, base)
        _validate_labels(arr, attrs_ok, base, (float(ep.state.t[0]), float(ep.state.t[-1])))
    except _FieldError as e:
        raise DemoFormatError(path, e.field, e.reason) from None

    def copy_with_labels(tmp: Path) -> None:
        """The episode at ``tmp``: ``path`` with ``/labels/<method>`` replaced."""
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for name in src:
                if name != "labels":
                    src.copy(src[name], dst, name=name)
            lg = dst.create_group("labels")
            for m in src.get("labels", {}):
                if m != method:
                    src.copy(src["labels"][m], lg, name=m)
            g = lg.create_group(method)
            for k, v in {**attrs_ok, "method": method, "schema_version": np.int64(SCHEMA_VERSION),
                         "written_unix": time.time()}.items():
                g.attrs[k] = v
            for k, v in arr.items():
                _dataset(g, k, v, _LABEL_DATASET_ATTRS.get(k))
        after = os.stat(path)
        if (after.st_ino, after.st_mtime_ns, after.st_size) != (
                before.st_ino, before.st_mtime_ns, before.st_size):
            raise RuntimeError(f"{path}: changed while labels were written; not replaced")

    return atomic_write_with(path, copy_with_labels)


# ---------------------------------------------------------------------------------------------
# Inspection
# ---------------------------------------------------------------------------------------------
def _flatten(obj: Any, prefix: str, out: dict[str, list]) -> None:
    """Collect leaf values of nested parameters under dotted / indexed keys."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else k, out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}[{i}]", out)
    else:
        out.setdefault(prefix, []).append(obj)


def _summary(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def _stream_times(ep: Episode) -> dict[str, np.ndarray]:
    streams = {"state": ep.state.t}
    streams.update({f"cameras/{n}": c.t for n, c in ep.cameras.items()})
    if ep.gt_frames is not None:
        streams["gt_frames"] = ep.gt_frames.t
    streams.update({f"labels/{m}": lab.t for m, lab in ep.labels.items()})
    if ep.commands is not None:
        streams["commands"] = ep.commands.t
    return streams


def _stream_stats(times: list[np.ndarray]) -> dict[str, Any]:
    """Rate (median over episodes of (n - 1) / duration), durations, sample counts, worst gap."""
    rates = [(len(t) - 1) / float(t[-1] - t[0]) for t in times if len(t) >= 2 and t[-1] > t[0]]
    spans = [float(t[-1] - t[0]) if len(t) >= 2 else 0.0 for t in times]
    gaps = [float(np.diff(t).max()) for t in times if len(t) >= 2]
    return {
        "rate_hz": statistics.median(rates) if rates else None,
        "rate_hz_range": [min(rates), max(rates)] if rates else None,
        "duration_s": _summary(spans),
        "samples": _summary([len(t) for t in times]),
        "max_gap_s": max(gaps) if gaps else None,
        "count": len(times),
    }


def _parameter_ranges(params: list[dict]) -> dict[str, Any]:
    flat: dict[str, list] = {}
    for p in params:
        _flatten(p, "", flat)
    out: dict[str, Any] = {}
    for k, vals in sorted(flat.items()):
        nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(nums) == len(vals):
            out[k] = {"min": min(nums), "max": max(nums)}
        else:
            out[k] = {"values": sorted({json.dumps(v) if not isinstance(v, str) else v
                                        for v in vals})}
    return out


def inspect_dir(directory: str | os.PathLike) -> dict[str, Any]:
    """JSON-ready summary of the episodes in ``directory``.

    Keys: ``dir``, ``files`` (episode files found), ``episodes`` (valid ones), ``success_rate``
    (None without valid episodes), ``tasks`` and ``backends`` (counts), ``streams`` (per stream:
    ``rate_hz`` = median over episodes of (n - 1) / duration, ``rate_hz_range``, ``duration_s``
    and ``samples`` min/median/max, ``max_gap_s``, ``count`` of episodes having it),
    ``parameters`` (numeric: min/max; others: distinct values), ``stages`` (mean value per stage),
    ``invalid`` ([{file, error}]; an invalid file never stops the scan), ``temp_files``,
    ``schema_versions`` (counts), ``duplicate_seeds`` ([{task, seed, files}]: valid episodes
    of one task recorded with the same layout seed, i.e. the same demonstration twice, which
    could land in both the training and the validation split) and ``without_command_stream``
    ([{file, note}]: episodes of a schema before the command stream). The ``commands`` stream's
    rate is the rate of command changes, not a sampling rate.
    """
    files = list_episodes(directory)
    eps: list[Episode] = []
    invalid = []
    for p in files:
        try:
            eps.append(load_episode(p))
        except (DemoFormatError, OSError) as exc:
            invalid.append({"file": p.name, "error": str(exc)})
    times: dict[str, list[np.ndarray]] = {}
    stage_vals: dict[str, list[float]] = {}
    tasks: dict[str, int] = {}
    backends: dict[str, int] = {}
    for ep in eps:
        for name, t in _stream_times(ep).items():
            times.setdefault(name, []).append(t)
        for k, v in ep.stages.items():
            stage_vals.setdefault(k, []).append(v)
        tasks[ep.task] = tasks.get(ep.task, 0) + 1
        backends[ep.backend] = backends.get(ep.backend, 0) + 1
    return {
        "dir": str(directory),
        "files": len(files),
        "episodes": len(eps),
        "success_rate": sum(ep.success for ep in eps) / len(eps) if eps else None,
        "tasks": tasks,
        "backends": backends,
        "streams": {k: _stream_stats(v) for k, v in times.items()},
        "parameters": _parameter_ranges([ep.meta["parameters"] for ep in eps]),
        "stages": {k: sum(v) / len(v) for k, v in sorted(stage_vals.items())},
        "invalid": invalid,
        "temp_files": [p.name for p in list_temp_files(directory)],
        "schema_versions": {str(v): sum(ep.schema_version == v for ep in eps)
                            for v in sorted({ep.schema_version for ep in eps})},
        "duplicate_seeds": duplicate_seeds(eps),
        "without_command_stream": [{"file": ep.path.name, "note": note}
                                   for ep in eps for note in ep.notes],
    }


def duplicate_seeds(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    """``[{task, seed, files}]`` for every (task, seed) that more than one of ``episodes`` has,
    sorted by task and seed (file names in listing order)."""
    by_key: dict[tuple[str, int], list[str]] = {}
    for ep in episodes:
        by_key.setdefault((ep.task, int(ep.seed)), []).append(ep.path.name)
    return [{"task": task, "seed": seed, "files": files}
            for (task, seed), files in sorted(by_key.items()) if len(files) > 1]


# ---------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------
def plot_episode(path: str | os.PathLike, out_png: str | os.PathLike) -> Path:
    """Figure of one episode: force (fx, fy, fz, |f|, N), TCP twist (linear m/s, angular rad/s,
    world axes) and a stage timeline (stage events, and ground-truth contact where known), all
    on the episode time base. Written atomically as PNG; returns ``out_png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = load_episode(path)
    out = Path(out_png)
    t, w, tw = ep.state.t, ep.state.wrench, ep.state.tcp_twist
    fig = Figure(figsize=(10, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax_f, ax_v, ax_w, ax_s = fig.subplots(4, 1, sharex=True,
                                          gridspec_kw={"height_ratios": [3, 2, 2, 1]})
    for i, c in enumerate("xyz"):
        ax_f.plot(t, w[:, i], lw=0.8, label=f"f{c}")
        ax_v.plot(t, tw[:, i], lw=0.8, label=f"v{c}")
        ax_w.plot(t, tw[:, 3 + i], lw=0.8, label=f"w{c}")
    ax_f.plot(t, np.linalg.norm(w[:, :3], axis=1), "k", lw=1.2, label="|f|")
    ax_f.set_ylabel("force on env. [N]")
    ax_v.set_ylabel("linear [m/s]")
    ax_w.set_ylabel("angular [rad/s]")
    for ax in (ax_f, ax_v, ax_w):
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    _plot_timeline(ax_s, ep)
    for ts, _ in ep.stage_events:
        for ax in (ax_f, ax_v, ax_w):
            ax.axvline(ts, color="0.4", ls="--", lw=0.8)
    fig.suptitle(f"{ep.path.name}: {ep.task} on {ep.backend}, seed {ep.seed}, "
                 f"{'success' if ep.success else 'failure'}", fontsize=10)
    return save_figure_atomic(fig, out)


def _plot_timeline(ax, ep: Episode) -> None:
    """Stage segments (each stage from its event to the next one) and ground-truth contact."""
    t_end = float(ep.state.t[-1])
    ev = ep.stage_events
    for i, (ts, name) in enumerate(ev):
        te = ev[i + 1][0] if i + 1 < len(ev) else t_end
        ax.broken_barh([(ts, max(te - ts, 1e-9))], (1.1, 0.8), color=f"C{i % 10}", alpha=0.6)
        ax.text(ts, 1.5, f" {name}", va="center", fontsize=7)
    if ep.gt_frames is not None and len(ep.gt_frames.t):
        g = ep.gt_frames
        ax.fill_between(g.t, 0.1, 0.9, where=g.valid, step="post", color="0.5", alpha=0.6)
    if not ev and ep.gt_frames is None:
        ax.text(0.5, 0.5, "no stage events, no ground-truth frames", transform=ax.transAxes,
                ha="center", va="center", fontsize=8, color="0.4")
    ax.set_yticks([0.5, 1.5], ["gt contact", "stage"])
    ax.set_ylim(0, 2)
    ax.set_xlabel("t [s] from episode start")
    ax.set_xlim(float(ep.state.t[0]), t_end)
