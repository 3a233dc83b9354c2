"""Fail early on an output location that cannot be written.

Commands that write results (``collect``, ``train``, ``eval``, ...) call these first, before any
expensive work, so a read-only or missing-permission output directory is a one-line error up
front instead of a ``PermissionError`` after an episode, an epoch or a trial. The probe is the
same operation the project's atomic writers perform: create a hidden temp file in the directory
(then remove it).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["OutputNotWritable", "ensure_new_dir", "ensure_writable_dir", "ensure_writable_file"]


class OutputNotWritable(ValueError):
    """An output location that cannot be created or written: ``what`` (the option or argument,
    e.g. ``--out``), ``path`` and ``reason``."""

    def __init__(self, what: str, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"{what} {path}: {reason}")
        self.what = what
        self.path = str(path)
        self.reason = reason

    def __reduce__(self):  # picklable despite the custom signature
        return (type(self), (self.what, self.path, self.reason))


def _reason(exc: OSError) -> str:
    return f"not writable ({exc.strerror or type(exc).__name__})"


def ensure_writable_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Create the directory ``path`` (with parents) if needed and prove that files can be
    created in it; returns it. :class:`OutputNotWritable` naming ``what`` and the path when it
    is not a directory, cannot be created, or refuses a temp file (read-only, no permission,
    disk full)."""
    d = Path(path).expanduser()
    if d.exists() and not d.is_dir():
        raise OutputNotWritable(what, d, "exists and is not a directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".fp-adapter-write-probe.", dir=d)
    except OSError as exc:
        raise OutputNotWritable(what, d, _reason(exc)) from None
    os.close(fd)
    os.unlink(probe)
    return d


def ensure_writable_file(path: str | os.PathLike, what: str = "--out") -> Path:
    """Check that the file ``path`` can be (re)written atomically: it is not a directory and its
    parent directory (created if needed) accepts new files. Returns ``path``."""
    f = Path(path).expanduser()
    if f.is_dir():
        raise OutputNotWritable(what, f, "is a directory, expected a file")
    _parent_writable(f, what)
    return f


def ensure_new_dir(path: str | os.PathLike, what: str) -> Path:
    """Check that the directory ``path`` can be created (it is absent or an empty directory) in a
    writable parent (created if needed). Returns ``path``."""
    d = Path(path).expanduser()
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise OutputNotWritable(what, d, "exists and is not an empty directory")
    _parent_writable(d, what)
    return d


def _parent_writable(path: Path, what: str) -> None:
    try:
        ensure_writable_dir(path.parent, what)
    except OutputNotWritable as exc:
        raise OutputNotWritable(what, path, f"its directory {exc.path}: {exc.reason}") from None
