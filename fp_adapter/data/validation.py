"""The stream checks of one episode (shapes, dtypes, time order, finiteness, rotations), run by
the writer on the data it is about to write and by the reader on the data it has read, so that
both hold a file to the same schema (:mod:`fp_adapter.data.schema`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from fp_adapter.data.command_stream import _validate_commands
from fp_adapter.data.schema import (
    _STATE_FIELDS,
    _STATE_SHAPES,
    COMMAND_SCHEMA,
    GT_NONE,
    _check_array,
    _check_finite,
    _check_quats,
    _check_rotations,
    _check_time,
    _FieldError,
    _need,
)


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
