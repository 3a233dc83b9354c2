"""The episode file format: one HDF5 file per episode, multi-rate, validated on load; its
constants, its error (:class:`DemoFormatError`) and the field checks the writer and the reader
share.

The other modules of :mod:`fp_adapter.data` read and write it: :mod:`~fp_adapter.data.writer`
(:class:`~fp_adapter.data.writer.EpisodeWriter`), :mod:`~fp_adapter.data.reader`
(:func:`~fp_adapter.data.reader.load_episode`, :func:`~fp_adapter.data.reader.list_episodes`),
:mod:`~fp_adapter.data.command_stream` (``/commands``), :mod:`~fp_adapter.data.labels`
(``/labels``), :mod:`~fp_adapter.data.validation` (the stream checks of a whole episode),
:mod:`~fp_adapter.data.inspection` (``fp-adapter inspect``) and :mod:`~fp_adapter.data.plots`.

Why HDF5 (h5py): one self-describing file per episode holding streams of different rates and
lengths side by side, attributes for units and frames, partial reads of single datasets and
slices (an image is decoded without reading the others), and readers in every language that
LeRobot / robomimic exporters or a user's own tools may use. Nothing is ever pickled: every
dataset is numeric or fixed-length byte strings, attributes are str / int / float / bool, and
nested metadata is a JSON string.

Conventions (``shared/DESIGN.md``, :mod:`fp_adapter.spatial`): time in seconds (float64) from
episode start, each stream with its own timestamps (never assume a rate: measure it, see
:func:`~fp_adapter.data.inspection.inspect_dir`); quaternions ``[w, x, y, z]``; twist ``[v, w]``; wrench
``[f, m]`` applied by the robot on the environment, moment about the TCP, world axes; lengths in m,
angles in rad.

File layout (schema version :data:`SCHEMA_VERSION`; files of every version in
:data:`READABLE_SCHEMAS` load)::

    /                         root attributes
        format                "fp_adapter.episode"
        schema_version        int, one of READABLE_SCHEMAS (written: SCHEMA_VERSION; 1 has no
                              checksums, 1-2 no command stream)
        task, backend         str (copies of meta["task"], meta["backend"])
        seed                  int (copy of meta["seed"])
        success               bool
        meta_json             JSON object: the writer's meta (task, backend, seed, parameters, ...);
                              optional imitation_from_s (number >= 0, s, episode time): before
                              it the operator made a deliberate error (a recovery
                              demonstration), so learning takes no action target from it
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
        The command in force at t is row i = max{i: t[i] <= t} (``CommandStream.at`` of
        :mod:`~fp_adapter.data.command_stream`, its pose target ``CommandStream.pose_at``).
        Files of schema 1 (and 2) have no /commands; they load with ``Episode.commands = None``
        and a note in ``Episode.notes``.
    /labels/<method>          optional, written by ``write_labels`` (frame recovery, 50 Hz;
                              :mod:`~fp_adapter.data.labels`)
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
``depth_crc32``), which :class:`~fp_adapter.data.reader.ImageSequence` checks before decoding. Schema-1
files have neither; ``fp-adapter inspect --verify`` says so instead of failing them.

Atomicity: :meth:`~fp_adapter.data.writer.EpisodeWriter.finish` writes
``.<name>.<pid>-<host>-<token>.tmp`` in the destination directory, fsyncs it, hard-links it to the final
name (``os.link`` fails if that name exists, so two writers can never overwrite each other;
``renumber=True`` then moves on to the next free ``episode_<index>.h5``), removes the temp name and
fsyncs the directory, so a crash leaves either the complete episode or a hidden temp file that
:func:`~fp_adapter.data.reader.list_episodes` ignores (and
:func:`~fp_adapter.data.inspection.inspect_dir` reports under ``temp_files``;
:mod:`fp_adapter.data.recording_safety` removes stale ones).
:func:`~fp_adapter.data.labels.write_labels` rebuilds the file into such a temp file (copying every
other group, which also reclaims the space of replaced labels) and ``os.replace``-s it over the
original.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "READABLE_SCHEMAS",
    "COMMAND_SCHEMA",
    "FORMAT_NAME",
    "EPISODE_SUFFIX",
    "TASK_MODES",
    "POWER_SOURCES",
    "GT_NONE",
    "DEPTH_UNIT_M",
    "DemoFormatError",
    "episode_filename",
    "episode_index",
    "claim_path",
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
    """``meta`` has task (str), backend (str), seed (int) and parameters (dict), and
    ``imitation_from_s``, where present, is a finite number >= 0 (s)."""
    _need(isinstance(meta, dict), fld, "must be a JSON object")
    for key, typ in (("task", str), ("backend", str), ("seed", int), ("parameters", dict)):
        _need(key in meta, f"{fld}.{key}", "missing")
        ok = isinstance(meta[key], typ) and not (typ is int and isinstance(meta[key], bool))
        _need(ok, f"{fld}.{key}", f"must be {typ.__name__}, got {type(meta[key]).__name__}")
    if "imitation_from_s" in meta:
        v = meta["imitation_from_s"]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        _need(ok, f"{fld}.imitation_from_s", f"must be a finite number of s >= 0, got {v!r}")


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
# Depth in the file: uint16 mm
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# HDF5 access (writer, reader, command stream, labels)
# ---------------------------------------------------------------------------------------------
def _dataset(g: h5py.Group, name: str, data: np.ndarray, attrs: Mapping[str, Any] | None = None,
             compress: bool = True) -> None:
    """A chunked dataset with HDF5's Fletcher-32 checksum per chunk (verified by HDF5 on every
    read), gzip-compressed unless ``compress`` is False (encoded images)."""
    kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if compress else {}
    ds = g.create_dataset(name, data=data, chunks=True, fletcher32=True, **kw)
    for k, v in (attrs or {}).items():
        ds.attrs[k] = v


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
