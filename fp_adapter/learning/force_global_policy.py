"""The paper's force-aware baselines (issue 16): the vision-only global policy with force as an
extra observation, position-only output executed through the scheduler, as in the paper's Q1
comparison. They share the image encoder, pose input, chunk head, training targets (commanded
poses by default) and checkpoint checks of :mod:`fp_adapter.learning.vision_policy`.

**Wrench input.** A window of the 1 kHz F/T stream resampled to the policy's rate
(:func:`wrench_window`): ``window`` bins (default 10) of ``bin_s`` s (default the chunk's
``action_dt``, 0.1 s: 10 Hz), i.e. the last 1.0 s, oldest first; each bin is the mean of the
1 kHz samples in ``(t - (W - k) bin_s, t - (W - k - 1) bin_s]`` (a box filter, so nothing aliases
into the 10 Hz samples); a bin with no sample (before the stream starts) holds the latest earlier
sample, or the first one. ``[f, m]`` in N and N*m, robot on environment, about the TCP, world
axes (the observation's convention), normalised per channel with the training set's statistics.
At test time the window comes from the observation's ``wrench_history`` (``{"t", "wrench"}``, the
stream's last seconds, :data:`fp_adapter_sims.env.WRENCH_HISTORY_S` = 2 s in simulation); in training
from the episode's ``/state`` at the image's time.

**Models** (:func:`ForceMotorNet`, ``ForceInputConfig.kind``):

* ``"vision-force"`` (plug-in ``vision-force-global``): naive fusion. The wrench window (flattened)
  goes through an MLP (``force_dim`` values) that is concatenated with the image and pose
  features before the trunk.
* ``"foar"`` (plug-in ``foar-global``, after FoAR, He et al. 2024): the same force MLP, gated by
  a contact-phase predictor. A small MLP on the image and pose features (not on the force, so
  force enters only through the gate) predicts the probability ``p`` that the tool is in contact
  now or within the chunk's span; the force features are multiplied by ``p`` before the trunk.
  It is supervised by a force threshold, not by task labels (works on any demonstrations): the
  label of a sample is 1 when the 1 kHz force norm ``|f|`` exceeds ``contact_n`` (default 1 N,
  the controller's contact threshold, :data:`fp_adapter.runtime.free_space.CONTACT_N`) anywhere in
  ``[t - bin_s, t + horizon * action_dt]``; loss ``contact_weight`` x binary cross-entropy. The
  gate is detached from the action loss, so the predictor learns only contact.

**Zero-force ablation.** :func:`zero_force_observation` replaces the observation's wrench and
wrench history by zeros (0 N, 0 N*m, before normalisation); the plug-ins' ``--option
zero_force=true`` does that on every call, and :func:`zero_force_ablation` measures the mean L2
distance between the chunks a policy gives with and without it over the same observations
(:func:`demo_observations`: built from demonstrations), for any global policy: a policy that
ignores force (``vision-global``) gives exactly 0. ``scripts/zero_force_ablation.py`` runs it.

**Checkpoint**: the directory layout, hashing and checks of :mod:`fp_adapter.learning.vision_policy`
(``model.pt`` + ``config.json``), with ``format`` :data:`CHECKPOINT_FORMAT` and a ``force``
object (:class:`ForceInputConfig`); every field is checked and bounded on load.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from fp_adapter.learning.local_checkpoint import CheckpointError
from fp_adapter.learning.vision_policy import (
    CONFIG_FILE,
    TrainSettings,
    VisionGlobalPolicy,
    VisionPolicyConfig,
    _field,
    _plot_losses,
    _read_config,
    _shift,
    build_dataset,
    camera_towers,
    encode_cameras,
    load_weights,
    pose_features,
    save_checkpoint,
    shipped_checkpoint,
    train_epoch,
)
from fp_adapter.runtime.free_space import CONTACT_N

__all__ = [
    "CHECKPOINT_FORMAT",
    "KINDS",
    "PLUGIN_NAMES",
    "ForceInputConfig",
    "ForceSettings",
    "ForceMotorNet",
    "ForceGlobalPolicy",
    "wrench_window",
    "contact_labels",
    "train_force_policy",
    "load_force_checkpoint",
    "load_global_checkpoint",
    "checkpoint_for",
    "parse_bool",
    "zero_force_observation",
    "demo_observations",
    "zero_force_ablation",
]

CHECKPOINT_FORMAT = "fp_adapter.force_global"
KINDS = ("vision-force", "foar")
#: The reference plug-in name of each kind (``plugins/<name with _>.py``).
PLUGIN_NAMES = {"vision-force": "vision-force-global", "foar": "foar-global"}
# Upper limits of the size fields of ForceInputConfig (bin_s in s).
FORCE_LIMITS: dict[str, float] = {"window": 1000, "force_dim": 4096, "bin_s": 10.0}
_GAP_S = 1.5e-3  # s: a history may start this much after its window (one 1 kHz tick + slack)


@dataclass(frozen=True)
class ForceInputConfig:
    """The wrench input: ``kind`` (:data:`KINDS`), ``window`` bins of ``bin_s`` s, the force MLP
    width ``force_dim``, ``wrench_mean`` / ``wrench_std`` (N x3, N*m x3) of the binned
    training wrench, ``contact_n`` (N) the contact label's force threshold (``foar``)."""

    kind: str = "vision-force"
    window: int = 10
    bin_s: float = 0.1
    force_dim: int = 64
    wrench_mean: tuple[float, ...] = (0.0,) * 6
    wrench_std: tuple[float, ...] = (1.0,) * 6
    contact_n: float = CONTACT_N


