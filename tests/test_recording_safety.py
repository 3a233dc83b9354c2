"""Recording safety (issue 13, items 10-14): exclusive episode names, seeds that follow the index
under concurrency, stale temp files, checksums and ``inspect --verify``, broken labels.

Most tests write small synthetic episodes with :class:`EpisodeWriter`; one default test runs a
single tiny PyBullet episode through ``collect``; the CLI figure of the issue (two concurrent
collects and a resumed one) runs behind ``-m slow``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from fp_adapter import atomic_io as aio
from fp_adapter.cli import main as cli_main
from fp_adapter.data import recording_safety as rs
from fp_adapter.data.inspection import inspect_dir
from fp_adapter.data.labels import write_labels
from fp_adapter.data.reader import list_episodes, list_temp_files, load_episode
from fp_adapter.data.schema import DemoFormatError, claim_path, episode_filename, episode_index
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.runtime.controller_types import MotionForceCommand

REPO = Path(__file__).resolve().parents[1]
K = np.array([[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]])
POSE = np.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])


def main(argv: list[str]) -> int:
    """The CLI's exit status (a command that exits with a verdict raises SystemExit)."""
    try:
        return cli_main(argv)
    except SystemExit as exc:
        return int(exc.code)


def _frame(k: int) -> np.ndarray:
    yy, xx = np.mgrid[0:16, 0:16]
    return np.stack([(xx * 9 + k * 5) % 256, (yy * 7) % 256, np.full_like(xx, 60 + k)],
                    axis=-1).astype(np.uint8)


def _writer(path: Path, seed: int, task: str = "push-and-flip", **kw) -> EpisodeWriter:
    """A short synthetic episode (50 ms of state, 4 frames with depth) ready to finish."""
    w = EpisodeWriter(path, {"task": task, "backend": "pybullet", "seed": int(seed),
                                "parameters": {"mass": 0.1 * (seed + 1)}}, **kw)
    w.add_command(0.0, MotionForceCommand(pose=POSE))
    for k in range(50):
        w.add_state(k * 1e-3, POSE, np.zeros(6), np.array([0, 0, -seed, 0, 0, 0.0]), np.zeros(7),
                    np.zeros(7), 0.0)
    for k in range(4):
        w.add_image("global", k / 15.0, _frame(k), np.full((16, 16), 0.4 + 0.01 * k, np.float32),
                    K, POSE, "synthetic")
    return w


def write_synthetic(path: Path, seed: int, **kw) -> Path:
    return _writer(path, seed, **kw).finish(True, {"push": 1.0})


# ---------------------------------------------------------------------------------------------
# Item 10: the final name is created exclusively
# ---------------------------------------------------------------------------------------------
def test_two_finishes_on_one_path_never_overwrite(tmp_path):
    path = tmp_path / episode_filename(0)
    a, b = _writer(path, seed=1), _writer(path, seed=2)
    assert a.finish(True, {}) == path
    with pytest.raises(FileExistsError, match="not overwritten"):
        b.finish(True, {})
    assert load_episode(path).seed == 1  # the first one's data, untouched
    assert list_temp_files(tmp_path) == [] and list_episodes(tmp_path) == [path]


def test_renumber_takes_the_next_free_unclaimed_index(tmp_path):
    path = tmp_path / episode_filename(3)
    late = _writer(path, seed=7, renumber=True)
    write_synthetic(path, seed=3)  # another writer takes index 3 meanwhile
    write_synthetic(tmp_path / episode_filename(4), seed=4)
    claim_path(tmp_path / episode_filename(5)).write_text("{}")  # index 5 is claimed
    out = late.finish(True, {})
    assert out == late.path == tmp_path / episode_filename(6)
    assert [load_episode(tmp_path / episode_filename(i)).seed for i in (3, 4, 6)] == [3, 4, 7]
    with pytest.raises(ValueError, match="renumber needs"):
        EpisodeWriter(tmp_path / "take.h5", {"task": "t", "backend": "b", "seed": 0,
                                                "parameters": {}}, renumber=True)


