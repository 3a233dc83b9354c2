"""The reference vision-only global policy (it stands in for RISE-2): a small CNN from the global
camera image and the TCP pose to a ~1 s chunk of absolute TCP poses, position control only.

**Model** (:class:`VisionMotorNet`, plain torch): four 3x3/5x5 convolutions (GroupNorm, ReLU) on the
``image_size`` RGB image of each camera (``camera`` names one, or several joined by ``+``, e.g.
``"global+wrist"``: one convolution tower per camera, their features concatenated), a spatial
soft-argmax (one expected image coordinate per feature map: where things are, what a reaching
policy needs) and a global average pool; an MLP on the TCP pose
(position normalised with the training set's statistics, orientation as the first two columns of
its rotation matrix); a trunk MLP whose last hidden layer is the global feature **phi**
(``feature_dim`` values, the penultimate layer); a linear head to ``horizon`` waypoints of
``[dp, dr]``: the position offset (m) and rotation vector (rad) of each waypoint relative to the
current TCP pose, world axes, normalised with the training set's statistics. Waypoint ``k`` (1..H)
is due ``k * action_dt`` s after the observation.

**Training** (:func:`train_vision_policy`): one sample per global image of every episode; the
targets are the commanded pose targets of the episode's command stream at ``t + k * action_dt``
(``TrainSettings.targets = "commanded"``, the default: what the operator commanded, which leads
the TCP under load) or the measured TCP poses (``"measured"``), relative to the measured TCP at
``t`` and held at the episode's end; the choice is in the checkpoint (``action_targets``); Adam with
cosine decay, smooth-L1 loss, random image shifts of up to 3 px; a held-out fraction of episodes
gives the validation loss; the weights with the best validation loss are kept (the last ones
without a validation set). A tqdm bar shows progress; ``loss.png`` plots the loss curves. With
``candidate_every`` the weights at every K-th epoch (and the last) are also written to
``candidates/epoch_NNN/`` for closed-loop selection (:mod:`fp_adapter.learning.model_selection`).

**Checkpoint** (a directory): ``model.pt`` (the state dict, written with ``torch.save`` and read
with ``torch.load(weights_only=True)``: no arbitrary unpickling) and ``config.json`` (architecture,
normalisation, provenance, the SHA-256 of ``model.pt`` and ``checkpoint_sha256``, the hash of the
config together with the weights: :func:`fp_adapter.learning.local_checkpoint.checkpoint_digest`), each
written atomically (temp file, fsync, ``os.replace``; weights first, so a crash between the two
leaves a hash mismatch that :func:`load_checkpoint` reports). Loading bounds every size field
(:data:`CONFIG_LIMITS`) and checks every tensor's shape against a network built on torch's
``meta`` device before allocating the real one. Errors name the file and the field.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fp_adapter.atomic_io import atomic_write, save_figure_atomic

# One error type for both kinds of checkpoint ("path: field: reason").
from fp_adapter.learning.local_checkpoint import (
    HASH_FIELD,
    CheckpointError,
    check_checkpoint_hash,
    check_parameter_count,
    checkpoint_digest,
    config_bytes,
    read_weights,
)
from fp_adapter.spatial import quats_to_matrices

__all__ = [
    "CHECKPOINT_FORMAT",
    "VisionPolicyConfig",
    "TrainSettings",
    "CheckpointError",
    "VisionMotorNet",
    "VisionGlobalPolicy",
    "build_dataset",
    "train_vision_policy",
    "save_checkpoint",
    "load_checkpoint",
    "load_weights",
    "pose_features",
    "conv_stack",
    "image_features",
    "camera_names",
    "train_epoch",
    "shipped_checkpoint",
    "camera_towers",
    "encode_cameras",
]

CHECKPOINT_FORMAT = "fp_adapter.vision_global"
CHECKPOINT_VERSION = 1
WEIGHTS_FILE = "model.pt"
CONFIG_FILE = "config.json"
# Upper limits of the size fields (the shipped policy: 64 px, horizon 10, channels 16-32,
# feature_dim 128, 0.1 M parameters); action_dt is in s.
CONFIG_LIMITS: dict[str, float] = {"image_size": 512, "horizon": 1000, "channels": 1024,
                                   "feature_dim": 4096, "action_dt": 10.0}



@dataclass(frozen=True)
class VisionPolicyConfig:
    """Architecture and normalisation. ``image_size`` px (square), ``camera`` name (several joined
    by ``+``: :func:`camera_names`), ``horizon``
    waypoints ``action_dt`` s apart, conv ``channels``, ``feature_dim`` (phi), ``pos_mean`` /
    ``pos_std`` (m) of the TCP position input, ``delta_mean`` / ``delta_std`` (m x3, rad x3) of the
    waypoint offsets, ``task`` the demos came from."""

    image_size: int = 64
    camera: str = "global"
    horizon: int = 10
    action_dt: float = 0.1
    channels: tuple[int, ...] = (16, 32, 32, 32)
    feature_dim: int = 128
    pos_mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    pos_std: tuple[float, ...] = (1.0, 1.0, 1.0)
    delta_mean: tuple[float, ...] = (0.0,) * 6
    delta_std: tuple[float, ...] = (1.0,) * 6
    task: str = ""


@dataclass(frozen=True)
class TrainSettings:
    """Training hyper-parameters (``lr`` for Adam, ``threads`` torch CPU threads, ``seed``,
    ``targets`` where the chunks come from: one of ``local_dataset.TARGETS``; ``episode_end``
    what a chunk past an episode's end holds: one of ``local_dataset.EPISODE_ENDS``)."""

    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    horizon: int = 10
    action_dt: float = 0.1
    image_size: int = 64
    camera: str = "global"
    threads: int = 2
    val_fraction: float = 0.1
    shift_px: int = 3
    seed: int = 0
    channels: tuple[int, ...] = field(default=(16, 32, 32, 32))
    feature_dim: int = 128
    targets: str = "commanded"
    episode_end: str = "hold"


def camera_names(camera: str) -> tuple[str, ...]:
    """The cameras of a ``camera`` field: ``"global"`` -> ``("global",)``, ``"global+wrist"`` ->
    ``("global", "wrist")``; an empty or repeated name is a ``ValueError``."""
    names = tuple(camera.split("+"))
    if any(not n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"camera {camera!r}: expected names joined by '+', e.g. 'global+wrist'")
    return names


# -- geometry helpers -----------------------------------------------------------------------------
def pose_features(tcp_pose: np.ndarray, cfg: VisionPolicyConfig) -> np.ndarray:
    """(N, 9) network input of (N, 7) poses: normalised position and the first two columns of
    the rotation matrix (world axes)."""
    p = np.atleast_2d(np.asarray(tcp_pose, float))
    R = quats_to_matrices(p[:, 3:])
    pos = (p[:, :3] - np.asarray(cfg.pos_mean)) / np.asarray(cfg.pos_std)
    return np.hstack([pos, R[:, :, 0], R[:, :, 1]]).astype(np.float32)


def _resize(rgb: np.ndarray, size: int) -> np.ndarray:
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    import cv2

    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


# -- model ----------------------------------------------------------------------------------------
def _torch():
    import torch

    return torch


def conv_stack(channels: tuple[int, ...]):
    """The image encoder's convolutions (GroupNorm, ReLU) on a (B, 3, H, W) image; its output
    has ``channels[-1]`` maps (:func:`image_features` turns them into ``3 * channels[-1]``
    values)."""
    nn = _torch().nn
    layers: list = []
    c_in = 3
    for i, c in enumerate(channels):
        k, s = (5, 2) if i == 0 else (3, 2 if i == 2 else 1)
        layers += [nn.Conv2d(c_in, c, k, stride=s, padding=k // 2),
                   nn.GroupNorm(4 if c % 4 == 0 else 1, c), nn.ReLU()]
        c_in = c
    return nn.Sequential(*layers)


def image_features(f):
    """(B, 3C) features of (B, C, h, w) feature maps: the spatial soft-argmax (expected x, then
    y, in [-1, 1] image coordinates) and the global average of each map."""
    torch = _torch()
    b, c, h, w = f.shape
    attn = torch.softmax(f.reshape(b, c, h * w), dim=-1).reshape(b, c, h, w)
    ys = torch.linspace(-1.0, 1.0, h, device=f.device)
    xs = torch.linspace(-1.0, 1.0, w, device=f.device)
    kx = (attn.sum(dim=2) * xs).sum(dim=-1)
    ky = (attn.sum(dim=3) * ys).sum(dim=-1)
    return torch.cat([kx, ky, f.mean(dim=(2, 3))], dim=1)


def camera_towers(cfg: VisionPolicyConfig):
    """One :func:`conv_stack` per camera of ``cfg.camera``: ``(conv, extra_convs, n)`` with
    ``conv`` the first camera's tower (so single-camera checkpoints keep their parameter names),
    ``extra_convs`` a ``ModuleList`` of the others' and ``n`` the length of
    :func:`encode_cameras`' output."""
    nn = _torch().nn
    n_cam = len(camera_names(cfg.camera))
    extra = nn.ModuleList(conv_stack(tuple(cfg.channels)) for _ in range(n_cam - 1))
    return conv_stack(tuple(cfg.channels)), extra, n_cam * 3 * cfg.channels[-1]


def encode_cameras(conv, extra_convs, img, camera: str):
    """(B, cameras x 3C) :func:`image_features` of ``img`` (B, 3 x cameras, S, S), the cameras'
    RGB stacked along the channels in :func:`camera_names` order, each through its tower."""
    torch = _torch()
    towers = [conv, *extra_convs]
    if img.shape[1] != 3 * len(towers):
        raise ValueError(f"expected {3 * len(towers)} image channels ({camera!r}), got "
                         f"{img.shape[1]}")
    return torch.cat([image_features(t(img[:, 3 * k:3 * k + 3])) for k, t in enumerate(towers)],
                     dim=1)


def VisionMotorNet(cfg: VisionPolicyConfig):  # noqa: N802 - a module factory named as the class
    """The network of the module docstring, as a ``torch.nn.Module`` (``forward(img, pose) ->
    (deltas (B, H, 6) normalised, phi (B, feature_dim))``; ``img`` (B, 3 x cameras, S, S): the
    cameras' RGB stacked along the channels in :func:`camera_names` order). The first camera's
    tower is ``conv`` (so single-camera checkpoints keep their parameter names), the others'
    ``extra_convs``."""
    torch = _torch()
    nn = torch.nn

    class _Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv, self.extra_convs, n_img = camera_towers(cfg)
            self.pose = nn.Sequential(nn.Linear(9, 64), nn.ReLU())
            self.trunk = nn.Sequential(nn.Linear(n_img + 64, 256), nn.ReLU(),
                                       nn.Linear(256, cfg.feature_dim), nn.ReLU())
            self.head = nn.Linear(cfg.feature_dim, cfg.horizon * 6)

        def forward(self, img, pose):
            feat = encode_cameras(self.conv, self.extra_convs, img, cfg.camera)
            phi = self.trunk(torch.cat([feat, self.pose(pose)], dim=1))
            return self.head(phi).reshape(img.shape[0], cfg.horizon, 6), phi

    return _Net()


# -- data -----------------------------------------------------------------------------------------
def _episode_samples(ep, horizon: int, dt: float, size: int, camera: str,
                     targets: str = "commanded", episode_end: str = "hold"):
    from fp_adapter.learning.local_dataset import imitated, target_stream
    from fp_adapter.runtime.action_chunk import matrices_to_rotvecs

    st = ep.state
    t, pose = st.t, st.tcp_pose
    R_all = quats_to_matrices(pose[:, 3:])
    goal = target_stream(ep, targets, episode_end, horizon * dt)  # at the state times (+ extension)
    tg = goal.t
    seqs = [ep.images(c) for c in camera_names(camera)]
    for c, other in zip(camera_names(camera)[1:], seqs[1:], strict=True):
        if other.t.shape != seqs[0].t.shape or not np.allclose(other.t, seqs[0].t, atol=1e-6):
            raise ValueError(f"{ep.path}: camera {c!r} frames are not at the times of "
                             f"{camera_names(camera)[0]!r}: one policy input needs both")
    imgs, poses, deltas, times = [], [], [], []
    for frames in zip(*seqs, strict=True):
        frame = frames[0]
        if not imitated(ep, frame.t):  # a recovery demonstration's deliberate error
            continue
        i0 = int(np.clip(np.searchsorted(t, frame.t), 0, t.shape[0] - 1))
        p0, R0 = pose[i0, :3], R_all[i0]
        tk = frame.t + dt * np.arange(1, horizon + 1)
        ik = np.clip(np.searchsorted(tg, tk), 0, tg.shape[0] - 1)
        d = np.empty((horizon, 6))
        d[:, :3] = np.stack([np.interp(tk, tg, goal.p[:, j]) for j in range(3)], axis=1) - p0
        d[:, 3:] = matrices_to_rotvecs(goal.R[ik] @ R0.T)
        imgs.append(np.concatenate([_resize(f.rgb, size) for f in frames], axis=2))
        poses.append(pose[i0])
        deltas.append(d)
        times.append(float(frame.t))
    return imgs, poses, deltas, times


def build_dataset(paths: list[Path], horizon: int, dt: float, size: int,
                  camera: str = "global", targets: str = "commanded",
                  episode_end: str = "hold") -> dict[str, np.ndarray]:
    """Samples of the episode files ``paths``: ``images`` (S, size, size, 3 x cameras) uint8 (the
    cameras of ``camera`` stacked along the channels), ``poses`` (S, 7) measured, ``deltas``
    (S, H, 6) of the ``targets`` poses (``"commanded"`` or ``"measured"``; past an episode's end
    as ``episode_end`` says) relative to them, ``episode`` (S,) indices into ``paths`` and ``t``
    (S,) the image times (s from the episode's start). No sample of a recovery demonstration
    comes from before its ``imitation_from_s``."""
    from fp_adapter.data.reader import load_episode

    imgs, poses, deltas, epi, times = [], [], [], [], []
    for k, p in enumerate(paths):
        ep = load_episode(p)
        a, b, c, d = _episode_samples(ep, horizon, dt, size, camera, targets, episode_end)
        imgs += a
        poses += b
        deltas += c
        times += d
        epi += [k] * len(a)
    if not imgs:
        raise ValueError(f"no {camera!r} images in {len(paths)} episode(s)")
    return {"images": np.stack(imgs), "poses": np.stack(poses), "deltas": np.stack(deltas),
            "episode": np.array(epi), "t": np.array(times)}


# -- checkpoint -----------------------------------------------------------------------------------
def save_checkpoint(out_dir: str | os.PathLike, model, cfg: VisionPolicyConfig,
                    extra: dict | None = None, fmt: str = CHECKPOINT_FORMAT) -> Path:
    """Write ``model.pt`` then ``config.json`` (with the weights' SHA-256) atomically into
    ``out_dir`` (created); returns the directory. ``fmt``: the ``format`` field (the force-aware
    baselines of :mod:`fp_adapter.learning.force_global_policy` write their own)."""
    torch = _torch()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, buf)
    data = buf.getvalue()
    atomic_write(out / WEIGHTS_FILE, data)
    conf = {"format": fmt, "version": CHECKPOINT_VERSION, "weights": WEIGHTS_FILE,
            "weights_sha256": hashlib.sha256(data).hexdigest(), "config": asdict(cfg),
            **(extra or {})}
    conf = json.loads(json.dumps(conf))  # exactly what a reader will see (tuples become lists)
    conf[HASH_FIELD] = checkpoint_digest(conf, data)
    atomic_write(out / CONFIG_FILE, config_bytes(conf))
    return out


def _field(conf: dict, key: str, kind, path: Path, n: int | None = None, positive=False,
           section: str = "config"):
    """``conf[key]`` checked to be of ``kind`` (``n`` finite numbers for ``list``; ``positive``:
    > 0); errors name ``<section>.<key>``."""
    if key not in conf:
        raise CheckpointError(path, f"{section}.{key}", "missing")
    v = conf[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if kind in (int, float, str) and (not isinstance(v, kind) or isinstance(v, bool)):
        raise CheckpointError(path, f"{section}.{key}", f"expected {kind.__name__}, got {v!r}")
    if kind is list:
        if not isinstance(v, list) or (n is not None and len(v) != n) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v):
            want = f"{n} numbers" if n else "a list of numbers"
            raise CheckpointError(path, f"{section}.{key}", f"expected {want}, got {v!r}")
        if positive and not all(x > 0 for x in v):
            raise CheckpointError(path, f"{section}.{key}", f"values must be > 0, got {v!r}")
        return tuple(v)
    if positive and not v > 0:
        raise CheckpointError(path, f"{section}.{key}", f"must be > 0, got {v!r}")
    return v


def _read_config(cfg_path: Path, fmt: str = CHECKPOINT_FORMAT) -> tuple[dict, VisionPolicyConfig]:
    try:
        conf = json.loads(cfg_path.read_text())
    except FileNotFoundError:
        raise CheckpointError(cfg_path, "file", "missing (not a vision-policy checkpoint "
                                                "directory?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(cfg_path, "file", f"not valid JSON ({exc})") from None
    if not isinstance(conf, dict):
        raise CheckpointError(cfg_path, "file", "not a JSON object")
    if conf.get("format") != fmt:
        raise CheckpointError(cfg_path, "format", f"expected {fmt!r}, got "
                                                  f"{conf.get('format')!r}")
    if conf.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(cfg_path, "version", f"expected {CHECKPOINT_VERSION}, got "
                                                   f"{conf.get('version')!r}")
    c = conf.get("config")
    if not isinstance(c, dict):
        raise CheckpointError(cfg_path, "config", "missing or not an object")
    cfg = VisionPolicyConfig(
        image_size=_field(c, "image_size", int, cfg_path, positive=True),
        camera=_camera_field(c, cfg_path),
        horizon=_field(c, "horizon", int, cfg_path, positive=True),
        action_dt=_field(c, "action_dt", float, cfg_path, positive=True),
        channels=tuple(int(x) for x in _field(c, "channels", list, cfg_path, positive=True)),
        feature_dim=_field(c, "feature_dim", int, cfg_path, positive=True),
        pos_mean=_field(c, "pos_mean", list, cfg_path, 3),
        pos_std=_field(c, "pos_std", list, cfg_path, 3, positive=True),
        delta_mean=_field(c, "delta_mean", list, cfg_path, 6),
        delta_std=_field(c, "delta_std", list, cfg_path, 6, positive=True),
        task=_field(c, "task", str, cfg_path))
    if len(cfg.channels) != 4:
        raise CheckpointError(cfg_path, "config.channels", f"expected 4 layers, got "
                                                           f"{list(cfg.channels)}")
    for key, limit in CONFIG_LIMITS.items():
        v = getattr(cfg, key)
        if max(v if isinstance(v, tuple) else (v,)) > limit:
            shown = list(v) if isinstance(v, tuple) else v
            raise CheckpointError(cfg_path, f"config.{key}", f"{shown} exceeds the limit of "
                                                             f"{limit:g}")
    for key in ("weights", "weights_sha256"):
        _field(conf, key, str, cfg_path)
    if Path(conf["weights"]).name != conf["weights"] or conf["weights"] in ("", ".", ".."):
        raise CheckpointError(cfg_path, "weights", f"expected a file name beside {CONFIG_FILE}, "
                                                   f"got {conf['weights']!r}")
    return conf, cfg


def _camera_field(c: dict, cfg_path: Path) -> str:
    camera = _field(c, "camera", str, cfg_path)
    try:
        camera_names(camera)
    except ValueError as exc:
        raise CheckpointError(cfg_path, "config.camera", str(exc)) from None
    return camera


def load_checkpoint(path: str | os.PathLike):
    """``(config, model in eval mode, the config.json dict)`` of the checkpoint directory (or its
    ``config.json``) ``path``; every problem is a :class:`CheckpointError` naming file and field."""
    p = Path(path)
    cfg_path = p if p.name == CONFIG_FILE else p / CONFIG_FILE
    conf, cfg = _read_config(cfg_path)
    return cfg, load_weights(cfg_path, conf, lambda: VisionMotorNet(cfg)), conf


def load_weights(cfg_path: Path, conf: dict, build):
    """The network ``build()`` (in eval mode) with the weights that the checked config ``conf``
    (read from ``cfg_path``) names: hashes, weights-only unpickling, every tensor's name, shape,
    dtype and finiteness checked against ``build()`` on torch's ``meta`` device first."""
    torch = _torch()
    w_path = cfg_path.parent / conf["weights"]
    with torch.device("meta"):  # the shapes the config implies, without allocating
        want = build().state_dict()
    check_parameter_count(cfg_path, "config", sum(v.numel() for v in want.values()))
    try:
        data = read_weights(w_path)
    except OSError as exc:
        raise CheckpointError(w_path, "file", f"unreadable ({exc.strerror or exc})") from None
    if hashlib.sha256(data).hexdigest() != conf["weights_sha256"]:
        raise CheckpointError(w_path, "sha256", f"does not match {CONFIG_FILE} "
                                                f"(an interrupted or mixed write?)")
    check_checkpoint_hash(cfg_path, conf, data)
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(w_path, "file", f"not a weights-only torch file ({exc})") from None
    if not isinstance(state, dict):
        raise CheckpointError(w_path, "state_dict", f"expected a dict, got {type(state).__name__}")
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    if missing or unexpected:
        raise CheckpointError(w_path, "state_dict", f"missing {missing[:3]}, unexpected "
                                                    f"{unexpected[:3]} (config and weights disagree)")
    for k, v in want.items():
        if not hasattr(state[k], "shape") or tuple(state[k].shape) != tuple(v.shape):
            raise CheckpointError(w_path, f"state_dict.{k}", f"shape "
                                  f"{tuple(getattr(state[k], 'shape', ()))}, expected {tuple(v.shape)}")
        if state[k].dtype != v.dtype:
            raise CheckpointError(w_path, f"state_dict.{k}", f"dtype {state[k].dtype}, expected "
                                                             f"{v.dtype}")
        if not bool(torch.isfinite(state[k]).all()):
            raise CheckpointError(w_path, f"state_dict.{k}", "contains NaN or inf")
    model = build()
    model.load_state_dict(state)
    model.eval()
    return model


# -- runtime policy -------------------------------------------------------------------------------
class VisionGlobalPolicy:
    """A trained :class:`VisionMotorNet` as a global policy: ``__call__(obs)`` returns
    ``{"t": absolute times (s), "poses": (H, 7), "phi": (feature_dim,)}`` from the observation's
    ``cfg.camera`` image and TCP pose, on ``threads`` torch CPU threads."""

    def __init__(self, cfg: VisionPolicyConfig, model, threads: int = 1) -> None:
        self.cfg = cfg
        self.model = model
        self.threads = int(threads)
        self.image_size = cfg.image_size
        self.cameras = camera_names(cfg.camera)
        self.action_dt = cfg.action_dt
        self.train_seeds: list[int] | None = None  # layout seeds of the training demos, if known

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> VisionGlobalPolicy:
        cfg, model, conf = load_checkpoint(path)
        pol = cls(cfg, model)
        seeds = conf.get("training", {}).get("demo_seeds")
        pol.train_seeds = None if seeds is None else [int(x) for x in seeds]
        return pol

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def __call__(self, obs: dict) -> dict:
        """One inference on ``threads`` torch threads (restored afterwards): a batch of one small
        image gains nothing from more, and thread hand-off cost 100x (134 ms against 1.3 ms per
        call on a loaded 2-core machine)."""
        torch = _torch()
        n = torch.get_num_threads()
        if n != self.threads:
            torch.set_num_threads(self.threads)
        try:
            return self._infer(obs)
        finally:
            if n != self.threads:
                torch.set_num_threads(n)

    def _infer(self, obs: dict) -> dict:
        torch = _torch()
        img, pose = self._image_pose(obs)
        with torch.no_grad():
            out, phi = self.model(img, pose)
        return self._chunk(obs, out, phi)

    def _image_pose(self, obs: dict):
        """The network's image (1, 3 x cameras, S, S) and pose (1, 9) inputs of ``obs``."""
        torch = _torch()
        cfg = self.cfg
        images = obs.get("images") or {}
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"observation has no {missing[0]!r} image (cameras: "
                             f"{sorted(images)})")
        rgb = np.concatenate([_resize(np.asarray(images[c]["rgb"]), cfg.image_size)
                              for c in self.cameras], axis=2)
        img = torch.from_numpy(rgb.astype(np.float32) / 255.0 - 0.5).permute(2, 0, 1)[None]
        tcp = np.asarray(obs["tcp_pose"], float)
        return img, torch.from_numpy(pose_features(tcp, cfg))

    def _chunk(self, obs: dict, out, phi) -> dict:
        """The policy's output dict from the network's normalised offsets ``out`` (1, H, 6) and
        feature ``phi`` (1, feature_dim), relative to ``obs``'s TCP pose."""
        from fp_adapter.runtime.action_chunk import matrices_to_quats, rotvecs_to_matrices

        cfg = self.cfg
        tcp = np.asarray(obs["tcp_pose"], float)
        d = out[0].numpy().astype(float) * np.asarray(cfg.delta_std) + np.asarray(cfg.delta_mean)
        R0 = quats_to_matrices(tcp[3:])[0]
        R = rotvecs_to_matrices(d[:, 3:]) @ R0
        poses = np.hstack([tcp[:3] + d[:, :3], matrices_to_quats(R)])
        if poses[0, 3:] @ tcp[3:] < 0:  # keep the observation's quaternion hemisphere
            poses[:, 3:] *= -1.0
        t = float(obs["t"]) + cfg.action_dt * np.arange(1, cfg.horizon + 1)
        return {"t": t, "poses": poses, "phi": phi[0].numpy().astype(float)}


# -- training -------------------------------------------------------------------------------------
def _shift(img, px: int, gen):
    """Random translation of a batch (B, C, H, W) by up to ``px`` pixels (edge padding; all
    channels of an image, i.e. all its cameras, by the same shift)."""
    torch = _torch()
    if px <= 0:
        return img
    b, _, h, w = img.shape
    pad = torch.nn.functional.pad(img, (px, px, px, px), mode="replicate")
    dx = torch.randint(0, 2 * px + 1, (b,), generator=gen)
    dy = torch.randint(0, 2 * px + 1, (b,), generator=gen)
    return torch.stack([pad[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(b)])


def train_epoch(perm: np.ndarray, batch_size: int, loss_of, opt, sched, bar) -> float:
    """One pass over the sample indices ``perm`` in batches of ``batch_size``: ``loss_of(idx)``
    (a scalar tensor for a batch of indices), a backward pass and an optimiser and scheduler
    step per batch, one ``bar`` tick each; returns the sample-weighted mean loss."""
    torch = _torch()
    total, count = 0.0, 0
    for b0 in range(0, perm.shape[0], batch_size):
        idx = torch.from_numpy(perm[b0:b0 + batch_size])
        loss = loss_of(idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        total += float(loss.detach()) * idx.shape[0]
        count += idx.shape[0]
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
    return total / max(count, 1)


def shipped_checkpoint(task: str, options, prefix: str, env_var: str, shipped: Path,
                       train_hint: str) -> Path:
    """The checkpoint directory of a reference plug-in: ``options["checkpoint"]`` (relative to
    the working directory), ``$env_var``, or the shipped ``shipped/<prefix>_<task>/``;
    ``train_hint`` is the training command the error suggests when none applies."""
    given = options.get("checkpoint") or os.environ.get(env_var)
    if given:
        return Path(given).expanduser()
    path = shipped / f"{prefix}_{task}"
    if not path.is_dir():
        raise ValueError(f"no checkpoint for task {task!r} (none shipped in {shipped}): train one "
                         f"with `{train_hint}` and pass --option checkpoint=DIR")
    return path


def _plot_losses(path: Path, train: list[float], val: list[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ep = np.arange(1, len(train) + 1)
    ax.plot(ep, train, label="train")
    if val:
        ax.plot(ep, val, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("smooth-L1 loss (normalised)")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def train_vision_policy(demo_dir: str | os.PathLike, out_dir: str | os.PathLike,
                        settings: TrainSettings = TrainSettings(), progress: bool = True,
                        candidate_every: int = 0) -> dict:
    """Train on the episodes in ``demo_dir`` and write the checkpoint to ``out_dir``; returns a
    summary (out, episodes, samples, epochs, train_loss, val_loss, wall_s, loss_png).
    ``candidate_every`` (> 0): also write the weights *at* every ``candidate_every``-th epoch
    and at the last (not the best-validation ones) as complete checkpoints
    ``out_dir/candidates/epoch_NNN`` for closed-loop selection
    (:mod:`fp_adapter.learning.model_selection`); their ``training`` has the curves up to that epoch and
    ``epochs_done``."""
    torch = _torch()
    from tqdm import tqdm

    from fp_adapter.data.command_stream import require_command_streams
    from fp_adapter.data.reader import list_episodes, load_episode
    from fp_adapter.data.seeds import episode_seeds
    from fp_adapter.learning.local_dataset import EPISODE_ENDS, TARGETS
    from fp_adapter.learning.model_selection import candidate_dir, candidate_epochs, check_no_candidates

    s = settings
    t0 = time.perf_counter()
    camera_names(s.camera)  # a bad name fails before any work
    if candidate_every < 0:
        raise ValueError(f"candidate_every must be >= 0, got {candidate_every}")
    chosen_epochs = candidate_epochs(s.epochs, candidate_every) if candidate_every else []
    if chosen_epochs:
        check_no_candidates(out_dir)
    paths = list_episodes(demo_dir, required=True)
    if s.targets not in TARGETS:
        raise ValueError(f"targets must be one of {TARGETS}, got {s.targets!r}")
    if s.targets != "measured":
        require_command_streams(paths)
    tasks = sorted({load_episode(p).task for p in paths})
    torch.set_num_threads(s.threads)
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    if s.episode_end not in EPISODE_ENDS:
        raise ValueError(f"episode_end must be one of {EPISODE_ENDS}, got {s.episode_end!r}")
    data = build_dataset(paths, s.horizon, s.action_dt, s.image_size, s.camera, s.targets,
                         s.episode_end)
    n_val = int(round(s.val_fraction * len(paths))) if len(paths) > 1 else 0
    val_eps = set(rng.permutation(len(paths))[:n_val].tolist())
    is_val = np.array([e in val_eps for e in data["episode"]])
    tr = ~is_val
    d_flat = data["deltas"][tr].reshape(-1, 6)
    cfg = VisionPolicyConfig(
        image_size=s.image_size, camera=s.camera, horizon=s.horizon, action_dt=s.action_dt,
        channels=tuple(s.channels), feature_dim=s.feature_dim,
        pos_mean=tuple(data["poses"][tr, :3].mean(0).tolist()),
        pos_std=tuple(np.maximum(data["poses"][tr, :3].std(0), 1e-3).tolist()),
        delta_mean=tuple(d_flat.mean(0).tolist()),
        delta_std=tuple(np.maximum(d_flat.std(0), 1e-4).tolist()), task=",".join(tasks))
    img_all = torch.from_numpy(data["images"]).permute(0, 3, 1, 2).contiguous()  # uint8
    pose_all = torch.from_numpy(pose_features(data["poses"], cfg))
    tgt_all = torch.from_numpy(((data["deltas"] - np.asarray(cfg.delta_mean))
                                / np.asarray(cfg.delta_std)).astype(np.float32))
    tr_idx = np.nonzero(tr)[0]
    va_idx = np.nonzero(is_val)[0]
    model = VisionMotorNet(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    steps_per_epoch = max(1, math.ceil(tr_idx.shape[0] / s.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=s.epochs * steps_per_epoch)
    gen = torch.Generator().manual_seed(s.seed)
    loss_fn = torch.nn.SmoothL1Loss(beta=0.5)

    def batch(idx, augment: bool):
        img = img_all[idx].float() / 255.0 - 0.5
        if augment:
            img = _shift(img, s.shift_px, gen)
        return img, pose_all[idx], tgt_all[idx]

    train_curve, val_curve = [], []
    best, best_state = math.inf, None
    n_params = int(sum(p.numel() for p in model.parameters()))

    def extra(wall_s: float) -> dict:  # what config.json records besides the model
        return {"action_targets": s.targets, "training": {
            **{k: v for k, v in asdict(s).items()}, "demos": str(demo_dir),
            "episodes": [p.name for p in paths], "demo_seeds": episode_seeds(paths),
            "train_curve": train_curve, "val_curve": val_curve,
            "samples": int(data["images"].shape[0]), "train_loss": round(train_curve[-1], 5),
            "val_loss": round(min(val_curve), 5) if val_curve else None,
            "wall_s": round(wall_s, 1), "params": n_params}}

    bar = tqdm(total=s.epochs * steps_per_epoch, desc="train-global", unit="step",
               disable=not progress)
    def train_loss(idx):
        img, pose, tgt = batch(idx, True)
        return loss_fn(model(img, pose)[0], tgt)

    for epoch in range(1, s.epochs + 1):
        model.train()
        perm = rng.permutation(tr_idx)
        train_curve.append(train_epoch(perm, s.batch_size, train_loss, opt, sched, bar))
        if va_idx.shape[0]:
            model.eval()
            with torch.no_grad():
                vt, vn = 0.0, 0
                for b0 in range(0, va_idx.shape[0], 256):
                    idx = torch.from_numpy(va_idx[b0:b0 + 256])
                    img, pose, tgt = batch(idx, False)
                    vt += float(loss_fn(model(img, pose)[0], tgt)) * idx.shape[0]
                    vn += idx.shape[0]
            val_curve.append(vt / vn)
            if val_curve[-1] < best:
                best = val_curve[-1]
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if epoch in chosen_epochs:
            ex = extra(time.perf_counter() - t0)
            ex["training"]["epochs_done"] = epoch
            # these weights' own validation loss, not the best so far
            ex["training"]["val_loss"] = round(val_curve[-1], 5) if val_curve else None
            save_checkpoint(candidate_dir(out_dir, epoch), model, cfg, ex)
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "loss.png"
    _plot_losses(png, train_curve, val_curve)
    summary = {"out": str(out), "episodes": len(paths), "val_episodes": n_val,
               "samples": int(data["images"].shape[0]), "epochs": s.epochs,
               "train_loss": round(train_curve[-1], 5),
               "val_loss": round(min(val_curve), 5) if val_curve else None,
               "wall_s": round(time.perf_counter() - t0, 1), "loss_png": str(png),
               "targets": s.targets, "params": n_params}
    save_checkpoint(out, model, cfg, extra(summary["wall_s"]))
    return summary