@dataclass(frozen=True)
class ForceSettings:
    """Training settings of the force input besides :class:`TrainSettings` (``bin_s`` None: the
    chunk's ``action_dt``; ``contact_weight``: weight of the contact loss, ``foar`` only)."""

    kind: str = "vision-force"
    window: int = 10
    bin_s: float | None = None
    force_dim: int = 64
    contact_n: float = CONTACT_N
    contact_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"force model kind must be one of {KINDS}, got {self.kind!r}")
        if not 1 <= self.window <= FORCE_LIMITS["window"]:
            raise ValueError(f"wrench window must be 1..{FORCE_LIMITS['window']:g} bins, got "
                             f"{self.window}")
        if self.bin_s is not None and not 0 < self.bin_s <= FORCE_LIMITS["bin_s"]:
            raise ValueError(f"wrench bin must be in (0, 10] s, got {self.bin_s}")
        if not self.contact_n > 0 or not self.contact_weight >= 0:
            raise ValueError(f"contact_n must be > 0 N and contact_weight >= 0, got "
                             f"{self.contact_n}, {self.contact_weight}")


# -- the wrench window ----------------------------------------------------------------------------
def wrench_window(t: np.ndarray, wrench: np.ndarray, t_query, window: int,
                  bin_s: float) -> np.ndarray:
    """(Q, window, 6) bin means of the stream ``wrench`` (N, 6) at times ``t`` (N,) s (strictly
    increasing) before each query time ``t_query`` (Q,) s, oldest bin first (module docstring)."""
    t = np.asarray(t, float)
    w = np.asarray(wrench, float)
    if t.ndim != 1 or w.shape != (t.shape[0], 6) or t.shape[0] == 0:
        raise ValueError(f"wrench stream: expected t (N,) and wrench (N, 6) with N >= 1, got "
                         f"{t.shape} and {w.shape}")
    tq = np.atleast_1d(np.asarray(t_query, float))
    edges = tq[:, None] - bin_s * np.arange(window, -1, -1)[None, :]  # (Q, W + 1), ascending
    idx = np.searchsorted(t, edges, side="right")  # samples <= edge
    csum = np.vstack([np.zeros((1, 6)), np.cumsum(w, axis=0)])
    lo, hi = idx[:, :-1], idx[:, 1:]
    count = (hi - lo)[..., None]
    mean = (csum[hi] - csum[lo]) / np.maximum(count, 1)
    held = w[np.clip(hi - 1, 0, t.shape[0] - 1)]  # the latest sample not after the bin's end
    return np.where(count > 0, mean, held)


