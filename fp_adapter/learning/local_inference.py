"""Real-time local force policy: the scheduler's ``LocalPolicy`` over a trained checkpoint.

:class:`LocalForcePolicy` is called by the scheduler's local worker at 50 Hz with an
:class:`~fp_adapter.runtime.policies.Observation` and returns a
:class:`~fp_adapter.runtime.policies.LocalAction`. Per call it

1. appends the measured TCP pose and wrench to its own history (the scheduler passes only the
   current state) and builds the T_o-step proprioception with the training code's
   :func:`~fp_adapter.learning.local_dataset.proprio_features` (latest sample at or before each 20 ms
   step, held before the first call);
2. takes the latest wrist frame from ``obs.extra["images"][camera]`` (the tasks' observation dict:
   ``{"rgb": uint8 HxWx3, "t": s, ...}``) and recomputes the vision embedding only when that frame
   (its time stamp) or phi changed since the previous call, so at 15 Hz images most 50 Hz steps
   skip the CNN;
3. uses ``obs.phi``, the global feature of the latest global chunk (the scheduler forwards it);
   before the first global chunk, when ``obs.phi`` is None, the training split's mean phi (the
   network's neutral input);
4. runs the fusion, the structure head and the two MIP passes, and converts: the frame rotation
   (relative to the TCP at ``obs.t``) to a quaternion ``[w, x, y, z]``, the mask logits to
   probabilities, the wrench to IF axes in N / N*m, the T_a relative poses to absolute poses due
   at ``obs.t + j * dt`` (:meth:`LocalAction.from_deltas`).

The reference wrench is clipped to ``+-max_wrench`` (the scheduler's bound, by default the
controller's max contact wrench): on axes the labels leave free ("-" in Table I) the network's
wrench output is unconstrained, and one value beyond the bound would make the scheduler drop the
whole local output; the scheduler only applies the wrench on the axes the router force-controls.
:attr:`LocalForcePolicy.wrench_clips` counts the calls that clipped.

For inference the BatchNorm layers of the wrist encoder are folded into their convolutions
(a copy; the outputs agree with the training graph to float rounding).
"""

from __future__ import annotations

import collections
import copy
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from fp_adapter.learning.local_dataset import (
    PoseStream,
    prepare_image,
    proprio_features,
)
from fp_adapter.learning.local_network import LocalPolicyNet, PhiConditioning, WristEncoder
from fp_adapter.runtime.action_chunk import matrices_to_quats
from fp_adapter.runtime.controller_types import DEFAULT_MAX_CONTACT_WRENCH
from fp_adapter.runtime.policies import LocalAction, Observation
from fp_adapter.spatial import matrix_to_quat, rot6d_to_matrices

__all__ = ["LocalForcePolicy", "fold_batchnorm", "wrist_frame"]


def _fold(conv: nn.Conv2d, bn: nn.Module) -> nn.Conv2d:
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    return fuse_conv_bn_eval(conv, bn)


def fold_batchnorm(enc: WristEncoder) -> WristEncoder:
    """An eval-mode copy of ``enc`` with every BatchNorm folded into the convolution before it."""
    enc = copy.deepcopy(enc).eval()
    enc.stem[0] = _fold(enc.stem[0], enc.stem[1])
    enc.stem[1] = nn.Identity()
    for blk in enc.blocks:
        blk.conv1, blk.bn1 = _fold(blk.conv1, blk.bn1), nn.Identity()
        blk.conv2, blk.bn2 = _fold(blk.conv2, blk.bn2), nn.Identity()
        if blk.short is not None:
            blk.short = nn.Sequential(_fold(blk.short[0], blk.short[1]), nn.Identity())
    return enc


def wrist_frame(extra: Any, camera: str) -> tuple[float, np.ndarray]:
    """``(t, rgb)`` of the latest ``camera`` frame in an observation dict's ``images``."""
    images = extra.get("images") if isinstance(extra, Mapping) else None
    frame = images.get(camera) if isinstance(images, Mapping) else None
    if not isinstance(frame, Mapping) or "rgb" not in frame or "t" not in frame:
        raise ValueError(f"the observation has no {camera!r} image (obs.extra['images']"
                         f"[{camera!r}] with 'rgb' and 't'): the local policy needs the wrist camera")
    return float(frame["t"]), frame["rgb"]


