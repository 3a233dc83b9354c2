"""Local-policy checkpoints are hashed (config + weights together), bounded, and shape-checked
from the safetensors header before any network is allocated; the shipped checkpoints pass."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

import fp_adapter.learning.local_checkpoint as lc
from fp_adapter.learning.local_checkpoint import (
    CONFIG_FILE,
    HASH_FIELD,
    WEIGHTS_FILE,
    CheckpointError,
    canonical_json,
    checkpoint_digest,
    load_checkpoint,
    read_config,
    read_weights,
    rehash_checkpoint,
    safetensors_layout,
    save_checkpoint,
    tensors_to_bytes,
)
from fp_adapter.learning.local_dataset import DerivedPhi
from fp_adapter.learning.local_network import LocalPolicyConfig, LocalPolicyNet

ROOT = Path(__file__).resolve().parents[1]
TINY = LocalPolicyConfig(image_size=16, widths=(4, 8, 8, 8), embed_dim=16, history=8, horizon=4,
                         gru_hidden=16, head_hidden=(16, 8), mip_hidden=32,
                         phi_dim=DerivedPhi().dim)


@pytest.fixture()
def ckpt(tmp_path) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "ck", LocalPolicyNet(TINY), DerivedPhi().describe(),
                           {"note": "test"}, "wrist", "synthetic")


def _edit(d: Path, **model) -> None:
    conf = json.loads((d / CONFIG_FILE).read_text())
    conf["model"].update(model)
    (d / CONFIG_FILE).write_text(json.dumps(conf))


def test_canonical_json_and_digest_known_answers():
    assert canonical_json({"b": 1, "a": [1.5, "x", None]}) == b'{"a":[1.5,"x",null],"b":1}'
    conf = {"z": {"y": 2, "x": 0.1}, HASH_FIELD: "ignored", "a": "é"}
    want = hashlib.sha256('{"a":"é","z":{"x":0.1,"y":2}}'.encode() + b"\0" + b"W").hexdigest()
    assert checkpoint_digest(conf, b"W") == want
    assert checkpoint_digest({**conf, HASH_FIELD: "other"}, b"W") == want  # the field itself
    assert checkpoint_digest(conf, b"W2") != want  # the weights are covered
    assert checkpoint_digest({**conf, "a": "e"}, b"W") != want  # and so is the config


def test_saved_checkpoint_carries_a_hash_that_survives_reformatting(ckpt):
    conf = json.loads((ckpt / CONFIG_FILE).read_text())
    assert conf[HASH_FIELD] == checkpoint_digest(conf, (ckpt / WEIGHTS_FILE).read_bytes())
    (ckpt / CONFIG_FILE).write_text(json.dumps(conf, indent=None))  # same content, new layout
    assert read_config(ckpt)["model"] == TINY


def test_a_changed_history_is_refused_naming_the_file(ckpt):
    # history does not change any tensor's shape: only the hash can catch it
    _edit(ckpt, history=16)
    with pytest.raises(CheckpointError, match=rf"{ckpt}/config.json: {HASH_FIELD}: does not "
                                              r"match"):
        load_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match=HASH_FIELD):
        read_config(ckpt)  # resume reads the config alone: checked too


def test_a_checkpoint_without_the_hash_fails_closed_and_says_how_to_rehash(ckpt):
    conf = json.loads((ckpt / CONFIG_FILE).read_text())
    del conf[HASH_FIELD]
    (ckpt / CONFIG_FILE).write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match=rf"{HASH_FIELD}: missing.*rehash_checkpoint\('"
                                              rf"{ckpt}'\)"):
        load_checkpoint(ckpt)
    rehash_checkpoint(ckpt)
    assert load_checkpoint(ckpt)[1]["model"] == TINY


def test_rehash_refuses_weights_that_do_not_match_their_sha(ckpt):
    (ckpt / WEIGHTS_FILE).write_bytes((ckpt / WEIGHTS_FILE).read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(CheckpointError, match="not re-hashing mismatched files"):
        rehash_checkpoint(ckpt)


@pytest.mark.parametrize(("field", "value", "limit"), [
    ("mip_hidden", 100000, 4096), ("history", 10**6, 1000), ("widths", [4, 8, 8, 5000], 1024),
    ("head_hidden", [16, 10**5], 2048), ("phi_dim", 10**5, 4096), ("image_size", 8192, 512)])
def test_every_size_field_has_an_upper_bound(ckpt, field, value, limit):
    _edit(ckpt, **{field: value})
    rehash_checkpoint(ckpt)  # a consistent checkpoint: only the bound can refuse it
    with pytest.raises(CheckpointError, match=rf"config.json: model.{field}: .* exceeds the "
                                              rf"limit of {limit}$"):
        load_checkpoint(ckpt)


def test_sizes_within_the_field_bounds_are_still_capped_in_total(ckpt):
    _edit(ckpt, widths=[1024] * 4, blocks_per_stage=8)  # ~0.4 G parameters, each field legal
    rehash_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match=r"model: describes a network of \d+ parameters, "
                                              r"over the limit of 100000000"):
        load_checkpoint(ckpt)


def test_safetensors_layout_reads_shapes_without_loading():
    data = tensors_to_bytes({"a": torch.zeros(2, 3), "b": torch.arange(4)})
    assert safetensors_layout(data, "x") == {"a": ((2, 3), torch.float32),
                                             "b": ((4,), torch.int64)}
    with pytest.raises(CheckpointError, match="x: file: not a readable safetensors file"):
        safetensors_layout(b"\xff" * 8 + data, "x")
    with pytest.raises(CheckpointError, match="shorter than"):
        safetensors_layout(b"abc", "x")


def test_shapes_are_checked_before_any_tensor_or_network_is_built(ckpt, monkeypatch):
    sd = dict(LocalPolicyNet(TINY).state_dict())
    sd["structure.net.4.weight"] = torch.zeros(3, 3)
    data = tensors_to_bytes(sd)
    (ckpt / WEIGHTS_FILE).write_bytes(data)
    conf = json.loads((ckpt / CONFIG_FILE).read_text())
    conf["weights_sha256"] = hashlib.sha256(data).hexdigest()
    (ckpt / CONFIG_FILE).write_text(json.dumps(conf))
    rehash_checkpoint(ckpt)

    def forbidden(*a, **k):
        raise AssertionError("tensors loaded before the shape check")

    monkeypatch.setattr(lc, "bytes_to_tensors", forbidden)
    with pytest.raises(CheckpointError, match=r"structure\.net\.4\.weight: shape \(3, 3\), the "
                                              r"config's model needs"):
        load_checkpoint(ckpt)


def test_an_oversized_weights_file_is_refused_before_reading(tmp_path):
    f = tmp_path / WEIGHTS_FILE
    f.write_bytes(b"\0" * 1000)
    with pytest.raises(CheckpointError, match=r"file: 1000 bytes, over the limit"):
        read_weights(f, max_bytes=800)
    assert read_weights(f) == b"\0" * 1000


def test_shipped_checkpoints_load_with_their_hashes():
    from fp_adapter.learning.vision_policy import load_checkpoint as load_vision

    d = ROOT / "plugins" / "checkpoints"
    net, cfg = load_checkpoint(d / "local_force_push-and-flip")
    assert cfg["model"].history == 32 and cfg[HASH_FIELD]
    vcfg, _, conf = load_vision(d / "vision_global_push-and-flip")
    assert vcfg.feature_dim == cfg["model"].phi_dim == 128 and conf[HASH_FIELD]