def contact_labels(t: np.ndarray, wrench: np.ndarray, t_query, before_s: float, after_s: float,
                   contact_n: float) -> np.ndarray:
    """(Q,) 1.0 where the force norm of the stream exceeds ``contact_n`` (N) at any sample in
    ``[t_q - before_s, t_q + after_s]``, else 0.0."""
    t = np.asarray(t, float)
    over = np.concatenate([[0], np.cumsum(np.linalg.norm(np.asarray(wrench)[:, :3], axis=1)
                                          > contact_n)])
    tq = np.atleast_1d(np.asarray(t_query, float))
    lo = np.searchsorted(t, tq - before_s, side="left")
    hi = np.searchsorted(t, tq + after_s, side="right")
    return (over[hi] - over[lo] > 0).astype(np.float32)


def _history_window(obs: Mapping, fcfg: ForceInputConfig) -> np.ndarray:
    """(window, 6) wrench window of an observation's ``wrench_history`` at ``obs["t"]``."""
    hist = obs.get("wrench_history")
    if not isinstance(hist, Mapping) or "t" not in hist or "wrench" not in hist:
        raise ValueError("observation has no wrench_history {'t', 'wrench'}: this policy takes "
                         "a window of the 1 kHz wrench stream (fp_adapter_sims.env gives one; a robot "
                         "plug-in must add it to its observation dict)")
    t_obs = float(obs["t"])
    th = np.asarray(hist["t"], float)
    start = max(t_obs - fcfg.window * fcfg.bin_s, 0.0)
    if th.size == 0 or th[0] > start + _GAP_S:
        first = f"{th[0]:.4f} s" if th.size else "no samples"
        raise ValueError(f"observation wrench_history starts at {first}, after the start of the "
                         f"policy's {fcfg.window * fcfg.bin_s:g} s window ({start:.4f} s)")
    return wrench_window(th, hist["wrench"], [t_obs], fcfg.window, fcfg.bin_s)[0]


# -- model ----------------------------------------------------------------------------------------
def ForceMotorNet(cfg: VisionPolicyConfig, fcfg: ForceInputConfig):  # noqa: N802 - module factory
    """The network of the module docstring: ``forward(img, pose, wrench)`` with ``wrench`` the
    normalised window (B, window, 6) -> ``(deltas (B, H, 6) normalised, phi (B, feature_dim),
    contact logit (B,) or None)``; :attr:`gate_override` (None, or a probability in [0, 1])
    replaces the predicted contact probability of a ``foar`` net (tests, analysis)."""
    import torch

    nn = torch.nn
    if fcfg.kind not in KINDS:
        raise ValueError(f"force model kind must be one of {KINDS}, got {fcfg.kind!r}")

    class _Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv, self.extra_convs, n_img = camera_towers(cfg)
            self.pose = nn.Sequential(nn.Linear(9, 64), nn.ReLU())
            self.force = nn.Sequential(nn.Flatten(), nn.Linear(6 * fcfg.window, fcfg.force_dim),
                                       nn.ReLU(), nn.Linear(fcfg.force_dim, fcfg.force_dim),
                                       nn.ReLU())
            if fcfg.kind == "foar":
                self.contact = nn.Sequential(nn.Linear(n_img + 64, 64), nn.ReLU(),
                                             nn.Linear(64, 1))
            self.trunk = nn.Sequential(nn.Linear(n_img + 64 + fcfg.force_dim, 256), nn.ReLU(),
                                       nn.Linear(256, cfg.feature_dim), nn.ReLU())
            self.head = nn.Linear(cfg.feature_dim, cfg.horizon * 6)
            self.gate_override: float | None = None

        def forward(self, img, pose, wrench):
            vis = torch.cat([encode_cameras(self.conv, self.extra_convs, img, cfg.camera),
                             self.pose(pose)], dim=1)
            z = self.force(wrench)
            logit = None
            if fcfg.kind == "foar":
                logit = self.contact(vis).squeeze(-1)
                gate = (torch.sigmoid(logit).detach() if self.gate_override is None
                        else torch.full_like(logit, float(self.gate_override)))
                z = z * gate[:, None]
            phi = self.trunk(torch.cat([vis, z], dim=1))
            return self.head(phi).reshape(img.shape[0], cfg.horizon, 6), phi, logit

    return _Net()