# ---------------------------------------------------------------------------------------------
# Item 11: seeds follow the index; duplicates impossible, and flagged
# ---------------------------------------------------------------------------------------------
def _record(directory: str, seed_base: int, n: int, barrier) -> None:
    """Worker: claim, write a synthetic episode with the claimed seed, release; n times."""
    barrier.wait()
    for _ in range(n):
        with rs.claimed(directory, "push-and-flip", seed_base) as c:
            write_synthetic(c.path, c.seed, renumber=True)


def _race(directory: Path, bases: list[int], n: int) -> None:
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(len(bases))
    procs = [ctx.Process(target=_record, args=(str(directory), b, n, barrier)) for b in bases]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0


def test_claims_fill_gaps_and_seed_follows_index(tmp_path):
    for i in (0, 2):
        write_synthetic(tmp_path / episode_filename(i), seed=10 + i)
    write_synthetic(tmp_path / episode_filename(7), seed=13)  # seed 13 is taken
    got = []
    for _ in range(3):
        with rs.claimed(tmp_path, "push-and-flip", 10) as c:
            got.append((c.index, c.seed))
            assert claim_path(c.path).exists()
            write_synthetic(c.path, c.seed)
    assert got == [(1, 11), (4, 14), (5, 15)]  # gap filled; index 3 passed over (seed 13 taken)
    assert rs.list_claims(tmp_path) == []
    # another task's seeds are another task's layouts: no conflict
    with rs.claimed(tmp_path, "plug", 10) as c:
        assert (c.index, c.seed) == (3, 13)


def test_racing_processes_record_distinct_seeds(tmp_path):
    _race(tmp_path, [0, 0], 3)
    _race(tmp_path, [0], 1)  # resumed
    files = list_episodes(tmp_path)
    seeds = [load_episode(p).seed for p in files]
    assert len(files) == 7 and sorted(seeds) == list(range(7))
    assert all(episode_index(p) == s for p, s in zip(files, seeds, strict=True))
    rep = inspect_dir(tmp_path)
    assert rep["episodes"] == 7 and rep["duplicate_seeds"] == [] and rep["temp_files"] == []
    assert rs.list_claims(tmp_path) == []


def test_racing_processes_with_different_bases_never_share_a_seed(tmp_path):
    _race(tmp_path, [0, 2, 4], 4)
    seeds = [load_episode(p).seed for p in list_episodes(tmp_path)]
    assert len(seeds) == 12 and len(set(seeds)) == 12


def test_inspect_and_verify_flag_duplicate_seeds(tmp_path):
    for i, seed in enumerate((5, 6, 5)):
        write_synthetic(tmp_path / episode_filename(i), seed=seed)
    assert inspect_dir(tmp_path)["duplicate_seeds"] == [
        {"task": "push-and-flip", "seed": 5, "files": ["episode_000000.h5", "episode_000002.h5"]}]
    v = rs.verify_dir(tmp_path)
    assert not v["ok"] and {p["file"] for p in v["problems"]} == {"episode_000000.h5",
                                                                  "episode_000002.h5"}
    assert all(p["field"] == "/@seed" for p in v["problems"])


