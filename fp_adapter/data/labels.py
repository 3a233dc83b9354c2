"""The labels of an episode (``/labels/<method>``, :mod:`fp_adapter.data.schema`): interaction
frames, selection masks, reference wrenches, task modes and power sources at 50 Hz, as a frame
recovery method wrote them. :func:`write_labels` adds or replaces one method's labels atomically;
:func:`load_labels` reads them (:func:`~fp_adapter.data.reader.load_episode` reads them all)."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from fp_adapter.atomic_io import atomic_write_with
from fp_adapter.data.schema import (
    _LABEL_DATASET_ATTRS,
    _LABEL_SHAPES,
    _METHOD_RE,
    POWER_SOURCES,
    SCHEMA_VERSION,
    TASK_MODES,
    DemoFormatError,
    _attr,
    _check_array,
    _check_finite,
    _check_rotations,
    _check_scalar_attrs,
    _check_time,
    _dataset,
    _decode_strings,
    _FieldError,
    _group,
    _need,
    _open,
    _read,
    _to_bytes_array,
)

__all__ = ["Labels", "load_labels", "write_labels"]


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
    from fp_adapter.data.reader import load_episode  # the reader imports this module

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
