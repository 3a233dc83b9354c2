"""The reference vision-only global policy: dataset, a 1-epoch smoke training on 2 tiny demos,
checkpoint validation, the plug-in file; end to end on the flip behind ``slow``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from fp_adapter.cli import main
from fp_adapter.data.reader import list_episodes
from fp_adapter.data.schema import episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.learning.local_checkpoint import rehash_checkpoint
from fp_adapter.learning.vision_policy import (
    CheckpointError,
    TrainSettings,
    VisionGlobalPolicy,
    build_dataset,
    load_checkpoint,
    train_vision_policy,
)
from fp_adapter.runtime.controller_types import MotionForceCommand

ROOT = Path(__file__).resolve().parents[1]
SIZE = 32


def _tiny_demo(path: Path, seed: int, duration: float = 2.0, wrist: bool = False) -> None:
    """A synthetic episode: the TCP moves 6 cm along +x at 3 cm/s (1 kHz state) while a red
    square in the 15 Hz global image moves with it (``wrist``: and a wrist image at the same
    times whose brightness falls with time)."""
    rng = np.random.default_rng(seed)
    meta = {"task": "push-and-flip", "backend": "pybullet", "seed": seed, "parameters": {}}
    w = EpisodeWriter(path, meta)
    x0 = 0.5 + 0.02 * rng.standard_normal()
    for i in range(int(duration * 1000) + 1):
        t = i / 1000.0
        pose = [x0 + 0.03 * t, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0]
        w.add_state(t, pose, [0.03, 0, 0, 0, 0, 0], np.zeros(6), np.zeros(7), np.zeros(7), 0.0)
        if i % 20 == 0:  # 50 Hz commands on the TCP's path: commanded = measured
            w.add_command(t, MotionForceCommand(pose=pose, twist=[0.03, 0, 0, 0, 0, 0]))
    for k in range(int(duration * 15) + 1):
        t = k / 15.0
        rgb = np.full((SIZE, SIZE, 3), 90, np.uint8)
        c = int(4 + 20 * t / duration)
        rgb[12:20, c:c + 8] = (220, 40, 40)
        w.add_image("global", t, rgb, None, np.eye(3), np.array([1, 0, 0.5, 1, 0, 0, 0.0]), "test")
        if wrist:
            w.add_image("wrist", t, np.full((SIZE, SIZE, 3), 200 - 60 * k // 15, np.uint8), None,
                        np.eye(3), np.array([0.5, 0, 0.2, 1, 0, 0, 0.0]), "test")
    w.finish(True, {"push": 0.0, "flip": 0.0})


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tiny_demos")
    for k in range(2):
        _tiny_demo(d / episode_filename(k), seed=k)
    return d


def test_dataset_targets_are_future_offsets_of_the_recorded_tcp(demos):
    data = build_dataset(list_episodes(demos), horizon=5, dt=0.1, size=SIZE)
    n = data["images"].shape[0]
    assert data["images"].shape == (n, SIZE, SIZE, 3) and data["deltas"].shape == (n, 5, 6)
    assert n == 2 * 31 and set(data["episode"].tolist()) == {0, 1}
    # 3 cm/s along +x: waypoint k is 3 mm * k ahead, until the episode's end (then held).
    assert np.allclose(data["deltas"][0, :, 0], 0.003 * np.arange(1, 6), atol=1e-6)
    last = data["deltas"][30]
    assert np.allclose(last[:, :3], 0.0, atol=1e-6) and np.allclose(last[:, 3:], 0.0, atol=1e-9)


def test_smoke_training_one_epoch_gives_a_loadable_policy_with_chunk_and_phi(demos, tmp_path):
    out = tmp_path / "ck"
    rep = train_vision_policy(demos, out, TrainSettings(
        epochs=1, batch_size=16, horizon=5, image_size=SIZE, threads=1, val_fraction=0.5),
        progress=False)
    assert rep["episodes"] == 2 and rep["val_episodes"] == 1 and rep["samples"] == 62
    assert np.isfinite(rep["train_loss"]) and np.isfinite(rep["val_loss"])
    assert {p.name for p in out.iterdir()} == {"model.pt", "config.json", "loss.png"}
    assert (out / "loss.png").stat().st_size > 1000
    pol = VisionGlobalPolicy.from_checkpoint(out)
    assert pol.image_size == SIZE and pol.cameras == ("global",) and pol.action_dt == 0.1
    rgb = np.zeros((64, 64, 3), np.uint8)  # another resolution: resized to the trained one
    tcp = np.array([0.5, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0])
    res = pol({"t": 3.0, "tcp_pose": tcp, "images": {"global": {"rgb": rgb}}})
    assert res["poses"].shape == (5, 7) and np.allclose(res["t"], 3.0 + 0.1 * np.arange(1, 6))
    assert np.allclose(np.linalg.norm(res["poses"][:, 3:], axis=1), 1.0)
    assert np.all(np.isfinite(res["poses"])) and np.abs(res["poses"][:, :3] - tcp[:3]).max() < 0.2
    assert res["phi"].shape == (128,) and np.all(np.isfinite(res["phi"]))
    conf = json.loads((out / "config.json").read_text())
    assert conf["training"]["episodes"] == ["episode_000000.h5", "episode_000001.h5"]
    assert conf["action_targets"] == conf["training"]["targets"] == rep["targets"] == "commanded"
    with pytest.raises(ValueError, match="no 'global' image"):
        pol({"t": 0.0, "tcp_pose": tcp, "images": {}})


def test_two_cameras_get_one_tower_each_and_both_reach_the_output(tmp_path):
    """``--camera global+wrist``: the dataset stacks both images along the channels, the net has
    a second tower, and the wrist image changes the chunk (it is not ignored); a single-camera
    net keeps the parameter names of the shipped checkpoints."""
    import torch

    from fp_adapter.learning.vision_policy import VisionMotorNet, VisionPolicyConfig, camera_names

    assert camera_names("global+wrist") == ("global", "wrist")
    for bad in ("", "global+", "wrist+wrist"):
        with pytest.raises(ValueError, match="names joined by"):
            camera_names(bad)
    d = tmp_path / "demos"
    d.mkdir()
    for k in range(2):
        _tiny_demo(d / episode_filename(k), seed=k, wrist=True)
    data = build_dataset(list_episodes(d), horizon=5, dt=0.1, size=SIZE, camera="global+wrist")
    assert data["images"].shape == (62, SIZE, SIZE, 6)
    assert data["images"][0, 0, 0, 3] == 200 and data["images"][0, 14, 6, 0] == 220
    (tmp_path / "g").mkdir()
    _tiny_demo(tmp_path / "g" / episode_filename(0), seed=0)
    with pytest.raises(KeyError, match="no camera 'wrist'"):
        build_dataset(list_episodes(tmp_path / "g"), 5, 0.1, SIZE, camera="global+wrist")
    out = tmp_path / "ck"
    train_vision_policy(d, out, TrainSettings(epochs=1, horizon=5, image_size=SIZE, threads=1,
                                              val_fraction=0.0, camera="global+wrist"),
                        progress=False)
    pol = VisionGlobalPolicy.from_checkpoint(out)
    assert pol.cameras == ("global", "wrist")
    assert any(k.startswith("extra_convs.0.") for k in pol.model.state_dict())
    tcp = np.array([0.5, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0])
    g = np.full((SIZE, SIZE, 3), 90, np.uint8)
    a = pol({"t": 0.0, "tcp_pose": tcp, "images": {"global": {"rgb": g},
                                                   "wrist": {"rgb": np.zeros_like(g)}}})
    b = pol({"t": 0.0, "tcp_pose": tcp, "images": {"global": {"rgb": g},
                                                   "wrist": {"rgb": np.full_like(g, 255)}}})
    assert not np.allclose(a["phi"], b["phi"])
    with pytest.raises(ValueError, match="no 'wrist' image"):
        pol({"t": 0.0, "tcp_pose": tcp, "images": {"global": {"rgb": g}}})
    from fp_adapter.learning.force_global_policy import demo_observations

    obs = demo_observations(list_episodes(d)[:1], "global+wrist", every=10)
    assert [o["t"] for o in obs] == pytest.approx([0.0, 10 / 15, 20 / 15, 30 / 15])
    assert all(set(o["images"]) == {"global", "wrist"} for o in obs)
    assert obs[1]["images"]["wrist"]["rgb"][0, 0, 0] == 200 - 60 * 10 // 15
    one = VisionMotorNet(VisionPolicyConfig(image_size=SIZE))
    assert not any(k.startswith("extra_convs") for k in one.state_dict())
    with pytest.raises(ValueError, match="expected 3 image channels"):
        one(torch.zeros(1, 6, SIZE, SIZE), torch.zeros(1, 9))


@pytest.fixture(scope="module")
def checkpoint(demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ck")
    train_vision_policy(demos, out, TrainSettings(epochs=1, horizon=5, image_size=SIZE,
                                                  threads=1, val_fraction=0.0), progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_checkpoint_validation_names_file_and_field(checkpoint, tmp_path):
    cfg, model, conf = load_checkpoint(checkpoint / "config.json")
    assert cfg.horizon == 5 and conf["format"] == "fp_adapter.vision_global"
    bad = _copy(checkpoint, tmp_path / "field")
    c = json.loads((bad / "config.json").read_text())
    c["config"]["image_size"] = "large"
    (bad / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match=r"field/config.json: config.image_size: expected "
                                              r"int, got 'large'"):
        load_checkpoint(bad)
    bad = _copy(checkpoint, tmp_path / "std")
    c = json.loads((bad / "config.json").read_text())
    c["config"]["delta_std"] = [1.0, 0.0, 1, 1, 1, 1]
    (bad / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match="config.delta_std: values must be > 0"):
        load_checkpoint(bad)
    bad = _copy(checkpoint, tmp_path / "sha")
    (bad / "model.pt").write_bytes((bad / "model.pt").read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CheckpointError, match=r"sha/model.pt: sha256: does not match config.json"):
        load_checkpoint(bad)
    bad = _copy(checkpoint, tmp_path / "arch")
    c = json.loads((bad / "config.json").read_text())
    c["config"]["feature_dim"] = 64
    (bad / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match=r"arch/config.json: checkpoint_sha256: does not "
                                              r"match"):
        load_checkpoint(bad)  # an edited config no longer matches its hash
    rehash_checkpoint(bad)
    with pytest.raises(CheckpointError, match=r"model.pt: state_dict.trunk.2.weight: shape"):
        load_checkpoint(bad)  # a consistently hashed config that disagrees with the weights
    with pytest.raises(CheckpointError, match=r"empty/config.json: file: missing"):
        load_checkpoint(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="junk/config.json: file: not valid JSON"):
        load_checkpoint(tmp_path / "junk")


def test_config_hash_and_size_limits(checkpoint, tmp_path):
    """A changed normalisation (same shapes) is refused by the hash; sizes have upper bounds
    that name the field and the limit, checked before any network is built."""
    bad = _copy(checkpoint, tmp_path / "norm")
    c = json.loads((bad / "config.json").read_text())
    c["config"]["pos_mean"] = [0.0, 0.0, 0.0]
    (bad / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match=r"norm/config.json: checkpoint_sha256"):
        load_checkpoint(bad)
    for key, value, limit in (("feature_dim", 100000, "4096"), ("channels", [16, 32, 32, 5000],
                                                                 "1024"),
                              ("horizon", 10**6, "1000"), ("image_size", 4096, "512")):
        bad = _copy(checkpoint, tmp_path / key)
        c = json.loads((bad / "config.json").read_text())
        c["config"][key] = value
        (bad / "config.json").write_text(json.dumps(c))
        rehash_checkpoint(bad)  # consistently hashed: the bound alone must refuse it
        with pytest.raises(CheckpointError, match=rf"config.json: config.{key}: .* exceeds the "
                                                  rf"limit of {limit}"):
            load_checkpoint(bad)
    legacy = _copy(checkpoint, tmp_path / "legacy")
    c = json.loads((legacy / "config.json").read_text())
    del c["checkpoint_sha256"]
    (legacy / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match=r"checkpoint_sha256: missing.*rehash_checkpoint"):
        load_checkpoint(legacy)  # fails closed, saying how to re-hash
    rehash_checkpoint(legacy)
    assert load_checkpoint(legacy)[0].horizon == 5


def test_pickled_code_is_refused(checkpoint, tmp_path):
    """weights_only loading: a model.pt carrying an arbitrary object does not unpickle."""
    import hashlib

    import torch

    bad = _copy(checkpoint, tmp_path / "pickle")
    torch.save({"x": os.system}, bad / "model.pt")
    c = json.loads((bad / "config.json").read_text())
    c["weights_sha256"] = hashlib.sha256((bad / "model.pt").read_bytes()).hexdigest()
    (bad / "config.json").write_text(json.dumps(c))
    rehash_checkpoint(bad)
    with pytest.raises(CheckpointError, match="model.pt: file: not a weights-only torch file"):
        load_checkpoint(bad)


def test_vision_plugin_file_runs_under_wrap(checkpoint, capsys):
    rc = main(["wrap", str(ROOT / "plugins" / "vision_global.py"), "--task", "flip",
               "--option", f"checkpoint={checkpoint}", "--max-seconds", "0.5", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    res = json.loads(out.out)
    assert res["policy"] == "vision-global" and res["privileged"] is False
    assert res["validation"]["phi_dim"] == 128 and res["validation"]["phi_derived"] is False
    assert res["validation"]["waypoints"] == 5
    rc = main(["wrap", str(ROOT / "plugins" / "vision_global.py"), "--option",
               f"checkpoint={checkpoint}/nowhere"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nowhere/config.json: file: missing" in err[0]
    assert "policy 'vision-global'" in err[0]


def test_train_global_command(demos, tmp_path, capsys):
    assert main(["train-global", str(demos), "--out", str(tmp_path / "c"), "--epochs", "1",
                 "--horizon", "3", "--image-size", str(SIZE), "--threads", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["epochs"] == 1 and Path(rep["loss_png"]).exists()
    assert main(["train-global", str(tmp_path), "--out", str(tmp_path / "d")]) == 2
    assert "no episode files" in capsys.readouterr().err


@pytest.mark.slow
def test_shipped_vision_policy_reaches_and_pushes_on_flip(capsys):
    """The figure: the shipped checkpoint through `wrap --task flip --trials 2`."""
    rc = main(["wrap", str(ROOT / "plugins" / "vision_global.py"), "--task", "flip",
               "--trials", "2", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["method"] == "global+scheduler" and res["trials"] == 2
    assert res["stages"]["push"] >= 0.5, res["stages"]