def test_collect_resolves_the_alias_and_fills_a_gap_with_the_index_seed(tmp_path, monkeypatch):
    """collect's claim loop, with a synthetic episode in place of the PyBullet run (the real one
    is in tests/test_tasks.py)."""
    import fp_adapter_sims.collect as sc

    calls = []

    def fake_episode(task, backend, seed, path, image_size, renumber=False, expert_options=None):
        calls.append((task, seed, Path(path).name, renumber))
        out = write_synthetic(Path(path), seed, renumber=renumber)
        return {"path": str(out), "seed": seed, "success": True}

    monkeypatch.setattr(sc, "collect_episode", fake_episode)
    for i in (0, 2):
        write_synthetic(tmp_path / episode_filename(i), seed=i)
    stale = tmp_path / f".{episode_filename(1)}.{_dead_pid()}-{aio.HOST_TAG}-0123456789ab.tmp"
    stale.write_bytes(b"x")
    res = sc.collect("flip", "pybullet", 2, tmp_path, image_size=16, progress=False)
    assert [(r["index"], r["seed"]) for r in res] == [(1, 1), (3, 3)]
    assert calls == [("push-and-flip", 1, "episode_000001.h5", True),
                     ("push-and-flip", 3, "episode_000003.h5", True)]
    assert not stale.exists() and rs.list_claims(tmp_path) == []
    assert inspect_dir(tmp_path)["duplicate_seeds"] == []
    with pytest.raises(ValueError, match="unknown task 'flop'.*aliases flip"):
        sc.collect("flop", "pybullet", 1, tmp_path, progress=False)
    with pytest.raises(ValueError, match="seed 10004 .* is a validation seed"):
        sc.collect("flip", "pybullet", 1, tmp_path, seed=10000, progress=False)
    assert len(calls) == 2 and rs.list_claims(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Item 12: stale temp files and claims
# ---------------------------------------------------------------------------------------------
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_only_stale_temp_files_and_claims_are_removed(tmp_path):
    dead, live = _dead_pid(), os.getpid()
    name = episode_filename(0)
    files = {
        "dead writer": f".{name}.{dead}-{aio.HOST_TAG}-0123456789ab.tmp",
        "live writer": f".{name}.{live}-{aio.HOST_TAG}-0123456789ac.tmp",
        "old, live": f".{name}.{live}-{aio.HOST_TAG}-0123456789ad.tmp",
        "other host": f".{name}.{dead}-ffffffff-0123456789ae.tmp",
        "v1 name, young": f".{name}.0123456789af.tmp",
        "v1 name, old": f".{name}.0123456789b0.tmp",
    }
    for f in files.values():
        (tmp_path / f).write_bytes(b"partial")
    two_hours_ago = time.time() - 7200
    for key in ("old, live", "v1 name, old"):
        os.utime(tmp_path / files[key], (two_hours_ago, two_hours_ago))
    claims = {"dead": claim_path(tmp_path / episode_filename(1)),
              "live": claim_path(tmp_path / episode_filename(2))}
    claims["dead"].write_text(json.dumps({"pid": dead, "host": aio.HOST_TAG}))
    claims["live"].write_text(json.dumps({"pid": live, "host": aio.HOST_TAG}))
    assert aio.temp_owner(tmp_path / files["dead writer"]) == (dead, aio.HOST_TAG)
    assert aio.temp_owner(tmp_path / files["v1 name, young"]) is None

    removed = rs.clean_stale(tmp_path)
    want = sorted([files["dead writer"], files["old, live"], files["v1 name, old"],
                   claims["dead"].name])
    assert sorted(removed) == want
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([files["live writer"], files["other host"], files["v1 name, young"],
                           claims["live"].name])
    with pytest.raises(ValueError, match="stale_after_s"):
        rs.stale_files(tmp_path, 0.0)


def test_inspect_clean_removes_stale_files(tmp_path, capsys):
    write_synthetic(tmp_path / episode_filename(0), seed=0)
    stale = tmp_path / f".{episode_filename(1)}.{_dead_pid()}-{aio.HOST_TAG}-0123456789ab.tmp"
    stale.write_bytes(b"x")
    assert main(["inspect", str(tmp_path), "--clean", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["cleaned"] == [stale.name] and rep["temp_files"] == [] and not stale.exists()


# ---------------------------------------------------------------------------------------------
# Item 13: checksums and inspect --verify
# ---------------------------------------------------------------------------------------------
def _flip_byte(path: Path, dataset: str, at: int) -> None:
    """Change one byte of ``dataset`` in place on disk, behind HDF5's back (bit rot)."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        offset = ds.id.get_offset() if ds.chunks is None else ds.id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as fh:
        fh.seek(offset + at)
        b = fh.read(1)
        fh.seek(offset + at)
        fh.write(bytes([b[0] ^ 0xFF]))


def test_corrupt_image_bytes_are_found_by_the_checksums(tmp_path, capsys):
    good = write_synthetic(tmp_path / episode_filename(0), seed=0)
    bad = write_synthetic(tmp_path / episode_filename(1), seed=1)
    assert main(["inspect", str(tmp_path), "--verify", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["verify"]
    assert rep["ok"] and rep["verified"] == 2 and rep["frames"] == 8 and rep["unchecked"] == []

    _flip_byte(bad, "cameras/global/rgb_data", 40)
    load_episode(bad)  # images stay on disk until decoded: a plain load cannot see it
    with pytest.raises(DemoFormatError, match=r"cameras/global/rgb_data\[0\]"):
        load_episode(bad).images("global")[0]
    assert main(["inspect", str(tmp_path), "--verify", "--json"]) == 2
    rep = json.loads(capsys.readouterr().out)["verify"]
    assert not rep["ok"] and rep["verified"] == 1
    assert {p["file"] for p in rep["problems"]} == {bad.name}
    assert any(p["field"] == "cameras/global/rgb_data" for p in rep["problems"])
    assert main(["inspect", str(tmp_path), "--verify"]) == 2
    out = capsys.readouterr().out
    assert f"problem: {bad}: cameras/global/rgb_data" in out
    load_episode(good).images("global")[3]


def test_crc_catches_a_frame_that_still_decodes(tmp_path):
    """JPEG has no checksum of its own: a changed byte decodes to a wrong image. Without
    HDF5's filter (data rewritten by a foreign tool), the per-frame CRC-32 still catches it."""
    path = write_synthetic(tmp_path / episode_filename(0), seed=0, image_codec="jpeg")
    with h5py.File(path, "r+") as f:
        off = f["cameras/global/rgb_offsets"][()]
        data = f["cameras/global/rgb_data"][()]
        data[off[3] - 20] ^= 0x01  # entropy-coded bytes of frame 2
        del f["cameras/global/rgb_data"]
        f["cameras/global/rgb_data"] = data
    seq = load_episode(path).images("global")
    seq[1]
    with pytest.raises(DemoFormatError, match=r"rgb_data\[2\]: CRC-32 .* corrupt bytes"):
        seq[2]
    rep = rs.verify_dir(tmp_path)
    assert [(p["field"], p["file"]) for p in rep["problems"]] == [
        ("cameras/global/rgb_data[2]", path.name)]


def test_corrupt_state_bytes_are_an_unreadable_named_dataset(tmp_path):
    path = write_synthetic(tmp_path / episode_filename(0), seed=0)
    _flip_byte(path, "state/wrench", 10)
    with pytest.raises(DemoFormatError, match="state/wrench: unreadable") as ei:
        load_episode(path)
    assert ei.value.field == "state/wrench"
    rep = rs.verify_dir(tmp_path)
    assert not rep["ok"] and rep["problems"][0]["field"] == "state/wrench"


def test_schema_1_files_load_and_verify_says_they_have_no_checksums(tmp_path, capsys):
    path = write_synthetic(tmp_path / episode_filename(0), seed=0)
    with h5py.File(path, "r+") as f:  # what a schema-1 writer produced
        f.attrs["schema_version"] = np.int64(1)
        del f["cameras/global/rgb_crc32"], f["cameras/global/depth_crc32"]
    ep = load_episode(path)
    assert ep.schema_version == 1 and not ep.images("global").has_checksums
    np.testing.assert_array_equal(ep.images("global")[2].rgb, _frame(2))
    assert main(["inspect", str(tmp_path), "--verify"]) == 0
    assert "no checksums: episode_000000.h5: schema_version 1" in capsys.readouterr().out
    rep = rs.verify_dir(tmp_path)
    assert rep["ok"] and rep["unchecked"][0]["file"] == path.name
    with h5py.File(path, "r+") as f:  # a schema-2 file must carry them
        f.attrs["schema_version"] = np.int64(2)
    with pytest.raises(DemoFormatError, match="rgb_crc32: missing dataset"):
        load_episode(path)


# ---------------------------------------------------------------------------------------------
# Item 14: broken labels are named right and can be replaced
# ---------------------------------------------------------------------------------------------
def _label_arrays(n: int = 3) -> dict:
    mask = np.zeros((n, 6), np.uint8)
    mask[:, 2] = 1
    wref = np.full((n, 6), np.nan)
    wref[:, 2] = -5.0
    return {"t": np.arange(n) * 0.02, "mask": mask, "wrench_ref": wref}


def test_missing_mask_is_reported_as_mask(tmp_path):
    path = write_synthetic(tmp_path / episode_filename(0), seed=0)
    write_labels(path, "adaptive", _label_arrays(), {"recovery": "adaptive"})
    with h5py.File(path, "r+") as f:
        del f["labels/adaptive/mask"]
    with pytest.raises(DemoFormatError, match="labels/adaptive/mask: missing") as ei:
        load_episode(path)
    assert ei.value.field == "labels/adaptive/mask"
    arrays = _label_arrays()
    del arrays["mask"]
    with pytest.raises(DemoFormatError, match="labels/adaptive/mask: missing"):
        write_labels(path, "adaptive", arrays, {})


def test_broken_labels_are_replaced_by_relabelling(tmp_path):
    path = write_synthetic(tmp_path / episode_filename(0), seed=0)
    write_labels(path, "adaptive", _label_arrays(), {"recovery": "adaptive"})
    write_labels(path, "twist", _label_arrays(), {"recovery": "twist"})
    with h5py.File(path, "r+") as f:
        del f["labels/adaptive/mask"]
    fixed = _label_arrays()
    fixed["wrench_ref"][:, 2] = -7.0
    write_labels(path, "adaptive", fixed, {"recovery": "adaptive"})
    ep = load_episode(path)
    assert ep.labels["adaptive"].arrays["wrench_ref"][0, 2] == -7.0
    assert sorted(ep.labels) == ["adaptive", "twist"]
    with h5py.File(path, "r+") as f:  # another method's broken labels are never copied silently
        del f["labels/twist/mask"]
    with pytest.raises(DemoFormatError, match="labels/twist/mask"):
        write_labels(path, "adaptive", fixed, {"recovery": "adaptive"})


# ---------------------------------------------------------------------------------------------
# The figure (slow): two concurrent collects, then a resumed one
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_two_concurrent_collects_then_a_resumed_one_leave_five_distinct_seeds(tmp_path):
    exe = str(Path(sys.executable).parent / "fp-adapter")
    out = str(tmp_path / "D")
    args = ["collect", "--task", "push-and-flip", "--episodes", "2", "--out", out,
            "--image-size", "32", "--json"]
    procs = [subprocess.Popen([exe, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()
    r = subprocess.run([exe, "collect", "--task", "flip", "--episodes", "1", "--out", out,
                        "--image-size", "32", "--json"], capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr.decode()
    r = subprocess.run([exe, "inspect", out, "--verify", "--json"], capture_output=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr.decode()
    rep = json.loads(r.stdout)
    seeds = [load_episode(p).seed for p in list_episodes(out)]
    assert rep["episodes"] == 5 and rep["files"] == 5 and rep["invalid"] == []
    assert sorted(seeds) == [0, 1, 2, 3, 4] and rep["duplicate_seeds"] == []
    assert rep["verify"]["ok"]
