"""Recording safely into a shared directory: index claims, stale temp files, full verification.

Claims. Several ``collect`` processes (or workers) may write into one directory. Each episode
first *claims* its index and its layout seed, each with a hidden file created exclusively
(``O_CREAT | O_EXCL``): ``.episode_<index>.h5.claim`` and ``.seed-<task>-<seed>.claim``, holding
the writer's pid, host tag and time as JSON. The index is the lowest one whose episode file does
not exist and is not claimed, and the seed is ``seed_base + index`` ("seed follows the index");
where that seed is already recorded for the task (a directory collected with another base) or
claimed, the index is passed over. The episode file is created with an exclusive link
(:meth:`fp_adapter.data.writer.EpisodeWriter.finish`) before the claims are released, and a
claimer checks for the file and the recorded seeds *after* creating its claims, so two processes
can neither take one name nor record one seed. Claims are released when the episode is written
or fails.

Stale files. A temp file (``.<name>.<pid>-<host>-<token>.tmp``) or claim is stale, and removed by
:func:`clean_stale`, when the process that made it is gone (its pid no longer runs on this
host), or when it is older than ``stale_after_s`` (default :data:`STALE_AFTER_S`, 1 h: a temp
file lives for one write of seconds, a claim for one episode of a minute or two; this rule is
the only one for files made on another host or by a schema-1 writer, whose temp names carry no
pid). A file being written by a live process on this host is never removed before that age.

Verification (:func:`verify_dir`, ``fp-adapter inspect --verify``): every episode is loaded and
validated (every stream and label group), every dataset is read in full (HDF5 checks the
Fletcher-32 checksums of schema-2 files on read), every frame of every camera is checked against
its CRC-32 and decoded, and duplicate (task, seed) pairs are problems. Schema-1 files have no
checksums: they are decoded and validated, and listed under ``unchecked`` with that reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py

from fp_adapter.atomic_io import HOST_TAG, temp_owner
from fp_adapter.data.inspection import duplicate_seeds
from fp_adapter.data.reader import list_episodes, list_temp_files, load_episode
from fp_adapter.data.schema import CLAIM_SUFFIX, DemoFormatError, claim_path, episode_filename

__all__ = [
    "STALE_AFTER_S",
    "EpisodeClaim",
    "claim_episode",
    "claimed",
    "list_claims",
    "stale_files",
    "clean_stale",
    "verify_episode",
    "verify_dir",
]

STALE_AFTER_S = 3600.0
_MAX_INDEX = 10**6  # episode_<6 digits>.h5


def _pid_running(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (a zombie counts as running)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


# ---------------------------------------------------------------------------------------------
# Claims
# ---------------------------------------------------------------------------------------------
def _seed_claim_path(directory: Path, task: str, seed: int) -> Path:
    return directory / f".seed-{task}-{int(seed)}{CLAIM_SUFFIX}"


def _create_claim(path: Path, content: dict[str, Any]) -> bool:
    """Create ``path`` exclusively with ``content`` (JSON); False when it exists already."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        json.dump(content, fh)
    return True


