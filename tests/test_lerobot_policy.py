"""`--policy lerobot:PATH` without LeRobot installed: the mapping of observations and actions,
with a small fake of the two LeRobot entry points it calls (`get_policy_class(...)
.from_pretrained` and `make_pre_post_processors`). Real LeRobot runs in
examples/lerobot_act/ (its own environment)."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest
import torch

from fp_adapter.data.lerobot_export import ENV_KEY, STATE_KEY, image_key
from fp_adapter.serving.lerobot_policy import LeRobotCheckpointAdapter, chunk_from_actions
from fp_adapter.serving.serve import sample_observation


class FakeACT(torch.nn.Module):
    """Records its batch; predicts 4 unnormalised-by-2 actions with quaternions of norm 0.76 and
    the far-hemisphere sign, and prints while loading (as LeRobot does). Its "decoder output",
    the input of ``model.action_head``, is (1, 4, 3): row k = (k, z, 1) with z the state's z."""

    name = "act"

    def __init__(self):
        super().__init__()
        self.model = torch.nn.Module()
        self.model.action_head = torch.nn.Identity()
        feat = types.SimpleNamespace
        self.config = types.SimpleNamespace(input_features={
            STATE_KEY: feat(shape=(8,)), ENV_KEY: feat(shape=(6,)),
            image_key("global"): feat(shape=(3, 32, 32))})
        self.batches, self.resets = [], 0

    @classmethod
    def from_pretrained(cls, path):
        print("Loading weights from local directory")  # must not reach stdout
        return cls()

    def reset(self):
        self.resets += 1

    def predict_action_chunk(self, batch):
        self.batches.append(batch)
        s = batch[STATE_KEY][0]  # (8,) "normalised" (halved) state
        a = s.repeat(4, 1)
        a[:, 2] += 0.0005 * torch.arange(1, 5)
        a[:, 3:7] *= -0.76
        k = torch.arange(4.0)[:, None]
        self.model.action_head(torch.cat([k, s[2].expand(4, 1), torch.ones(4, 1)], 1)[None])
        return a[None]


@pytest.fixture()
def fake_lerobot(monkeypatch, tmp_path):
    def make_pre_post_processors(config, pretrained_path, **overrides):
        assert overrides["preprocessor_overrides"]["device_processor"] == {"device": "cpu"}

        def pre(obs):
            return {k: (v[None] * 0.5 if torch.is_tensor(v) else v) for k, v in obs.items()}

        return pre, lambda action: action * 2.0

    factory = types.ModuleType("lerobot.policies.factory")
    factory.get_policy_class = lambda name: {"act": FakeACT}[name]
    factory.make_pre_post_processors = make_pre_post_processors
    for name in ("lerobot", "lerobot.policies"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "lerobot.policies.factory", factory)
    ckpt = tmp_path / "pretrained_model"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "act"}))
    return ckpt


def test_checkpoint_adapter_maps_observation_and_actions(fake_lerobot, capsys):
    ad = LeRobotCheckpointAdapter(fake_lerobot)
    assert capsys.readouterr().out == ""  # LeRobot's chatter went to stderr
    assert ad.cameras == ("global",) and ad.image_size == 32
    obs = sample_observation(32)
    obs["tcp_pose"][3:] *= -1.0  # the far hemisphere: the state must not flip with it
    out = ad.infer(obs)
    batch = ad.target.batches[-1]
    assert set(batch) == {STATE_KEY, ENV_KEY, image_key("global"), "task"}  # no wrist camera
    assert batch["task"] == "push-and-flip"
    assert np.allclose(batch[STATE_KEY][0, 3:7].numpy() * 2, [0, 1, 0, 0])  # hemisphere
    assert np.allclose(batch[ENV_KEY][0].numpy() * 2, obs["wrench"])
    assert batch[image_key("global")].shape == (1, 3, 32, 32)
    # postprocessed (x2), normalised, in the observation's hemisphere, due at (k+1) * dt
    assert np.allclose(out["t_rel"], [0.1, 0.2, 0.3, 0.4])
    assert np.allclose(np.linalg.norm(out["poses"][:, 3:], axis=1), 1.0)
    assert np.all(out["poses"][:, 3:] @ obs["tcp_pose"][3:] > 0)
    assert np.allclose(out["poses"][:, 2], 0.2 + 0.001 * np.arange(1, 5), atol=1e-6)
    # φ: the action head's input, averaged over the chunk (the "normalised" z is 0.1)
    assert ad.phi_module == "model.action_head"
    assert np.allclose(out["phi"], [1.5, 0.1, 1.0], atol=1e-6)
    ad.reset()
    assert ad.target.resets == 1


def test_checkpoint_adapter_phi_module_option(fake_lerobot):
    derived = LeRobotCheckpointAdapter(fake_lerobot, phi_module="none")
    assert derived.phi_module is None and "phi" not in derived.infer(sample_observation(32))
    with pytest.raises(ValueError, match="phi_module='model.encoder'.*'encoder'"):
        LeRobotCheckpointAdapter(fake_lerobot, phi_module="model.encoder")


def test_policy_spec_reaches_the_adapter_through_find_policy(fake_lerobot):
    from fp_adapter.evaluation.wrap import find_policy
    from fp_adapter.plugins.global_policy import PolicyContext

    cand, module, info = find_policy(None, f"lerobot:{fake_lerobot}", None)
    assert module is None and info is None and cand.kind == "spec"
    assert cand.name.startswith("lerobot-") and cand.source == f"lerobot:{fake_lerobot}"
    ad = cand.build(PolicyContext("push-and-flip", "pybullet", {"action_dt": "0.05"}))
    assert isinstance(ad, LeRobotCheckpointAdapter) and ad.action_dt == 0.05


def test_spec_label_names_the_training_run_and_its_step():
    from fp_adapter.serving.policy_specs import spec_label

    assert spec_label("lerobot:outputs/act/checkpoints/last/pretrained_model") == "lerobot-act-last"
    assert spec_label("lerobot:outputs/act/checkpoints/002000/pretrained_model") == \
        "lerobot-act-002000"
    assert spec_label("lerobot:~/ckpt/my_act") == "lerobot-my_act"
    assert spec_label("ws://10.0.0.2:8000/") == "openpi-10.0.0.2-8000"


def test_chunk_from_actions_refuses_what_it_cannot_fix():
    obs = sample_observation(16)
    from fp_adapter.runtime.action_chunk import ChunkError

    with pytest.raises(ChunkError, match=r"shape \(3, 6\)"):
        chunk_from_actions(np.zeros((3, 6)), obs, 0.1)
    bad = np.tile(np.r_[obs["tcp_pose"], 0.0], (2, 1))
    bad[1, 3:7] = 0.01
    with pytest.raises(ChunkError, match="too small"):
        chunk_from_actions(bad, obs, 0.1)


def test_missing_lerobot_says_how_to_serve_instead(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "lerobot", None)
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(RuntimeError, match="fp-adapter serve lerobot:"):
        LeRobotCheckpointAdapter(tmp_path)