class LocalForcePolicy:
    """The scheduler's ``LocalPolicy`` (module docstring) around a :class:`LocalPolicyNet`.

    ``threads``: when given, ``torch.set_num_threads(threads)`` (process-wide). ``camera``: the
    image the network was trained on. ``max_wrench``: (6,) N / N*m bound of the reference wrench.
    :attr:`vision_updates` counts CNN evaluations, :attr:`calls` the calls and
    :attr:`wrench_clips` the clipped outputs since :meth:`reset`.
    """

    def __init__(self, net: LocalPolicyNet, camera: str = "wrist", threads: int | None = None,
                 max_wrench: tuple[float, ...] = DEFAULT_MAX_CONTACT_WRENCH) -> None:
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.net = net.eval()
        self.cfg = net.cfg
        self.camera = camera
        self._vision = fold_batchnorm(net.vision)
        self._span = (self.cfg.history + 2) * self.cfg.dt  # s of history kept
        self._neutral_phi = net.phi_mean.detach().cpu().numpy().astype(np.float32)
        self.max_wrench = np.asarray(max_wrench, dtype=float)
        if self.max_wrench.shape != (6,) or not np.all(self.max_wrench > 0):
            raise ValueError(f"max_wrench must be 6 positive values, got {max_wrench!r}")
        self.reset()

    @classmethod
    def from_checkpoint(cls, directory: str | os.PathLike,
                        threads: int | None = None) -> LocalForcePolicy:
        """Load a checkpoint directory
        (:func:`fp_adapter.learning.local_checkpoint.load_checkpoint`)."""
        from fp_adapter.learning.local_checkpoint import load_checkpoint

        net, cfg = load_checkpoint(directory)
        return cls(net, camera=str(cfg["features"].get("camera", "wrist")), threads=threads)

    def reset(self) -> None:
        """Forget the history and the cached vision embedding (call at an episode's start)."""
        self._hist: collections.deque = collections.deque()
        self._key: tuple[float, bytes] | None = None
        self._z_vis: torch.Tensor | None = None
        self._cond: tuple[bytes, PhiConditioning, list] | None = None
        self.vision_updates = 0
        self.calls = 0
        self.wrench_clips = 0

    # -- pieces ---------------------------------------------------------------------------------
    def _push(self, obs: Observation) -> PoseStream:
        t = float(obs.t)
        row = (t, np.asarray(obs.tcp_pose, float), np.asarray(obs.wrench, float))
        if self._hist and t <= self._hist[-1][0]:
            if t < self._hist[-1][0]:
                raise ValueError(f"observation at t = {t:.4f} s is older than the previous one "
                                 f"({self._hist[-1][0]:.4f} s); call reset() between episodes")
            self._hist[-1] = row
        else:
            self._hist.append(row)
        while len(self._hist) > 2 and self._hist[1][0] < t - self._span:
            self._hist.popleft()
        ts = np.array([h[0] for h in self._hist])
        return PoseStream.from_pose7(ts, np.stack([h[1] for h in self._hist]),
                                     np.stack([h[2] for h in self._hist]))

    def _phi(self, obs: Observation) -> np.ndarray:
        if obs.phi is None:
            return self._neutral_phi
        phi = np.asarray(obs.phi, dtype=np.float32).reshape(-1)
        if phi.shape[0] != self.cfg.phi_dim:
            raise ValueError(f"phi has {phi.shape[0]} values; this local policy was trained on "
                             f"{self.cfg.phi_dim} (a different global policy or phi source)")
        return phi

    def _condition(self, phi: np.ndarray, phi_key: bytes) -> tuple[PhiConditioning, list]:
        """What the network computes from phi alone (whose bytes are ``phi_key``): its
        :class:`~fp_adapter.learning.local_network.PhiConditioning` and the wrist encoder's FiLM terms,
        recomputed only when phi changes (with each global chunk)."""
        if self._cond is None or self._cond[0] != phi_key:
            cond = self.net.condition(torch.from_numpy(phi)[None])
            self._cond = (phi_key, cond, self._vision.film_terms(cond.phi_n))
        return self._cond[1], self._cond[2]

    def _vision_embedding(self, obs: Observation, phi_key: bytes, cond: PhiConditioning,
                          film: list) -> torch.Tensor:
        t_img, rgb = wrist_frame(obs.extra, self.camera)
        key = (t_img, phi_key)
        if self._z_vis is None or key != self._key:
            img = torch.from_numpy(prepare_image(rgb, self.cfg.image_size))[None]
            self._z_vis = self._vision(self.net.image_input(img), cond.phi_n, film)
            self._key = key
            self.vision_updates += 1
        return self._z_vis

    # -- the protocol ---------------------------------------------------------------------------
    @torch.inference_mode()
    def __call__(self, obs: Observation) -> LocalAction:
        self.calls += 1
        stream = self._push(obs)
        phi = self._phi(obs)
        phi_key = phi.tobytes()
        cond, film = self._condition(phi, phi_key)
        z_vis = self._vision_embedding(obs, phi_key, cond, film)
        cfg = self.cfg
        pro = proprio_features(stream, np.array([float(obs.t)]), cfg.history, cfg.dt)
        out = self.net.predict_from(z_vis, torch.from_numpy(pro), torch.from_numpy(phi)[None],
                                    cond)
        acts = out["actions"][0].numpy().astype(float)
        deltas = np.concatenate([acts[:, :3], matrices_to_quats(rot6d_to_matrices(acts[:, 3:]))],
                                axis=1)
        t_due = float(obs.t) + cfg.dt * np.arange(1, cfg.horizon + 1)
        wrench = out["wrench"][0].numpy().astype(float)
        clipped = np.clip(wrench, -self.max_wrench, self.max_wrench)
        if not np.array_equal(clipped, wrench):
            self.wrench_clips += 1
        return LocalAction.from_deltas(
            float(obs.t), np.asarray(obs.tcp_pose, float), t_due, deltas,
            frame=matrix_to_quat(out["frame_R"][0].numpy().astype(float)),
            mask_prob=out["mask_prob"][0].numpy().astype(float), wrench=clipped)
