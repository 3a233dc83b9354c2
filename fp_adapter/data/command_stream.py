"""The command stream of an episode (``/commands``, schema >= 3, :mod:`fp_adapter.data.schema`):
what the controller was told to do, next to what it measured. :class:`CommandStream` is the
loaded stream; the rest builds, checks, writes and reads its rows, and says what an episode
recorded before the stream existed can still be used for."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from fp_adapter.data.schema import (
    COMMAND_SCHEMA,
    DemoFormatError,
    _attr,
    _check_array,
    _check_finite,
    _check_quats,
    _check_time,
    _dataset,
    _FieldError,
    _group,
    _need,
    _open,
    _read,
)

if TYPE_CHECKING:
    from fp_adapter.data.reader import Episode

__all__ = [
    "CommandStream",
    "COMMAND_GROUP_ATTRS",
    "no_command_reason",
    "require_commands",
    "episodes_without_commands",
    "require_command_streams",
]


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
    """The ``/commands`` arrays, or None for a file of a schema before
    :data:`~fp_adapter.data.schema.COMMAND_SCHEMA`."""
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
        ``fp_adapter_sims.env``, exact at the 1 kHz ticks), the row's pose where it is not."""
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
    """``ep.commands``, or :class:`~fp_adapter.data.schema.DemoFormatError` (field ``commands``) saying
    to use measured targets or recollect when the episode predates the command stream."""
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
