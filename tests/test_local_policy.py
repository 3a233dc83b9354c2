"""The local force policy: network, dataset windows, training, checkpoints and real-time inference.

Synthetic labelled episodes (a TCP sliding along x that presses down on a surface from 0.6 s on)
and a tiny network configuration keep every test to a few seconds on two cores.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fp_adapter.data.labels import write_labels
from fp_adapter.data.reader import list_episodes, load_episode
from fp_adapter.data.schema import DemoFormatError, episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.learning.local_checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    load_checkpoint,
    rehash_checkpoint,
    save_checkpoint,
    tensors_to_bytes,
)
from fp_adapter.learning.local_dataset import (
    DerivedPhi,
    PolicyPhi,
    PoseStream,
    action_targets,
    compute_stats,
    episode_frames,
    episode_observation,
    hold_index,
    load_dataset,
    proprio_features,
    split_episodes,
)
from fp_adapter.learning.local_inference import LocalForcePolicy, fold_batchnorm
from fp_adapter.learning.local_network import (
    LocalPolicyConfig,
    LocalPolicyNet,
    LossWeights,
    local_policy_losses,
    rot6d_to_matrix,
)
from fp_adapter.learning.training import TrainConfig, evaluate, train
from fp_adapter.plugins.global_policy import derive_phi
from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.runtime.policies import LocalAction, Observation
from fp_adapter.spatial import (
    axis_angle_to_matrix,
    frame_with_z,
    matrices_to_rot6d,
    matrix_to_quat,
    quat_to_matrix,
)

TINY = LocalPolicyConfig(image_size=16, widths=(4, 8, 8, 8), embed_dim=16, history=8, horizon=4,
                         gru_hidden=16, head_hidden=(16, 8), mip_hidden=32,
                         phi_dim=DerivedPhi().dim)
DOWN = frame_with_z([0.0, 0.0, -1.0])  # TCP z (and the IF z while pressing) points down
T_CONTACT = 0.6


def _tcp(t: float) -> np.ndarray:
    R = axis_angle_to_matrix([0.0, 0.0, 1.0], 0.3 * t) @ DOWN
    return np.concatenate([[0.5 + 0.02 * t, 0.01 * math.sin(3 * t), 0.1], matrix_to_quat(R)])


def _force(t: float, seed: int) -> float:
    return 0.0 if t < T_CONTACT else 8.0 + seed + 2.0 * math.sin(4 * t)


def _img(k: int, contact: bool, size: int = 16) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    base = 200 if contact else 40
    return np.stack([(xx * 9 + k) % 256, (yy * 9) % 256, np.full_like(xx, base)],
                    axis=-1).astype(np.uint8)


def write_labelled_episode(path: Path, seed: int = 0, duration: float = 1.6,
                           imitation_from_s: float | None = None) -> Path:
    """1 kHz state, 15 Hz 'global' and 'wrist' cameras, 50 Hz labels ('synthetic') in world
    axes: surface mode with mask z and the measured force while pressing, free before;
    ``imitation_from_s``: the meta of a recovery demonstration."""
    meta = {"task": "synthetic-press", "backend": "none", "seed": seed, "parameters": {}}
    if imitation_from_s is not None:
        meta["imitation_from_s"] = imitation_from_s
    n = int(round(duration * 1000))
    with EpisodeWriter(path, meta) as w:
        for k in range(n):
            t = k * 1e-3
            f = _force(t, seed)
            w.add_state(t, _tcp(t), np.zeros(6), np.array([0.1, 0.0, -f, 0.0, 0.0, 0.0]),
                        np.zeros(7), np.zeros(7), 0.0)
            # a command per tick at the TCP: commanded targets equal the measured poses
            w.add_command(t, MotionForceCommand(pose=_tcp(t)), target_hold=False)
        K = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
        for k in range(int(duration * 15)):
            t = k / 15.0
            for cam in ("global", "wrist"):
                w.add_image(cam, t, _img(k + (5 if cam == "wrist" else 0), t >= T_CONTACT), None,
                            K, _tcp(t), "synthetic")
        w.finish(True, {})
    t = np.arange(0.0, duration - 1e-3, 0.02)
    contact = t >= T_CONTACT
    R = np.stack([DOWN if c else quat_to_matrix(_tcp(tt)[3:])
                  for tt, c in zip(t, contact, strict=True)])
    mask = np.zeros((len(t), 6), np.uint8)
    mask[contact, 2] = 1
    wref = np.full((len(t), 6), np.nan)
    wref[contact, 2] = [_force(tt, seed) for tt in t[contact]]
    write_labels(path, "synthetic", {
        "t": t, "R": R, "rot6d": matrices_to_rot6d(R), "mask": mask, "wrench_ref": wref,
        "mode": np.where(contact, "surface", "free"),
        "power_source": np.where(contact, "dissipative", "none")}, {"frame": "world"})
    return path


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: tiny tensors gain nothing from two, and a busy 2-core machine makes
    two threads spin (the timings of these tests would vary tenfold)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("lp_demos")
    for i in range(3):
        write_labelled_episode(d / episode_filename(i), seed=i)
    return d


@pytest.fixture(scope="module")
def dataset(episodes):
    paths = list_episodes(episodes)
    return load_dataset(paths, "synthetic", TINY.image_size, TINY.history, TINY.horizon,
                        DerivedPhi(), phi_max_age=0.3)


def _net(ds=None, seed: int = 0) -> LocalPolicyNet:
    torch.manual_seed(seed)
    net = LocalPolicyNet(TINY)
    if ds is not None:
        net.set_stats({k: (torch.from_numpy(m), torch.from_numpy(s))
                       for k, (m, s) in compute_stats(ds).items()})
    return net


def _fast_cfg(**kw) -> TrainConfig:
    base = dict(epochs=1, batch_size=32, lr=1e-3, label_method="synthetic", threads=1,
                val_fraction=0.34, eval_batch_size=64, phi_max_age=0.3)
    base.update(kw)
    return TrainConfig(**base)


# -- dataset windows ----------------------------------------------------------------------------
def test_no_sample_comes_from_a_recovery_demonstrations_deliberate_error(episodes, tmp_path):
    """A recovery demonstration (meta imitation_from_s = 0.9 s) gives the local and the
    vision-global datasets the samples of the plain episode from 0.9 s on, the same ones, and
    none before; its proprioception history still reaches back before 0.9 s."""
    from fp_adapter.learning.vision_policy import build_dataset

    rec = write_labelled_episode(tmp_path / episode_filename(0), seed=0, imitation_from_s=0.9)
    plain = list_episodes(episodes)[0]
    assert load_episode(rec).imitation_from_s == 0.9 and load_episode(plain).imitation_from_s == 0
    a, b = (load_dataset([p], "synthetic", TINY.image_size, TINY.history, TINY.horizon,
                         DerivedPhi(), phi_max_age=0.3).episodes[0] for p in (rec, plain))
    later = b.t >= 0.9 - 1e-9
    assert a.t.min() >= 0.9 - 1e-9 and np.array_equal(a.t, b.t[later]) and 0 < len(a.t) < len(b.t)
    np.testing.assert_array_equal(a.actions, b.actions[later])
    np.testing.assert_array_equal(a.proprio, b.proprio[later])
    assert np.abs(a.proprio[0, 0, :3]).max() > 0, "the history reaches back before 0.9 s"
    va, vb = (build_dataset([p], horizon=3, dt=0.1, size=16) for p in (rec, plain))
    assert va["t"].min() >= 0.9 and np.array_equal(va["t"], vb["t"][vb["t"] >= 0.9])
    np.testing.assert_array_equal(va["deltas"], vb["deltas"][vb["t"] >= 0.9])
    for bad in (-0.5, float("nan"), "1"):
        with pytest.raises(ValueError, match=r"meta\.imitation_from_s: (must be a finite|non-fin)"):
            write_labelled_episode(tmp_path / episode_filename(1), imitation_from_s=bad)


def test_hold_index_takes_the_latest_sample_at_or_before():
    times = np.array([0.0, 0.1, 0.2])
    assert hold_index(times, np.array([-1.0, 0.0, 0.05, 0.1, 0.19999, 0.2, 5.0])).tolist() == [
        0, 0, 0, 1, 1, 2, 2]


def test_proprio_and_actions_are_relative_to_the_tcp_at_t():
    t = np.arange(0.0, 1.0, 0.001)
    R = axis_angle_to_matrix([0, 0, 1], 0.7) @ DOWN
    p = np.stack([0.3 + 0.1 * t, np.zeros_like(t), np.full_like(t, 0.2)], axis=1)
    pose7 = np.concatenate([p, np.tile(matrix_to_quat(R), (len(t), 1))], axis=1)
    wrench = np.tile([1.0, 2.0, -5.0, 0.1, 0.0, 0.0], (len(t), 1))
    st = PoseStream.from_pose7(t, pose7, wrench)
    pro = proprio_features(st, np.array([0.5]), history=4, dt=0.02)
    assert pro.shape == (1, 4, 18) and pro.dtype == np.float32
    # the oldest step is 60 ms earlier: 6 mm behind along world x, expressed in TCP(t) axes
    np.testing.assert_allclose(pro[0, 0, :3], R.T @ [-0.006, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(pro[0, -1, :9], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(pro[0, -1, 9:12], R.T @ [1.0, 2.0, -5.0], atol=1e-5)
    np.testing.assert_allclose(pro[0, -1, 15:], R.T @ [0, 0, 1.0], atol=1e-6)  # world up
    act = action_targets(st, np.array([0.5]), horizon=3, dt=0.02)
    np.testing.assert_allclose(act[0, :, :3], [R.T @ [0.002 * j, 0, 0] for j in (1, 2, 3)],
                               atol=1e-6)
    # before the stream starts the history is held at its first sample
    early = proprio_features(st, np.array([0.0]), history=4, dt=0.02)
    np.testing.assert_allclose(early[0, :, :3], 0.0, atol=1e-9)


def test_dataset_targets_follow_the_labels(dataset):
    ep = dataset.episodes[0]
    contact = ep.t >= T_CONTACT
    assert ep.frame_valid.tolist() == contact.tolist()
    assert (ep.mask[:, 2] == contact).all() and not ep.mask[:, [0, 1, 3, 4, 5]].any()
    assert np.isnan(ep.wrench[~contact]).all() and np.isfinite(ep.wrench[contact, 2]).all()
    # world-axes label frames are re-expressed relative to the TCP at each label time
    i = int(np.argmax(contact))
    R_tcp = quat_to_matrix(_tcp(ep.t[i])[3:])
    np.testing.assert_allclose(ep.frame_R[i], R_tcp.T @ DOWN, atol=1e-5)
    # the wrist frame of a sample is the latest one at or before it
    assert ep.image_index[i] == int(np.floor(ep.t[i] * 15 + 1e-9))


def test_derived_phi_is_the_adapters_derive_phi_of_the_demo_path(episodes):
    path = list_episodes(episodes)[0]
    ep = load_episode(path)
    frames = episode_frames(ep)
    tj, phi = DerivedPhi().episode_phi(ep, frames)
    assert phi.shape == (len(ep.cameras["global"]), DerivedPhi().dim)
    j = 9
    obs = episode_observation(ep, frames, float(tj[j]))
    from fp_adapter.runtime.action_chunk import ActionChunk

    ct = tj[j] + 0.1 * np.arange(10)
    chunk = ActionChunk(t=ct, poses=np.stack([_tcp(min(c, ep.state.t[-1])) for c in ct]),
                        t_obs=float(tj[j]))
    np.testing.assert_allclose(phi[j], derive_phi(obs, chunk), atol=2e-5)


def test_policy_phi_runs_the_frozen_policy_per_global_frame(episodes):
    from fp_adapter.runtime.action_chunk import ActionChunk

    calls = []

    class Policy:
        def reset(self):
            calls.clear()

        def __call__(self, obs):
            calls.append(obs.t)
            assert "global" in obs.extra["images"]
            return ActionChunk(t=np.array([obs.t + 0.1]), poses=obs.tcp_pose[None], t_obs=obs.t,
                               phi=np.array([obs.t, 1.0, 2.0]))

    src = PolicyPhi(Policy(), "stub")
    ep = load_episode(list_episodes(episodes)[0])
    tj, phi = src.episode_phi(ep, episode_frames(ep))
    assert src.dim == 3 and len(calls) == len(tj)
    np.testing.assert_allclose(phi[:, 0], tj, atol=1e-6)


def test_split_is_by_episode_and_seeded():
    paths = [Path(f"episode_{i:06d}.h5") for i in range(50)]
    tr, va = split_episodes(paths, 0.2, seed=3)
    assert len(tr) == 40 and len(va) == 10 and not set(tr) & set(va)
    assert split_episodes(paths, 0.2, seed=3) == (tr, va)
    assert split_episodes(paths, 0.2, seed=4)[1] != va


def test_missing_labels_name_the_file(episodes):
    path = list_episodes(episodes)[0]
    with pytest.raises(DemoFormatError, match=rf"{path.name}: labels/adaptive: missing"):
        load_dataset([path], "adaptive", 16, 8, 4, DerivedPhi())


# -- the network --------------------------------------------------------------------------------
def test_shapes_and_dtypes(dataset):
    net = _net(dataset).eval()
    b = dataset.batch(np.arange(5), np.random.default_rng(0))
    assert b["image"].dtype == torch.uint8 and b["image"].shape == (5, 3, 16, 16)
    with torch.no_grad():
        out = net.predict(b["image"], b["proprio"], b["phi"])
    assert out["frame_R"].shape == (5, 3, 3) and out["frame_pos"].shape == (5, 3)
    assert out["wrench"].shape == (5, 6) and out["mask_prob"].shape == (5, 6)
    assert out["actions"].shape == (5, TINY.horizon, 9) and out["gates"].shape == (5, 3, 16)
    assert all(v.dtype == torch.float32 for v in out.values())
    R = out["frame_R"]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5,
                               rtol=0)
    torch.testing.assert_close(out["gates"].sum(dim=1), torch.ones(5, 16))
    assert ((out["mask_prob"] > 0) & (out["mask_prob"] < 1)).all()


def test_mip_inference_is_exactly_two_passes(dataset):
    net = _net(dataset).eval()
    seen = []
    hook = net.action.net.register_forward_hook(lambda m, i, o: seen.append((i[0], o)))
    b = dataset.batch(np.arange(3), np.random.default_rng(0))
    with torch.no_grad():
        out = net.predict(b["image"], b["proprio"], b["phi"])
    hook.remove()
    assert len(seen) == 2
    n = TINY.horizon * 9
    (in0, out0), (in1, out1) = seen
    assert torch.equal(in0[:, -1], torch.zeros(3)) and torch.equal(in0[:, -1 - n:-1],
                                                                   torch.zeros(3, n))
    assert torch.allclose(in1[:, -1], torch.full((3,), TINY.mip_t_star))
    assert torch.equal(in1[:, -1 - n:-1], out0)  # the second pass refines the first
    torch.testing.assert_close(out["actions"], net.denorm("action", out1.view(3, -1, 9)))


def test_rot6d_round_trip():
    R = torch.from_numpy(axis_angle_to_matrix([1.0, 2.0, 0.5], 2.0)).float()[None]
    torch.testing.assert_close(rot6d_to_matrix(torch.cat([R[:, :, 0], R[:, :, 1]], 1)), R)


def test_gradients_reach_every_parameter(dataset):
    net = _net(dataset).train()
    b = dataset.batch(np.arange(0, len(dataset), 3)[:32], np.random.default_rng(0), 2)
    assert b["frame_valid"].sum() > 0 and b["frame_valid"].sum() < len(b["frame_valid"])
    losses = local_policy_losses(net, b, LossWeights(), torch.Generator().manual_seed(0))
    losses["total"].backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().sum()) > 0.0, name
    # each head is reached by its own term
    for term, prefix in (("act", "action."), ("mask", "structure."), ("wrench", "structure."),
                         ("frame", "structure.")):
        net.zero_grad()
        local_policy_losses(net, b, LossWeights(), torch.Generator().manual_seed(0))[term].backward()
        g = sum(float(p.grad.abs().sum()) for n, p in net.named_parameters()
                if n.startswith(prefix) and p.grad is not None)
        assert g > 0.0, term


def test_overfits_a_tiny_dataset(dataset):
    ep_ds = type(dataset)([dataset.episodes[0]], dataset.phi_max_age)
    net = _net(ep_ds).train()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    first = None
    for _ in range(250):
        b = ep_ds.batch(rng.choice(len(ep_ds), 16, replace=False), rng)
        loss = local_policy_losses(net, b, LossWeights(mask=1.0), gen)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = float(loss.detach()) if first is None else first
    m = evaluate(net, ep_ds, 64)
    assert m["loss.total"] < 0.2 * first
    assert m["mask_acc_min"] > 0.97
    assert m["force_axis_err_deg_median"] < 10.0
    assert m["force_err_rel"] < 0.15


# -- checkpoints --------------------------------------------------------------------------------
def _save(dataset, d: Path) -> LocalPolicyNet:
    net = _net(dataset, seed=1).eval()
    save_checkpoint(d, net, DerivedPhi().describe(), {"note": "test"}, "wrist", "synthetic")
    return net


def test_save_load_round_trip_gives_identical_outputs(dataset, tmp_path):
    net = _save(dataset, tmp_path / "ck")
    loaded, cfg = load_checkpoint(tmp_path / "ck")
    assert cfg["model"] == TINY and cfg["phi"]["source"] == "derived"
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "ck").iterdir())
    b = dataset.batch(np.arange(10), np.random.default_rng(0))
    with torch.no_grad():
        a, c = net.predict(b["image"], b["proprio"], b["phi"]), loaded.predict(
            b["image"], b["proprio"], b["phi"])
    for k in a:
        assert torch.equal(a[k], c[k]), k
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k


def _rehash(d: Path, data: bytes) -> None:
    import hashlib

    (d / WEIGHTS_FILE).write_bytes(data)
    cfg = json.loads((d / CONFIG_FILE).read_text())
    cfg["weights_sha256"] = hashlib.sha256(data).hexdigest()
    (d / CONFIG_FILE).write_text(json.dumps(cfg))
    rehash_checkpoint(d)  # a consistent checkpoint (config hash included) with these weights


def test_checkpoint_of_the_wrong_shape_names_the_tensor(dataset, tmp_path):
    d = tmp_path / "ck"
    net = _save(dataset, d)
    cfg = json.loads((d / CONFIG_FILE).read_text())
    cfg["model"]["widths"] = [8, 8, 8, 8]  # config and weights disagree
    (d / CONFIG_FILE).write_text(json.dumps(cfg))
    rehash_checkpoint(d)  # past the config hash, to the shape check
    with pytest.raises(CheckpointError, match=r"model\.safetensors: vision\.\S+: shape"):
        load_checkpoint(d)
    _save(dataset, d)
    sd = dict(net.state_dict())
    sd["structure.net.4.weight"] = torch.zeros(3, 3)
    _rehash(d, tensors_to_bytes(sd))
    with pytest.raises(CheckpointError, match=r"structure\.net\.4\.weight: shape \(3, 3\)"):
        load_checkpoint(d)
    del sd["structure.net.4.weight"]
    _rehash(d, tensors_to_bytes(sd))
    with pytest.raises(CheckpointError, match=r"structure\.net\.4\.weight: missing tensor"):
        load_checkpoint(d)
    sd = dict(net.state_dict())
    sd["action_std"] = torch.zeros_like(sd["action_std"])
    _rehash(d, tensors_to_bytes(sd))
    with pytest.raises(CheckpointError, match="action_std"):
        load_checkpoint(d)


def test_corrupted_checkpoint_files_raise_clear_errors(dataset, tmp_path):
    d = tmp_path / "ck"
    _save(dataset, d)
    data = (d / WEIGHTS_FILE).read_bytes()
    (d / WEIGHTS_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: file: SHA-256"):
        load_checkpoint(d)
    _rehash(d, b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match=r"model\.safetensors: file: not a readable"):
        load_checkpoint(d)
    (d / CONFIG_FILE).write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: file: not JSON"):
        load_checkpoint(d)
    (d / CONFIG_FILE).write_text(json.dumps({"format": "something.else", "version": 1}))
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(d)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nowhere")
    # the weights are not a pickle: loading never executes code (safetensors only)
    assert not (d / WEIGHTS_FILE).read_bytes().startswith(b"\x80")


# -- training -----------------------------------------------------------------------------------
def _weights(d: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(d / WEIGHTS_FILE))


@pytest.fixture(scope="module")
def trained(episodes, tmp_path_factory) -> tuple[Path, dict]:
    """A 2-epoch run (seed 0) on the synthetic episodes."""
    d = tmp_path_factory.mktemp("lp_run") / "a"
    return d, train(episodes, d, _fast_cfg(epochs=2), TINY, progress=False)


def test_train_writes_a_complete_checkpoint_and_is_deterministic(episodes, trained, tmp_path):
    run_a, a = trained
    assert a["train_episodes"] == 2 and a["val_episodes"] == 1 and a["steps"] > 0
    for f in ("config.json", "model.safetensors", "train_state.json",
              "train_state.safetensors", "metrics.json", "loss_curves.png"):
        assert (run_a / f).is_file(), f
    cfg = json.loads((run_a / "config.json").read_text())
    assert cfg["model"]["phi_dim"] == TINY.phi_dim and cfg["training"]["epochs_done"] == 2
    assert cfg["features"]["action_targets"] == "commanded"  # the default, recorded
    assert cfg["training"]["settings"]["targets"] == "commanded"
    assert set(a["final_val"]) >= {"mask_acc", "force_axis_err_deg_median", "force_err_rel"}
    assert (run_a / "loss_curves.png").read_bytes()[:4] == b"\x89PNG"
    train(episodes, tmp_path / "b", _fast_cfg(epochs=2), TINY, progress=False)
    wa, wb = _weights(run_a), _weights(tmp_path / "b")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = train(episodes, tmp_path / "c", _fast_cfg(epochs=1, seed=1), TINY, progress=False)
    wc = _weights(tmp_path / "c")
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)
    assert c["final_val"]["samples"] > 0
    with pytest.raises(ValueError, match="resume"):
        train(episodes, run_a, _fast_cfg(epochs=2), TINY, progress=False)


def test_resume_continues_to_the_same_weights(episodes, trained, tmp_path, monkeypatch):
    full = trained[0]
    import fp_adapter.learning.training as tr

    real = tr.plot_curves

    def interrupted(history, out_png):  # the run dies after epoch 1 was saved
        real(history, out_png)
        raise KeyboardInterrupt

    monkeypatch.setattr(tr, "plot_curves", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(episodes, tmp_path / "half", _fast_cfg(epochs=2), TINY, progress=False)
    monkeypatch.setattr(tr, "plot_curves", real)
    assert json.loads((tmp_path / "half" / "train_state.json").read_text())["epoch"] == 1
    r = train(episodes, tmp_path / "half", _fast_cfg(epochs=2), TINY, progress=False,
              resume=True)
    assert r["steps"] > 0
    wf, wh = _weights(full), _weights(tmp_path / "half")
    assert all(torch.equal(wf[k], wh[k]) for k in wf)
    hist = json.loads((tmp_path / "half" / "metrics.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
    with pytest.raises(ValueError, match="nothing to do"):
        train(episodes, full, _fast_cfg(epochs=2), TINY, progress=False, resume=True)
    with pytest.raises(ValueError, match="model.history is 8, this run's 2"):
        train(episodes, tmp_path / "half", _fast_cfg(epochs=3), replace(TINY, history=2),
              progress=False, resume=True)
    with pytest.raises(ValueError, match="episode_end is 'hold', this run's 'extend'"):
        train(episodes, tmp_path / "half", replace(_fast_cfg(epochs=3), episode_end="extend"),
              TINY, progress=False, resume=True)


# -- real-time inference ------------------------------------------------------------------------
def _observations(path: Path, phi: np.ndarray | None, t_end: float = 1.2):
    ep = load_episode(path)
    frames = episode_frames(ep)
    out = []
    for t in np.arange(0.0, t_end, 0.02):
        d = episode_observation(ep, frames, float(t))
        out.append(Observation(float(t), d["tcp_pose"], d["tcp_twist"], d["wrench"], phi, d))
    return out


def test_policy_matches_the_training_features_and_caches_vision(dataset, episodes):
    net = _net(dataset, seed=2).eval()
    pol = LocalForcePolicy(net)
    path = list_episodes(episodes)[0]
    ep_s = dataset.episodes[0]
    i = int(np.searchsorted(ep_s.t, 1.0))
    phi = ep_s.phi[hold_index(ep_s.phi_t, np.array([ep_s.t[i]]))[0]]
    obs = _observations(path, phi)
    for o in obs:
        act = pol(o)
        if abs(o.t - ep_s.t[i]) < 1e-9:
            break
    assert isinstance(act, LocalAction) and act.t_obs == pytest.approx(ep_s.t[i])
    b = dataset.batch(np.array([i]), np.random.default_rng(0))
    b["phi"] = torch.from_numpy(phi)[None]
    with torch.no_grad():
        ref = net.predict(b["image"], b["proprio"], b["phi"])
    np.testing.assert_allclose(act.mask_prob, ref["mask_prob"][0].numpy(), atol=1e-5)
    np.testing.assert_allclose(act.wrench, ref["wrench"][0].numpy(), atol=1e-4)
    np.testing.assert_allclose(quat_to_matrix(act.frame), ref["frame_R"][0].numpy(), atol=1e-5)
    assert act.motion.poses.shape == (TINY.horizon, 7) and act.motion.source == "local"
    np.testing.assert_allclose(np.diff(act.motion.t), 0.02)
    # 50 Hz calls, 15 Hz frames, a constant phi: one CNN pass per distinct frame
    assert pol.vision_updates == len({o.extra["images"]["wrist"]["t"] for o in obs[:pol.calls]})
    pol.reset()
    pol(obs[0])
    with pytest.raises(ValueError, match="older"):
        pol(replace(obs[0], t=-1.0))


def test_policy_handles_missing_phi_and_rejects_wrong_inputs(dataset, episodes):
    pol = LocalForcePolicy(_net(dataset).eval())
    obs = _observations(list_episodes(episodes)[0], None, t_end=0.1)
    act = pol(obs[0])  # no global chunk yet: the neutral phi
    assert np.all(np.isfinite(act.wrench)) and abs(np.linalg.norm(act.frame) - 1) < 1e-9
    with pytest.raises(ValueError, match="trained on"):
        pol(replace(obs[1], phi=np.zeros(3)))
    with pytest.raises(ValueError, match="wrist"):
        pol(replace(obs[2], extra={"images": {}}))
    # a reference wrench beyond the scheduler's bound is clipped, not passed on to be rejected
    tight = LocalForcePolicy(pol.net, max_wrench=(1e-3,) * 6)
    act = tight(obs[0])
    assert np.all(np.abs(act.wrench) <= 1e-3) and tight.wrench_clips == 1


def test_folded_batchnorm_matches(dataset):
    net = _net(dataset).train()
    b = dataset.batch(np.arange(16), np.random.default_rng(0))
    net(b["image"], b["proprio"], b["phi"])  # move the running statistics off their init
    net.eval()
    phi_n = net.norm("phi", b["phi"])
    x = net.image_input(b["image"])
    with torch.no_grad():
        torch.testing.assert_close(fold_batchnorm(net.vision)(x, phi_n), net.vision(x, phi_n),
                                   atol=1e-5, rtol=1e-4)


def test_bench_local_policy_keys(dataset, tmp_path):
    from fp_adapter.evaluation.benchmarks import bench_local_policy

    _save(dataset, tmp_path / "ck")
    r = bench_local_policy(str(tmp_path / "ck"), steps=60, warmup=5, threads=1)
    assert r["period_ms"] == 20.0 and r["steps"] == 60
    assert r["ratio"] == pytest.approx(r["step_ms_p95"] / 20.0, abs=1e-3)
    assert 0 < r["step_ms_p50"] <= r["step_ms_p95"] <= r["step_ms_max"]
    assert 0 < r["vision_steps"] < 60  # 15 Hz frames under 50 Hz steps


def test_scheduler_accepts_the_policys_output(dataset, episodes):
    from fp_adapter.runtime.scheduler import Scheduler

    ep = load_episode(list_episodes(episodes)[0])
    frames = episode_frames(ep)
    sched = Scheduler(local_policy=LocalForcePolicy(_net(dataset).eval()),
                      obs_fn=lambda t: episode_observation(ep, frames, t))
    posted = 0
    for k in range(0, 300):
        t = k * 1e-3
        d = episode_observation(ep, frames, t)
        sched.tick(t, d["tcp_pose"], d["tcp_twist"], d["wrench"])
        if sched.launch_due("local", t):
            req = sched.begin("local", t)
            posted += sched.finish(req, sched.local_policy(req.obs), t + 0.005)
    assert posted >= 10 and sched.stats["malformed"] == 0 and sched.stats["nonfinite"] == 0
    assert sched.stats["inference_errors"] == 0


# -- robustness of the inputs ------------------------------------------------------------------
def test_force_scale_scales_only_the_force_history(dataset):
    from fp_adapter.learning.local_dataset import FORCE_COLUMNS

    items = np.linspace(0, len(dataset) - 1, 12).astype(int)
    plain = dataset.batch(items, np.random.default_rng(3))
    scaled = dataset.batch(items, np.random.default_rng(3), force_scale=(0.5, 2.0))
    p0, p1 = plain["proprio"].numpy(), scaled["proprio"].numpy()
    others = np.ones(p0.shape[-1], bool)
    others[FORCE_COLUMNS] = False
    assert np.array_equal(p0[..., others], p1[..., others])
    for k in ("actions", "wrench", "mask", "frame_R"):  # NaN: wrench on position axes
        assert np.array_equal(plain[k].numpy(), scaled[k].numpy(), equal_nan=True), k
    f0, f1 = p0[..., FORCE_COLUMNS], p1[..., FORCE_COLUMNS]
    big = np.abs(f0) > 0.5
    ratio = (f1[big] / f0[big]).reshape(-1)
    assert ratio.size and np.all((ratio >= 0.5 - 1e-6) & (ratio <= 2.0 + 1e-6))
    per_sample = [np.unique(np.round(f1[i][big[i]] / f0[i][big[i]], 5)) for i in range(len(items))
                  if big[i].any()]
    assert all(u.size == 1 for u in per_sample)  # one factor per sample
    with pytest.raises(ValueError, match="force_scale"):
        TrainConfig(force_scale=(2.0, 1.0))


def test_input_std_floors_are_physical_and_inputs_saturate(dataset):
    from fp_adapter.learning.local_dataset import PHI_STD_FLOOR, PROPRIO_FEATURES, PROPRIO_STD_FLOOR
    from fp_adapter.learning.local_network import INPUT_CLIP

    stats = compute_stats(dataset)
    std = stats["proprio"][1]
    assert std.shape == (len(PROPRIO_FEATURES),)
    assert np.all(std >= PROPRIO_STD_FLOOR - 1e-7)
    # a constant rotation feature (a scripted expert never tilts) is floored at ~3 degrees, so a
    # 1 degree tilt at deployment is a fraction of a standard deviation, not 17
    assert PROPRIO_STD_FLOOR[PROPRIO_FEATURES.index("up_x")] == pytest.approx(0.05)
    assert np.all(stats["phi"][1] >= PHI_STD_FLOOR - 1e-7)
    net = _net(dataset)
    x = torch.full((1, 3, len(PROPRIO_FEATURES)), 1e6)
    assert float(net.norm_input("proprio", x).abs().max()) == pytest.approx(INPUT_CLIP)
