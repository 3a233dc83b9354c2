"""Training of the local force policy: loop, validation metrics, DDP, checkpoints, loss curves.

:func:`train` (behind ``fp-adapter train DIR --out CKPT_DIR``):

* **Data**: the episodes of ``DIR`` with ``/labels/<label_method>`` (``adaptive`` by default),
  split by episode (:func:`fp_adapter.learning.local_dataset.split_episodes`, seeded); normalisation
  statistics from the training split only, stored in the weights. The action chunks are the
  demonstrations' commanded pose targets (``targets="commanded"``, the default; every episode
  needs a command stream, checked before anything loads) or their measured TCP poses
  (``"measured"``); the choice is in the checkpoint (``features.action_targets``).
* **Optimisation** (supplementary "Training"): AdamW, lr 1e-4, cosine annealing over all steps of
  the run (per step, to 0), loss ``1 L_MIP + 1 L_frame + 1 L_wrench + 0.1 L_mask``
  (:func:`fp_adapter.learning.local_network.local_policy_losses`), gradient-norm clipping at 1, random
  image shifts of up to 4 px.
* **Every epoch** (rank 0): validation losses and metrics (:func:`evaluate`), then
  ``CKPT_DIR/model.safetensors`` + ``config.json`` (:mod:`fp_adapter.learning.local_checkpoint`),
  ``train_state.safetensors`` + ``train_state.json`` (AdamW moments, epoch, step, history) for
  ``resume``, ``metrics.json`` and ``loss_curves.png``; ``config.json``'s ``training`` records
  the split and ``demo_seeds`` (the layout seeds of every episode used, training and validation
  split, so that evaluations can warn on overlap); all atomic, so an interrupted run resumes
  from its last finished epoch with the same result as an uninterrupted one (the shuffles, image
  shifts, phi ages and MIP noise of epoch ``e`` come from ``seed`` and ``e`` alone).
* **Candidates** (``candidate_every`` K > 0, ``--select-every K``): the checkpoint of every K-th
  epoch and of the last also goes to ``CKPT_DIR/candidates/epoch_NNN/``, for closed-loop
  selection (:mod:`fp_adapter.learning.model_selection`, run after training by the CLI).
* **DDP**: under ``torchrun`` (``WORLD_SIZE`` > 1) each process joins the group (NCCL on CUDA,
  gloo on CPU), takes every ``WORLD_SIZE``-th sample of the epoch's shuffle (same number of steps
  on every rank) and wraps the model in ``DistributedDataParallel``; the batch size is per
  process. Without ``torchrun`` it is a plain single process. The device is CUDA (``LOCAL_RANK``)
  when one is available, else the CPU with ``threads`` intra-op threads.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fp_adapter.atomic_io import atomic_write
from fp_adapter.data.command_stream import require_command_streams
from fp_adapter.data.reader import list_episodes
from fp_adapter.data.seeds import episode_seeds
from fp_adapter.learning.local_checkpoint import (
    CONFIG_FILE,
    bytes_to_tensors,
    load_checkpoint,
    read_config,
    save_checkpoint,
    tensors_to_bytes,
)
from fp_adapter.learning.local_dataset import (
    EPISODE_ENDS,
    TARGETS,
    DerivedPhi,
    LocalDataset,
    PhiSource,
    compute_stats,
    load_dataset,
    split_episodes,
)
from fp_adapter.learning.local_network import (
    LocalPolicyConfig,
    LocalPolicyNet,
    LossWeights,
    local_policy_losses,
)
from fp_adapter.learning.model_selection import (
    SELECTION_FILE,
    candidate_dir,
    candidate_epochs,
    check_no_candidates,
)

__all__ = ["TrainConfig", "train", "evaluate", "plot_curves", "PolicyWithLoss", "dist_env"]

STATE_FILE = "train_state.safetensors"
STATE_JSON = "train_state.json"
METRICS_FILE = "metrics.json"
CURVES_FILE = "loss_curves.png"
LOSS_KEYS = ("total", "act", "frame", "wrench", "mask")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a run (``config.json`` ``training.settings``): ``epochs``, ``batch_size`` (per
    process), ``lr`` (AdamW peak, cosine to 0), ``weight_decay``, ``val_fraction`` (episodes held
    out), ``seed``, ``threads`` (CPU intra-op threads), ``device`` (``auto`` | ``cpu`` |
    ``cuda``), ``label_method``, ``camera`` (wrist), ``phi_max_age`` (s), ``image_shift`` (px),
    ``grad_clip`` (max gradient norm; 0 = off), ``eval_batch_size``, ``loss`` weights,
    ``force_scale`` (log-uniform range of the per-sample factor on the force history:
    :meth:`~fp_adapter.learning.local_dataset.LocalDataset.batch`), ``targets`` (where the action chunks
    come from: ``"commanded"``, ``"measured"`` or ``"hybrid"``,
    :data:`~fp_adapter.learning.local_dataset.TARGETS`), ``episode_end`` (what a chunk past an
    episode's end holds: ``"hold"`` or ``"extend"``,
    :data:`~fp_adapter.learning.local_dataset.EPISODE_ENDS`)."""

    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    seed: int = 0
    threads: int = 2
    device: str = "auto"
    label_method: str = "adaptive"
    camera: str = "wrist"
    phi_max_age: float = 0.5
    image_shift: int = 4
    force_scale: tuple[float, float] = (0.5, 2.0)
    grad_clip: float = 1.0
    eval_batch_size: int = 256
    loss: LossWeights = field(default_factory=LossWeights)
    targets: str = "commanded"
    episode_end: str = "hold"

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "threads", "eval_batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("lr must be > 0, weight_decay and grad_clip >= 0")
        lo, hi = self.force_scale
        if not 0 < lo <= hi:
            raise ValueError(f"force_scale must be (lo, hi) with 0 < lo <= hi, got "
                             f"{self.force_scale!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.targets not in TARGETS:
            raise ValueError(f"targets must be one of {TARGETS}, got {self.targets!r}")
        if self.episode_end not in EPISODE_ENDS:
            raise ValueError(f"episode_end must be one of {EPISODE_ENDS}, got "
                             f"{self.episode_end!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class PolicyWithLoss(nn.Module):
    """The network and its loss in one ``forward(batch, generator)`` (what DDP wraps)."""

    def __init__(self, net: LocalPolicyNet, weights: LossWeights) -> None:
        super().__init__()
        self.net = net
        self.weights = weights

    def forward(self, batch: dict[str, torch.Tensor],
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        return local_policy_losses(self.net, batch, self.weights, generator)


# -- distributed --------------------------------------------------------------------------------
def dist_env() -> tuple[int, int, int]:
    """``(world_size, rank, local_rank)`` from torchrun's environment (1, 0, 0 without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def _device(cfg: TrainConfig, local_rank: int) -> torch.device:
    if cfg.device == "cpu" or (cfg.device == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but CUDA is not available")
    return torch.device("cuda", local_rank)


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


# -- evaluation ---------------------------------------------------------------------------------
def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = (a * b).sum(axis=-1) / np.maximum(
        np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


@torch.no_grad()
def evaluate(net: LocalPolicyNet, ds: LocalDataset, batch_size: int = 256, seed: int = 12345,
             weights: LossWeights | None = None,
             device: torch.device | str = "cpu") -> dict[str, Any]:
    """Validation losses and metrics on every sample of ``ds`` (fixed phi ages and MIP noise
    from ``seed``; no image shift), the network in eval mode:

    * ``loss.<k>``: the sample-weighted mean of each loss;
    * ``mask_acc``: per-axis accuracy of ``mask_prob > 0.5`` ([x, y, z, rx, ry, rz]) and
      ``mask_acc_min`` the worst axis;
    * ``force_axis_err_deg_median``: angle between the predicted and the labelled frame axis of
      every force-controlled translational axis (z in surface mode), over those rows;
    * ``force_err_rel``: reference-force error relative to the demonstrated force on the
      force-controlled translational axes, ``sum |f_pred - f| / sum |f|``, and
      ``force_err_rel_median`` the per-row median of ``|f_pred - f|_2 / |f|_2``;
    * ``action_pos_err_mm``: mean position error of the predicted chunk (mm, all steps) and
      ``action_first_pos_err_mm`` of its first step.
    """
    weights = weights or LossWeights()
    was_training = net.training
    net.eval()
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    sums = dict.fromkeys(LOSS_KEYS, 0.0)
    n = len(ds)
    pm, lm, pR, lR, pw, lw, pa, la = [], [], [], [], [], [], [], []
    for s in range(0, n, batch_size):
        items = np.arange(s, min(n, s + batch_size))
        b = {k: v.to(device) for k, v in ds.batch(items, rng, 0).items()}
        losses = local_policy_losses(net, b, weights, gen)
        for k in LOSS_KEYS:
            sums[k] += float(losses[k]) * len(items)
        out = net.predict(b["image"], b["proprio"], b["phi"])
        pm.append(out["mask_prob"].cpu().numpy())
        pR.append(out["frame_R"].cpu().numpy())
        pw.append(out["wrench"].cpu().numpy())
        pa.append(out["actions"].cpu().numpy())
        lm.append(b["mask"].cpu().numpy())
        lR.append(b["frame_R"].cpu().numpy())
        lw.append(b["wrench"].cpu().numpy())
        la.append(b["actions"].cpu().numpy())
    net.train(was_training)
    pm, lm, pR, lR = map(np.concatenate, (pm, lm, pR, lR))
    pw, lw, pa, la = map(np.concatenate, (pw, lw, pa, la))
    acc = ((pm > 0.5) == (lm > 0.5)).mean(axis=0)
    force = lm[:, :3] > 0.5
    rows, axes = np.nonzero(force)
    ang = _angle_deg(pR[rows, :, axes], lR[rows, :, axes])
    err = np.abs(pw[:, :3] - lw[:, :3])
    f_abs = np.abs(lw[:, :3])
    tot = float(np.where(force, f_abs, 0.0).sum())
    row_any = force.any(axis=1)
    e_row = np.sqrt(np.where(force, err ** 2, 0.0).sum(axis=1))[row_any]
    f_row = np.sqrt(np.where(force, f_abs ** 2, 0.0).sum(axis=1))[row_any]
    pos_err = np.linalg.norm(pa[..., :3] - la[..., :3], axis=-1) * 1e3
    nan = float("nan")
    return {
        **{f"loss.{k}": v / max(n, 1) for k, v in sums.items()},
        "samples": n,
        "force_rows": int(row_any.sum()),
        "mask_acc": [round(float(a), 5) for a in acc],
        "mask_acc_min": float(acc.min()) if n else nan,
        "force_axis_err_deg_median": float(np.median(ang)) if ang.size else nan,
        "force_axis_err_deg_p90": float(np.percentile(ang, 90)) if ang.size else nan,
        "force_err_rel": float(np.where(force, err, 0.0).sum() / tot) if tot > 0 else nan,
        "force_err_rel_median": float(np.median(e_row / np.maximum(f_row, 1e-9)))
        if e_row.size else nan,
        "demo_force_n_mean": float(f_row.mean()) if f_row.size else nan,
        "action_pos_err_mm": float(pos_err.mean()),
        "action_first_pos_err_mm": float(pos_err[:, 0].mean()),
    }


# -- curves -------------------------------------------------------------------------------------
def plot_curves(history: list[dict[str, Any]], out_png: str | os.PathLike) -> Path:
    """Loss curves (train and validation per epoch, each loss, log scale) to a PNG, atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(LOSS_KEYS), figsize=(3.6 * len(LOSS_KEYS), 3.2))
    fig.subplots_adjust(left=0.04, right=0.99, bottom=0.16, top=0.9, wspace=0.28)
    ep = [h["epoch"] for h in history]
    for ax, k in zip(axes, LOSS_KEYS, strict=True):
        ax.plot(ep, [h["train"][k] for h in history], "o-", label="train")
        val = [h["val"].get(f"loss.{k}") if h.get("val") else None for h in history]
        if any(v is not None for v in val):
            ax.plot(ep, [np.nan if v is None else v for v in val], "s-", label="validation")
        ax.set_title(f"L_{k}" if k != "total" else "total (weighted)")
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return atomic_write(out_png, buf.getvalue())


# -- resume state -------------------------------------------------------------------------------
def _save_state(out: Path, opt: torch.optim.Optimizer, names: list[str], meta: dict) -> None:
    tensors = {}
    for i, p in enumerate(opt.param_groups[0]["params"]):
        st = opt.state.get(p, {})
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                tensors[f"{names[i]}.{k}"] = st[k]
        if "step" in st:
            tensors[f"{names[i]}.step"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    atomic_write(out / STATE_FILE, tensors_to_bytes(tensors))
    atomic_write(out / STATE_JSON, (json.dumps(meta, indent=2) + "\n").encode())


def _load_state(out: Path, opt: torch.optim.Optimizer, names: list[str]) -> dict:
    path = out / STATE_JSON
    if not path.is_file() or not (out / STATE_FILE).is_file():
        raise ValueError(f"{out}: no {STATE_JSON} / {STATE_FILE} to resume from")
    meta = json.loads(path.read_text())
    tensors = bytes_to_tensors((out / STATE_FILE).read_bytes(), out / STATE_FILE)
    for i, p in enumerate(opt.param_groups[0]["params"]):
        key = names[i]
        if f"{key}.exp_avg" not in tensors:
            continue
        st = opt.state[p]
        for k in ("exp_avg", "exp_avg_sq"):
            v = tensors[f"{key}.{k}"]
            if v.shape != p.shape:
                raise ValueError(f"{out / STATE_FILE}: {key}.{k}: shape {tuple(v.shape)}, "
                                 f"parameter has {tuple(p.shape)}")
            st[k] = v.to(p.device, p.dtype)
        st["step"] = torch.tensor(float(tensors[f"{key}.step"][0]))
    return meta


# -- the loop -----------------------------------------------------------------------------------
def _cosine(step: int, total: int, lr: float) -> float:
    return 0.5 * lr * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


def _shard(n: int, epoch: int, seed: int, world: int, rank: int) -> np.ndarray:
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    per = n // world if world > 1 else n
    return perm[rank::world][:per]


def _epoch_losses(sums: dict[str, float], count: int) -> dict[str, float]:
    return {k: v / max(count, 1) for k, v in sums.items()}


def _check_fresh(out: Path, resume: bool) -> None:
    if not resume and (out / CONFIG_FILE).exists():
        raise ValueError(f"{out}: holds a checkpoint already; pass resume (--resume) to continue "
                         f"it, or choose another output directory")


def _last_epoch_weights(out: Path, prev: dict, done_epochs: int) -> Path:
    """Where a resumed run's weights are: ``out`` itself, or, when its checkpoint was chosen by
    closed-loop selection (a ``selection`` record), the candidate of its last epoch (always
    written); a stale ``selection.json`` is removed, since ``out`` is about to change."""
    if "selection" not in prev:
        return out
    last = candidate_dir(out, done_epochs)
    if not (last / CONFIG_FILE).is_file():
        raise ValueError(f"{out / CONFIG_FILE}: holds the checkpoint selected from epoch "
                         f"{prev['selection'].get('chosen_epoch')}, and the candidate of the last "
                         f"epoch {done_epochs} ({last}) is missing: cannot resume")
    (out / SELECTION_FILE).unlink(missing_ok=True)
    return last


def _demo_origin(paths: list[Path]) -> dict[str, str]:
    """``demo_task`` / ``demo_backend``: the task and simulator of the training episodes (one
    value each, or the sorted values joined with ``+``)."""
    import h5py

    seen: dict[str, set[str]] = {"task": set(), "backend": set()}
    for p in paths:
        with h5py.File(p, "r") as f:
            for key in seen:
                seen[key].add(str(f.attrs.get(key, "unknown")))
    return {f"demo_{k}": "+".join(sorted(v)) for k, v in seen.items()}


def train(data_dir: str | os.PathLike, out_dir: str | os.PathLike,
          cfg: TrainConfig = TrainConfig(), model_cfg: LocalPolicyConfig | None = None,
          resume: bool = False, progress: bool = True, phi_source: PhiSource | None = None,
          episode_filter: Callable[[list[Path]], list[Path]] | None = None,
          candidate_every: int = 0) -> dict[str, Any]:
    """Train on the labelled episodes of ``data_dir`` into the checkpoint directory ``out_dir``
    (module docstring); returns a summary (epochs, wall time, params, final validation metrics,
    the episodes of each split). ``phi_source``: :class:`~fp_adapter.learning.local_dataset.DerivedPhi`
    by default. ``episode_filter`` may restrict the episode list (tests). ``candidate_every``
    (> 0): also write the checkpoint of every ``candidate_every``-th epoch and of the last to
    ``out_dir/candidates/epoch_NNN`` for closed-loop selection
    (:mod:`fp_adapter.learning.model_selection`). Resuming a run whose checkpoint was selected continues
    from the weights of its last epoch (its candidate), not the selected ones."""
    t_start = time.perf_counter()
    world, rank, local_rank = dist_env()
    device = _device(cfg, local_rank)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cpu":
        torch.set_num_threads(cfg.threads)
    else:
        torch.cuda.set_device(device)
    out = Path(out_dir)
    _check_fresh(out, resume)
    if candidate_every < 0:
        raise ValueError(f"candidate_every must be >= 0, got {candidate_every}")
    if candidate_every and not resume:
        check_no_candidates(out)
    asked, model_cfg = model_cfg, model_cfg or LocalPolicyConfig()
    paths = list_episodes(data_dir, required=True)
    if episode_filter is not None:
        paths = episode_filter(paths)
    if cfg.targets != "measured":
        require_command_streams(paths)
    train_paths, val_paths = split_episodes(paths, cfg.val_fraction, cfg.seed)
    prev = None
    if resume:
        prev = read_config(out)
        if asked is not None and asked.history != prev["model"].history:
            raise ValueError(f"{out / CONFIG_FILE}: model.history is {prev['model'].history}, "
                             f"this run's {asked.history}: resume keeps the network")
        model_cfg = prev["model"]  # a resumed run keeps its network
        state_json = out / STATE_JSON
        if not state_json.is_file():
            raise ValueError(f"{out}: no {STATE_JSON} to resume from")
        done_epochs = int(json.loads(state_json.read_text())["epoch"])
        if done_epochs >= cfg.epochs:
            raise ValueError(f"{out}: already trained for {done_epochs} epochs; nothing to do "
                             f"(raise the number of epochs to continue)")
        done = prev["training"]["split"]
        if done != {"train": [p.name for p in train_paths], "val": [p.name for p in val_paths]}:
            raise ValueError(f"{out / CONFIG_FILE}: training.split differs from the split of "
                             f"{data_dir} with seed {cfg.seed}: resume needs the same data")
        done_targets = prev["features"].get("action_targets", "measured")
        if done_targets != cfg.targets:
            raise ValueError(f"{out / CONFIG_FILE}: features.action_targets is {done_targets!r}, "
                             f"this run's targets {cfg.targets!r}: resume needs the same targets")
        done_end = prev["training"].get("settings", {}).get("episode_end", "hold")
        if done_end != cfg.episode_end:
            raise ValueError(f"{out / CONFIG_FILE}: training.settings.episode_end is {done_end!r}, "
                             f"this run's {cfg.episode_end!r}: resume needs the same episode end")
    phi_source = phi_source or DerivedPhi()
    load = lambda ps: load_dataset(  # noqa: E731
        ps, cfg.label_method, model_cfg.image_size, model_cfg.history, model_cfg.horizon,
        phi_source, cfg.phi_max_age, cfg.camera, progress and rank == 0, cfg.targets,
        cfg.episode_end)
    train_ds = load(train_paths)
    val_ds = load(val_paths) if val_paths else None
    if phi_source.dim != model_cfg.phi_dim:
        if prev is not None:
            raise ValueError(f"{out / CONFIG_FILE}: model.phi_dim {model_cfg.phi_dim} differs from "
                             f"the phi source's {phi_source.dim}")
        model_cfg = replace(model_cfg, phi_dim=int(phi_source.dim))
    torch.manual_seed(cfg.seed)
    net = LocalPolicyNet(model_cfg)
    if prev is None:
        net.set_stats({k: (torch.from_numpy(m), torch.from_numpy(s))
                       for k, (m, s) in compute_stats(train_ds, cfg.seed).items()})
    else:
        if prev["phi"] != phi_source.describe():
            raise ValueError(f"{out / CONFIG_FILE}: phi {prev['phi']} differs from this run's "
                             f"{phi_source.describe()}: resume needs the same phi source")
        net, _ = load_checkpoint(_last_epoch_weights(out, prev, done_epochs))
    net.to(device).train()
    module = PolicyWithLoss(net, cfg.loss).to(device)
    model: nn.Module = module
    if world > 1:
        model = nn.parallel.DistributedDataParallel(
            module, device_ids=[device.index] if device.type == "cuda" else None)
    names = [n for n, _ in net.named_parameters()]
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: list[dict] = []
    start_epoch, step = 0, 0
    if prev is not None:
        meta = _load_state(out, opt, names)
        history, start_epoch, step = meta["history"], int(meta["epoch"]), int(meta["step"])
    n_local = len(_shard(len(train_ds), 0, cfg.seed, world, rank))
    steps_per_epoch = math.ceil(n_local / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch
    summary_base = {
        "settings": cfg.to_dict(), "world_size": world,
        "split": {"train": [p.name for p in train_paths], "val": [p.name for p in val_paths]},
        "data_dir": str(Path(data_dir).resolve()), **_demo_origin(train_paths),
        "demo_seeds": episode_seeds([*train_paths, *val_paths]),
        "train_samples": len(train_ds),
        "val_samples": 0 if val_ds is None else len(val_ds)}
    val_metrics: dict[str, Any] = {}
    for epoch in range(start_epoch, cfg.epochs):
        t_ep = time.perf_counter()
        items = _shard(len(train_ds), epoch, cfg.seed, world, rank)
        rng = np.random.default_rng([cfg.seed, epoch, rank, 1])
        gen = torch.Generator().manual_seed(cfg.seed * 100003 + epoch * 1009 + rank)
        sums = dict.fromkeys(LOSS_KEYS, 0.0)
        bar = range(0, len(items), cfg.batch_size)
        if progress and rank == 0:
            from tqdm import tqdm

            bar = tqdm(bar, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", leave=False)
        count = 0
        for s in bar:
            idx = items[s:s + cfg.batch_size]
            batch = {k: v.to(device, non_blocking=True)
                     for k, v in train_ds.batch(idx, rng, cfg.image_shift,
                                                   cfg.force_scale).items()}
            lr = _cosine(step, total_steps, cfg.lr)
            for g in opt.param_groups:
                g["lr"] = lr
            losses = model(batch, gen)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            for k in LOSS_KEYS:
                sums[k] += float(losses[k].detach()) * len(idx)
            count += len(idx)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{float(losses['total'].detach()):.4f}", lr=f"{lr:.2e}")
        train_losses = _epoch_losses(sums, count)
        if world > 1:
            vec = torch.tensor([sums[k] for k in LOSS_KEYS] + [count], dtype=torch.float64,
                               device=device)
            torch.distributed.all_reduce(vec)
            train_losses = {k: float(vec[i] / vec[-1]) for i, k in enumerate(LOSS_KEYS)}
        if rank == 0:
            val_metrics = (evaluate(net, val_ds, cfg.eval_batch_size, weights=cfg.loss,
                                    device=device) if val_ds is not None else {})
            history.append({"epoch": epoch + 1, "step": step, "train": train_losses,
                            "val": val_metrics, "epoch_s": round(time.perf_counter() - t_ep, 2)})
            training = {**summary_base, "epochs_done": epoch + 1, "steps_done": step,
                        "params": net.n_params(), "final_val": val_metrics}
            save_checkpoint(out, net, phi_source.describe(), training, cfg.camera,
                            cfg.label_method, cfg.targets)
            if candidate_every and epoch + 1 in candidate_epochs(cfg.epochs, candidate_every):
                save_checkpoint(candidate_dir(out, epoch + 1), net, phi_source.describe(),
                                training, cfg.camera, cfg.label_method, cfg.targets)
            _save_state(out, opt, names, {"epoch": epoch + 1, "step": step, "history": history})
            atomic_write(out / METRICS_FILE, (json.dumps(
                {"history": history, "final_val": val_metrics}, indent=2) + "\n").encode())
            plot_curves(history, out / CURVES_FILE)
        _barrier(world)
    final = history[-1]["val"] if history else {}
    return {"out": str(out), "epochs": cfg.epochs, "steps": step, "params": net.n_params(),
            "train_samples": len(train_ds), "val_samples": summary_base["val_samples"],
            "train_episodes": len(train_paths), "val_episodes": len(val_paths),
            "wall_s": round(time.perf_counter() - t_start, 1), "final_val": final,
            "final_train": history[-1]["train"] if history else {}}