# -- checkpoint -----------------------------------------------------------------------------------
def _read_force(conf: dict, cfg_path: Path) -> ForceInputConfig:
    f = conf.get("force")
    if not isinstance(f, dict):
        raise CheckpointError(cfg_path, "force", "missing or not an object")
    def get(key: str, kind, n: int | None = None, positive: bool = False):
        return _field(f, key, kind, cfg_path, n, positive, section="force")

    kind = get("kind", str)
    if kind not in KINDS:
        raise CheckpointError(cfg_path, "force.kind", f"expected one of {KINDS}, got {kind!r}")
    fcfg = ForceInputConfig(
        kind=kind, window=get("window", int, positive=True),
        bin_s=get("bin_s", float, positive=True), force_dim=get("force_dim", int, positive=True),
        wrench_mean=get("wrench_mean", list, 6), wrench_std=get("wrench_std", list, 6, True),
        contact_n=get("contact_n", float, positive=True))
    for key, limit in FORCE_LIMITS.items():
        if getattr(fcfg, key) > limit:
            raise CheckpointError(cfg_path, f"force.{key}", f"{getattr(fcfg, key)} exceeds the "
                                                            f"limit of {limit:g}")
    return fcfg


def load_force_checkpoint(path: str | os.PathLike):
    """``(vision config, force config, model in eval mode, the config.json dict)`` of the
    checkpoint directory (or its ``config.json``) ``path``; every problem is a
    :class:`CheckpointError` naming file and field."""
    p = Path(path)
    cfg_path = p if p.name == CONFIG_FILE else p / CONFIG_FILE
    conf, cfg = _read_config(cfg_path, CHECKPOINT_FORMAT)
    fcfg = _read_force(conf, cfg_path)
    model = load_weights(cfg_path, conf, lambda: ForceMotorNet(cfg, fcfg))
    return cfg, fcfg, model, conf


# -- runtime policy -------------------------------------------------------------------------------
def zero_force_observation(obs: Mapping) -> dict:
    """A copy of the observation dict ``obs`` with ``wrench`` and ``wrench_history["wrench"]``
    (when present) replaced by zeros; everything else is shared."""
    out = dict(obs)
    if "wrench" in out:
        out["wrench"] = np.zeros(6)
    hist = out.get("wrench_history")
    if isinstance(hist, Mapping) and "wrench" in hist:
        out["wrench_history"] = {**hist, "wrench": np.zeros_like(np.asarray(hist["wrench"],
                                                                            float))}
    return out