def _claim_owner(path: Path) -> tuple[int, str] | None:
    """``(pid, host tag)`` recorded in a claim file, None when unreadable (being written, or
    foreign)."""
    try:
        data = json.loads(path.read_text())
        return int(data["pid"]), str(data["host"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


class _SeedIndex:
    """(task, seed) of the episode files of a directory, re-reading only files that changed."""

    def __init__(self) -> None:
        self._cache: dict[Path, tuple[tuple[int, int], tuple[str, int] | None]] = {}

    def recorded(self, directory: Path, task: str) -> set[int]:
        seeds = set()
        for p in list_episodes(directory):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            key = (st.st_ino, st.st_mtime_ns)
            hit = self._cache.get(p)
            if hit is None or hit[0] != key:
                hit = (key, self._read(p))
                self._cache[p] = hit
            if hit[1] is not None and hit[1][0] == task:
                seeds.add(hit[1][1])
        return seeds

    @staticmethod
    def _read(p: Path) -> tuple[str, int] | None:
        # Root attributes only: an episode that is otherwise broken still holds its seed.
        try:
            with h5py.File(p, "r") as f:
                return str(f.attrs["task"]), int(f.attrs["seed"])
        except (OSError, KeyError, ValueError, TypeError):
            return None


_SEEDS = _SeedIndex()


@dataclass
class EpisodeClaim:
    """An exclusively claimed episode ``index`` with its file ``path`` (not yet written) and
    layout ``seed``; :meth:`release` removes the claim files (idempotent)."""

    index: int
    seed: int
    path: Path
    files: tuple[Path, ...]

    def release(self) -> None:
        for p in self.files:
            p.unlink(missing_ok=True)
        self.files = ()


def claim_episode(directory: str | os.PathLike, task: str, seed_base: int) -> EpisodeClaim:
    """Claim the lowest free episode index of ``directory`` for ``task`` and its seed
    ``seed_base + index`` (module docstring). The caller writes ``claim.path`` with a writer that
    creates it exclusively, then calls ``claim.release()`` (also on failure)."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such directory")
    owner = {"pid": os.getpid(), "host": HOST_TAG, "created_unix": time.time(), "task": task}
    for index in range(_MAX_INDEX):
        final = d / episode_filename(index)
        iclaim = claim_path(final)
        if final.exists() or iclaim.exists():
            continue
        seed = int(seed_base) + index
        if not _create_claim(iclaim, {**owner, "seed": seed}):
            continue
        # Checked after the claim: a writer links its file before it releases its claim.
        if final.exists():
            iclaim.unlink(missing_ok=True)
            continue
        sclaim = _seed_claim_path(d, task, seed)
        if not _create_claim(sclaim, {**owner, "index": index}):
            iclaim.unlink(missing_ok=True)
            continue
        if seed in _SEEDS.recorded(d, task):
            sclaim.unlink(missing_ok=True)
            iclaim.unlink(missing_ok=True)
            continue
        return EpisodeClaim(index, seed, final, (iclaim, sclaim))
    raise RuntimeError(f"{d}: no free episode index below {_MAX_INDEX}")


@contextlib.contextmanager
def claimed(directory: str | os.PathLike, task: str, seed_base: int) -> Iterator[EpisodeClaim]:
    """:func:`claim_episode` as a context manager: the claim is released when the block ends."""
    claim = claim_episode(directory, task, seed_base)
    try:
        yield claim
    finally:
        claim.release()


def list_claims(directory: str | os.PathLike) -> list[Path]:
    """The claim files (index and seed claims) of ``directory``."""
    return sorted(p for p in Path(directory).iterdir()
                  if p.name.startswith(".") and p.name.endswith(CLAIM_SUFFIX))


# ---------------------------------------------------------------------------------------------
# Stale temp files and claims
# ---------------------------------------------------------------------------------------------
def _is_stale(p: Path, owner: tuple[int, str] | None, now: float, stale_after_s: float) -> bool:
    try:
        age = now - p.stat().st_mtime
    except FileNotFoundError:
        return False
    if age > stale_after_s:
        return True
    return owner is not None and owner[1] == HOST_TAG and not _pid_running(owner[0])


def stale_files(directory: str | os.PathLike,
                stale_after_s: float = STALE_AFTER_S) -> list[Path]:
    """Temp files and claims of ``directory`` that no running writer owns (module docstring)."""
    if not stale_after_s > 0:
        raise ValueError(f"stale_after_s must be > 0 s, got {stale_after_s}")
    now = time.time()
    out = [p for p in list_temp_files(directory)
           if _is_stale(p, temp_owner(p), now, stale_after_s)]
    out += [p for p in list_claims(directory)
            if _is_stale(p, _claim_owner(p), now, stale_after_s)]
    return sorted(out)


def clean_stale(directory: str | os.PathLike,
                stale_after_s: float = STALE_AFTER_S) -> list[str]:
    """Remove the :func:`stale_files` of ``directory``; the names removed."""
    removed = []
    for p in stale_files(directory, stale_after_s):
        try:
            p.unlink()
        except FileNotFoundError:  # another cleaner was first
            continue
        removed.append(p.name)
    return removed


# ---------------------------------------------------------------------------------------------
# Verification
# ---------------------------------------------------------------------------------------------
def _problem(path: Path, field: str, error: str) -> dict[str, str]:
    return {"file": path.name, "field": field, "error": error}


def _read_every_dataset(path: Path) -> list[dict[str, str]]:
    """Read every dataset in full (HDF5 verifies Fletcher-32 checksums on read)."""
    problems: list[dict[str, str]] = []

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            try:
                obj[()]
            except (OSError, ValueError, RuntimeError) as exc:
                problems.append(_problem(path, name, f"unreadable ({exc})"))

    try:
        with h5py.File(path, "r") as f:
            f.visititems(visit)
    except OSError as exc:
        problems.append(_problem(path, "<file>", f"not a readable HDF5 file ({exc})"))
    return problems


def verify_episode(path: str | os.PathLike) -> dict[str, Any]:
    """Check one episode completely: ``{file, schema_version, frames, problems: [{file, field,
    error}], unchecked: reason or None}`` (module docstring)."""
    path = Path(path)
    try:
        ep = load_episode(path)
    except DemoFormatError as exc:
        return {"file": path.name, "schema_version": None, "frames": 0,
                "problems": [_problem(path, exc.field, exc.reason)], "unchecked": None}
    problems = _read_every_dataset(path)
    frames = 0
    for seq in ep.cameras.values():
        frames += len(seq)
        problems += [_problem(path, e.field, e.reason) for e in seq.verify()]
    unchecked = None
    if not all(seq.has_checksums for seq in ep.cameras.values()) or ep.schema_version < 2:
        unchecked = (f"schema_version {ep.schema_version} records no checksums: decoded and "
                     "validated only")
    return {"file": path.name, "schema_version": ep.schema_version, "frames": frames,
            "problems": problems, "unchecked": unchecked}


def verify_dir(directory: str | os.PathLike) -> dict[str, Any]:
    """:func:`verify_episode` for every episode of ``directory`` plus duplicate seeds.

    ``{dir, files, verified (files without problems), frames (decoded), ok, problems: [{file,
    field, error}], unchecked: [{file, reason}]}``; a duplicate (task, seed) is one problem per
    file with field ``/@seed``. ``ok`` is False when there is any problem.
    """
    files = list_episodes(directory)
    problems: list[dict[str, str]] = []
    unchecked: list[dict[str, str]] = []
    frames = verified = 0
    good = []
    for p in files:
        res = verify_episode(p)
        frames += res["frames"]
        problems += res["problems"]
        if res["unchecked"]:
            unchecked.append({"file": p.name, "reason": res["unchecked"]})
        if not res["problems"]:
            verified += 1
            good.append(p)
    eps = [load_episode(p) for p in good]
    for dup in duplicate_seeds(eps):
        for name in dup["files"]:
            others = [n for n in dup["files"] if n != name]
            problems.append({"file": name, "field": "/@seed",
                             "error": f"seed {dup['seed']} of task {dup['task']!r} is also "
                                      f"recorded in {', '.join(others)}: the same "
                                      "demonstration twice"})
    return {"dir": str(directory), "files": len(files), "verified": verified, "frames": frames,
            "ok": not problems, "problems": problems, "unchecked": unchecked}
