"""Atomic file writes: the one way the project writes a file that someone else may read.

Every writer goes through a hidden temp file in the destination's directory,
``.<name>.<pid>-<host tag>-<12 hex>.tmp`` (listings skip it; the pid and :data:`HOST_TAG` let
``inspect --clean`` tell a stale temp file from one being written), which is fsynced and then
renamed over the destination (:func:`commit_replace`) or linked to a name that must not exist yet
(:func:`commit_new`); the directory is fsynced after. A crash leaves either the old file or the
new one, never half of one.

* :func:`atomic_write`: bytes already in memory (JSON, checkpoints, npz, PNG buffers, URDF).
* :func:`atomic_write_with`: a library that writes to a path itself (h5py, matplotlib, OpenCV).
* :func:`save_figure_atomic`: a matplotlib figure as PNG.
* :func:`atomic_directory`: a directory built in a temp directory and renamed into place.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "HOST_TAG",
    "TEMP_RE",
    "temp_path",
    "temp_owner",
    "fsync_file",
    "fsync_dir",
    "commit_replace",
    "commit_new",
    "atomic_write",
    "atomic_write_with",
    "save_figure_atomic",
    "atomic_directory",
]

#: This machine's tag in temp-file names (8 hex of the host name's SHA-1): a writer's pid can only
#: be checked on the machine it runs on.
HOST_TAG = hashlib.sha1(socket.gethostname().encode("utf-8")).hexdigest()[:8]
#: ``.<final name>.[<pid>-<host tag>-]<12 hex>.tmp[<suffix>]`` (the pid/host part since episode
#: schema 2; a suffix only where the writing library picks its format by extension).
TEMP_RE = re.compile(
    r"^\.(?P<final>.+)\.(?:(?P<pid>\d+)-(?P<host>[0-9a-f]{8})-)?[0-9a-f]{12}\.tmp(?:\.\w+)?$")


def temp_path(final: str | os.PathLike, suffix: str = "") -> Path:
    """Hidden temp name next to ``final``: ``.<name>.<pid>-<host tag>-<12 hex>.tmp<suffix>``.

    ``suffix`` (e.g. ``".mp4"``) is for writers that choose the file format by extension."""
    final = Path(final)
    return final.with_name(
        f".{final.name}.{os.getpid()}-{HOST_TAG}-{secrets.token_hex(6)}.tmp{suffix}")


def temp_owner(path: str | os.PathLike) -> tuple[int, str] | None:
    """``(pid, host tag)`` of the writer of temp file ``path``; None when its name carries none
    (temp files of schema-1 writers) or it is no temp file."""
    m = TEMP_RE.match(Path(path).name)
    if m is None or m["pid"] is None:
        return None
    return int(m["pid"]), m["host"]


def fsync_file(path: Path) -> None:
    """fsync the file ``path`` (its data and metadata reach the disk)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(directory: Path) -> None:
    """fsync ``directory`` so that a rename or link in it survives a crash. Filesystems that
    refuse directory fsync are tolerated: the rename / link itself is still atomic."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def commit_replace(tmp: Path, final: Path) -> None:
    """fsync ``tmp``, rename it onto ``final`` atomically (replacing it), fsync the directory."""
    fsync_file(tmp)
    os.replace(tmp, final)
    fsync_dir(final.parent)


def commit_new(tmp: Path, final: Path) -> None:
    """fsync ``tmp`` and give it the name ``final`` only if no file has that name: ``os.link`` is
    atomic and fails with ``FileExistsError`` (``tmp`` is then left in place for the caller).
    Then drop the temp name and fsync the directory."""
    fsync_file(tmp)
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise
    except OSError as exc:
        raise OSError(f"{final.parent}: cannot hard-link {tmp.name} to {final.name} ({exc}); "
                      "files that must never be overwritten are created with os.link, which "
                      "this filesystem does not support") from exc
    tmp.unlink()
    fsync_dir(final.parent)


def atomic_write_with(path: str | os.PathLike, write: Callable[[Path], None],
                      suffix: str = "") -> Path:
    """Call ``write(tmp)`` to write the whole file at a temp path next to ``path``, then
    :func:`commit_replace` it onto ``path``; on any error the temp file is removed and ``path``
    is left as it was. An ``OSError`` without a file name (``ENOSPC`` from ``write()``) is
    raised again naming ``path``. Returns ``path``."""
    path = Path(path)
    tmp = temp_path(path, suffix)
    try:
        write(tmp)
        commit_replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write_with`); returns ``path``."""
    return atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def save_figure_atomic(fig, out: str | os.PathLike, dpi: int = 100) -> Path:
    """Save a matplotlib figure to ``out`` as PNG at ``dpi``, atomically; returns ``out``."""
    return atomic_write_with(out, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


@contextmanager
def atomic_directory(dest: str | os.PathLike) -> Iterator[Path]:
    """Build a directory in a hidden temp directory next to ``dest`` (yielded; mode 0755), then
    rename it to ``dest``, which must be absent or an empty directory; on any error the temp
    directory is removed and ``dest`` is left as it was."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        os.chmod(tmp, 0o755)  # mkdtemp creates 0700
        yield tmp
        if dest.exists():
            dest.rmdir()  # OSError unless empty: never replace a directory with content
        os.replace(tmp, dest)
        fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