class ForceGlobalPolicy(VisionGlobalPolicy):
    """A trained :func:`ForceMotorNet` as a global policy (the output of
    :class:`~fp_adapter.learning.vision_policy.VisionGlobalPolicy`); ``zero_force``: zero the force
    inputs of every observation (the ablation). :attr:`last_contact_prob`: the contact
    probability of the last call (``foar``; None otherwise)."""

    def __init__(self, cfg: VisionPolicyConfig, fcfg: ForceInputConfig, model,
                 threads: int = 1, zero_force: bool = False) -> None:
        super().__init__(cfg, model, threads)
        self.fcfg = fcfg
        self.zero_force = bool(zero_force)
        self.last_contact_prob: float | None = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, zero_force: bool = False,
                        kind: str | None = None) -> ForceGlobalPolicy:
        """Load ``path``; ``kind`` (one of :data:`KINDS`): refuse a checkpoint of another kind
        (a plug-in named after one model must not run the other)."""
        cfg, fcfg, model, conf = load_force_checkpoint(path)
        if kind is not None and fcfg.kind != kind:
            raise CheckpointError(Path(path) / CONFIG_FILE, "force.kind",
                                  f"is {fcfg.kind!r}: a checkpoint of {PLUGIN_NAMES[fcfg.kind]}"
                                  f", not of {PLUGIN_NAMES.get(kind, kind)}")
        pol = cls(cfg, fcfg, model, zero_force=zero_force)
        seeds = conf.get("training", {}).get("demo_seeds")
        pol.train_seeds = None if seeds is None else [int(x) for x in seeds]
        return pol

    def _infer(self, obs: dict) -> dict:
        import torch

        if self.zero_force:
            obs = zero_force_observation(obs)
        img, pose = self._image_pose(obs)
        f = self.fcfg
        w = (_history_window(obs, f) - np.asarray(f.wrench_mean)) / np.asarray(f.wrench_std)
        with torch.no_grad():
            out, phi, logit = self.model(img, pose, torch.from_numpy(w.astype(np.float32))[None])
        self.last_contact_prob = None if logit is None else float(torch.sigmoid(logit)[0])
        return self._chunk(obs, out, phi)


def load_global_checkpoint(path: str | os.PathLike, zero_force: bool = False):
    """The learned global policy of a checkpoint directory of either format
    (``fp_adapter.vision_global``: a :class:`VisionGlobalPolicy`, which has no force input, or
    :data:`CHECKPOINT_FORMAT`)."""
    import json

    from fp_adapter.learning.vision_policy import CHECKPOINT_FORMAT as VISION_FORMAT

    cfg_path = Path(path) / CONFIG_FILE
    try:
        fmt = json.loads(cfg_path.read_text()).get("format")
    except (OSError, ValueError, AttributeError) as exc:
        raise CheckpointError(cfg_path, "file", f"unreadable or not a JSON object ({exc})") \
            from None
    if fmt == VISION_FORMAT:
        return VisionGlobalPolicy.from_checkpoint(path)
    if fmt == CHECKPOINT_FORMAT:
        return ForceGlobalPolicy.from_checkpoint(path, zero_force=zero_force)
    raise CheckpointError(cfg_path, "format", f"expected {VISION_FORMAT!r} or "
                                              f"{CHECKPOINT_FORMAT!r}, got {fmt!r}")


# -- plug-in helpers ------------------------------------------------------------------------------
def parse_bool(name: str, value: str | bool) -> bool:
    """``--option NAME=VALUE`` as a bool (true/false/1/0/yes/no); ``ValueError`` naming it."""
    if isinstance(value, bool):
        return value
    v = str(value).strip().lower()
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no"):
        return False
    raise ValueError(f"--option {name}={value!r}: expected true or false")


def checkpoint_for(task: str, options: Mapping[str, str], prefix: str, env_var: str,
                   shipped: Path) -> Path:
    """The checkpoint directory of a force-aware reference plug-in
    (:func:`~fp_adapter.learning.vision_policy.shipped_checkpoint`)."""
    return shipped_checkpoint(task, options, prefix, env_var, shipped,
                              "fp-adapter train-global DEMOS --model ... --out DIR")


def make_plugin_policy(ctx, kind: str, prefix: str, env_var: str,
                       shipped: Path) -> ForceGlobalPolicy:
    """The policy a reference plug-in registers: options ``checkpoint`` and ``zero_force``
    (others are an error naming them)."""
    unknown = sorted(set(ctx.options) - {"checkpoint", "zero_force"})
    if unknown:
        raise ValueError(f"{PLUGIN_NAMES[kind]}: unknown option(s) {unknown}; options are "
                         f"checkpoint=DIR, zero_force=true|false")
    zero = parse_bool("zero_force", ctx.options.get("zero_force", "false"))
    return ForceGlobalPolicy.from_checkpoint(
        checkpoint_for(ctx.task, ctx.options, prefix, env_var, shipped), zero_force=zero,
        kind=kind)


# -- the zero-force ablation ----------------------------------------------------------------------
def demo_observations(paths: Iterable[str | os.PathLike], camera: str = "global", every: int = 5,
                      history_s: float = 2.0) -> list[dict]:
    """Observation dicts (the rollout's shape) at every ``every``-th frame of the first camera of
    ``camera`` (several joined by ``+``: :func:`~fp_adapter.learning.vision_policy.camera_names`) in the
    episodes ``paths``: ``t`` (the frame's time), the measured TCP pose, twist and wrench at the
    latest state sample not after it, the last ``history_s`` s of the wrench stream, and each
    camera's latest frame not after ``t``."""
    from fp_adapter.data.reader import load_episode
    from fp_adapter.learning.vision_policy import camera_names

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    names = camera_names(camera)
    out = []
    for p in paths:
        ep = load_episode(p)
        st = ep.state
        seqs = [ep.images(c) for c in names]
        seq = seqs[0]
        for k in range(0, len(seq), every):
            fr = seq[k]
            images = {}
            for c, sq in zip(names, seqs, strict=True):
                j = int(np.searchsorted(sq.t, fr.t + 1e-9, side="right")) - 1
                if j >= 0:
                    f = sq[j]
                    images[c] = {"rgb": f.rgb, "t": f.t}
            i = max(int(np.searchsorted(st.t, fr.t, side="right")) - 1, 0)
            i0 = int(np.searchsorted(st.t, fr.t - history_s, side="left"))
            out.append({"t": float(fr.t), "tcp_pose": st.tcp_pose[i].copy(),
                        "tcp_twist": st.tcp_twist[i].copy(), "wrench": st.wrench[i].copy(),
                        "wrench_history": {"t": st.t[i0:i + 1].copy(),
                                           "wrench": st.wrench[i0:i + 1].copy()},
                        "gripper": 0.0, "images": images,
                        "meta": {"episode": Path(p).name}})
    if not out:
        raise ValueError(f"no {camera!r} frames in the given episodes")
    return out


def zero_force_ablation(policy: Callable[[dict], dict], observations: list[dict]) -> dict:
    """Does ``policy`` use force at all: over the same ``observations``, the distance between its
    chunk and its chunk with :func:`zero_force_observation` (positions of the waypoints, world).
    ``mean_l2_m`` / ``max_l2_m``: mean / max over observations of the L2 norm of the (H, 3)
    position difference (m); ``mean_waypoint_mm``: mean per-waypoint distance (mm);
    ``changed_fraction``: share of observations whose chunk changed at all."""
    if not observations:
        raise ValueError("zero_force_ablation needs at least one observation")
    dists, per_wp = [], []
    for obs in observations:
        a = policy(obs)
        b = policy(zero_force_observation(obs))
        pa, pb = np.asarray(a["poses"], float)[:, :3], np.asarray(b["poses"], float)[:, :3]
        if pa.shape != pb.shape:
            raise ValueError(f"chunk shapes differ with zeroed force: {pa.shape} vs {pb.shape}")
        d = pa - pb
        dists.append(float(np.linalg.norm(d)))
        per_wp.append(float(np.linalg.norm(d, axis=1).mean()))
    dist = np.array(dists)
    return {"observations": len(observations), "mean_l2_m": float(dist.mean()),
            "max_l2_m": float(dist.max()), "mean_waypoint_mm": 1e3 * float(np.mean(per_wp)),
            "changed_fraction": float((dist > 0).mean())}


# -- training -------------------------------------------------------------------------------------
def _force_data(paths: list[Path], t_samples: np.ndarray, episode: np.ndarray, s: TrainSettings,
                f: ForceSettings, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Raw wrench windows (S, window, 6) and contact labels (S,) of the dataset's samples."""
    from fp_adapter.data.reader import load_episode

    windows = np.empty((t_samples.shape[0], f.window, 6))
    labels = np.empty(t_samples.shape[0], np.float32)
    for k, p in enumerate(paths):
        rows = np.nonzero(episode == k)[0]
        if rows.size == 0:
            continue
        st = load_episode(p).state
        windows[rows] = wrench_window(st.t, st.wrench, t_samples[rows], f.window, bin_s)
        labels[rows] = contact_labels(st.t, st.wrench, t_samples[rows], bin_s,
                                      s.horizon * s.action_dt, f.contact_n)
    return windows, labels


def train_force_policy(demo_dir: str | os.PathLike, out_dir: str | os.PathLike,
                       settings: TrainSettings | None = None, force: ForceSettings | None = None,
                       progress: bool = True) -> dict:
    """Train a force-aware baseline (``force.kind``) on the episodes in ``demo_dir`` as
    :func:`fp_adapter.learning.vision_policy.train_vision_policy` trains the vision-only policy (same
    samples, targets, augmentation, optimiser, validation split and best-validation weights),
    and write the checkpoint to ``out_dir``. Returns its summary plus ``model``,
    ``wrench_window_s``, ``contact_fraction`` (share of training samples labelled in contact)
    and, for ``foar``, ``val_contact_accuracy``."""
    import torch
    from tqdm import tqdm

    from fp_adapter.data.command_stream import require_command_streams
    from fp_adapter.data.reader import list_episodes, load_episode
    from fp_adapter.data.seeds import episode_seeds
    from fp_adapter.learning.local_dataset import TARGETS

    s = TrainSettings() if settings is None else settings
    f = ForceSettings() if force is None else force
    t0 = time.perf_counter()
    paths = list_episodes(demo_dir)
    if not paths:
        raise ValueError(f"{demo_dir}: no episode files (collect some with `fp-adapter collect`)")
    if s.targets not in TARGETS:
        raise ValueError(f"targets must be one of {TARGETS}, got {s.targets!r}")
    if s.targets != "measured":
        require_command_streams(paths)
    tasks = sorted({load_episode(p).task for p in paths})
    bin_s = s.action_dt if f.bin_s is None else f.bin_s
    torch.set_num_threads(s.threads)
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    data = build_dataset(paths, s.horizon, s.action_dt, s.image_size, s.camera, s.targets,
                         s.episode_end)
    wraw, contact = _force_data(paths, data["t"], data["episode"], s, f, bin_s)
    n_val = int(round(s.val_fraction * len(paths))) if len(paths) > 1 else 0
    val_eps = set(rng.permutation(len(paths))[:n_val].tolist())
    is_val = np.array([e in val_eps for e in data["episode"]])
    tr = ~is_val
    d_flat = data["deltas"][tr].reshape(-1, 6)
    w_flat = wraw[tr].reshape(-1, 6)
    cfg = VisionPolicyConfig(
        image_size=s.image_size, camera=s.camera, horizon=s.horizon, action_dt=s.action_dt,
        channels=tuple(s.channels), feature_dim=s.feature_dim,
        pos_mean=tuple(data["poses"][tr, :3].mean(0).tolist()),
        pos_std=tuple(np.maximum(data["poses"][tr, :3].std(0), 1e-3).tolist()),
        delta_mean=tuple(d_flat.mean(0).tolist()),
        delta_std=tuple(np.maximum(d_flat.std(0), 1e-4).tolist()), task=",".join(tasks))
    fcfg = ForceInputConfig(kind=f.kind, window=f.window, bin_s=bin_s, force_dim=f.force_dim,
                            wrench_mean=tuple(w_flat.mean(0).tolist()),
                            # 0.1 N / 0.01 N*m floors: demos without contact on an axis
                            wrench_std=tuple(np.maximum(w_flat.std(0), [0.1] * 3 + [0.01] * 3)
                                             .tolist()), contact_n=f.contact_n)
    img_all = torch.from_numpy(data["images"]).permute(0, 3, 1, 2).contiguous()  # uint8
    pose_all = torch.from_numpy(pose_features(data["poses"], cfg))
    w_all = torch.from_numpy(((wraw - np.asarray(fcfg.wrench_mean))
                              / np.asarray(fcfg.wrench_std)).astype(np.float32))
    c_all = torch.from_numpy(contact)
    tgt_all = torch.from_numpy(((data["deltas"] - np.asarray(cfg.delta_mean))
                                / np.asarray(cfg.delta_std)).astype(np.float32))
    tr_idx, va_idx = np.nonzero(tr)[0], np.nonzero(is_val)[0]
    model = ForceMotorNet(cfg, fcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    steps_per_epoch = max(1, math.ceil(tr_idx.shape[0] / s.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=s.epochs * steps_per_epoch)
    gen = torch.Generator().manual_seed(s.seed)
    loss_fn = torch.nn.SmoothL1Loss(beta=0.5)
    bce = torch.nn.BCEWithLogitsLoss()

    def losses(idx, augment: bool):
        img = img_all[idx].float() / 255.0 - 0.5
        if augment:
            img = _shift(img, s.shift_px, gen)
        pred, _, logit = model(img, pose_all[idx], w_all[idx])
        loss = loss_fn(pred, tgt_all[idx])
        if logit is not None:
            loss = loss + f.contact_weight * bce(logit, c_all[idx])
        return loss, logit

    train_curve, val_curve = [], []
    best, best_state, val_acc = math.inf, None, None
    n_params = int(sum(p.numel() for p in model.parameters()))
    bar = tqdm(total=s.epochs * steps_per_epoch, desc=f"train-global ({f.kind})", unit="step",
               disable=not progress)
    for _ in range(s.epochs):
        model.train()
        perm = rng.permutation(tr_idx)
        train_curve.append(train_epoch(perm, s.batch_size, lambda idx: losses(idx, True)[0], opt,
                                       sched, bar))
        if va_idx.shape[0]:
            model.eval()
            with torch.no_grad():
                idx = torch.from_numpy(va_idx)
                loss, logit = losses(idx, False)
            val_curve.append(float(loss))
            if val_curve[-1] < best:
                best = val_curve[-1]
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                if logit is not None:
                    val_acc = float(((logit > 0).float() == c_all[idx]).float().mean())
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "loss.png"
    _plot_losses(png, train_curve, val_curve)
    summary = {"out": str(out), "model": PLUGIN_NAMES[f.kind], "episodes": len(paths),
               "val_episodes": n_val, "samples": int(data["images"].shape[0]),
               "epochs": s.epochs, "train_loss": round(train_curve[-1], 5),
               "val_loss": round(min(val_curve), 5) if val_curve else None,
               "wall_s": round(time.perf_counter() - t0, 1), "loss_png": str(png),
               "targets": s.targets, "params": n_params,
               "wrench_window_s": round(f.window * bin_s, 6),
               "contact_fraction": round(float(contact[tr].mean()), 4)}
    if f.kind == "foar":
        summary["val_contact_accuracy"] = None if val_acc is None else round(val_acc, 4)
    extra = {"action_targets": s.targets, "force": asdict(fcfg), "training": {
        **asdict(s), **{f"force_{k}": v for k, v in asdict(replace(f, bin_s=bin_s)).items()},
        "demos": str(demo_dir), "episodes": [p.name for p in paths],
        "demo_seeds": episode_seeds(paths), "train_curve": train_curve, "val_curve": val_curve,
        **{k: summary[k] for k in ("samples", "train_loss", "val_loss", "wall_s", "params",
                                   "contact_fraction")}}}
    save_checkpoint(out, model, cfg, extra, fmt=CHECKPOINT_FORMAT)
    return summary
