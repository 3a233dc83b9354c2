"""The local force policy network (paper section IV-B, supplementary "Force Policy"), plain torch.

Inputs (one sample; a batch adds a leading ``B``), all in physical units: the network normalises
them with statistics it stores as buffers (saved with the weights, computed on the training split
by :func:`fp_adapter.learning.local_dataset.compute_stats`):

* ``image``: (3, H, W) uint8 wrist RGB, ``H = W = image_size``.
* ``proprio``: (T_o, P) history of TCP motion and wrench, oldest first, the last row at the
  observation time ``t``; the layout of :data:`fp_adapter.learning.local_dataset.PROPRIO_FEATURES`
  (positions m and rot6d relative to the TCP at ``t``, wrench N / N*m in TCP(t) axes).
* ``phi``: (phi_dim,) the global feature (:mod:`fp_adapter.learning.local_dataset` documents where it
  comes from).

Architecture:

* **Wrist encoder**: a ResNet-18-style backbone (a 3x3 stem of stride 2 and a 3x3 max-pool of
  stride 2, then 4 stages of 2 basic blocks, strides 1, 2, 2, 2: a 64 px image ends as 2x2, as
  224 px does as 7x7 in ResNet-18) with reduced widths; the output of every block is
  FiLM-modulated by ``phi``, ``x -> (1 + gamma(phi)) * x + beta(phi)`` (the paper's
  ``gamma x + beta`` written around identity; gamma and beta start at 0), then average-pooled and
  projected to ``z_vis`` (``embed_dim`` = 128).
* **Proprioception encoder**: input projection + FiLM + ReLU, a GRU over the T_o steps, output
  projection of the final hidden state + FiLM -> ``z_prop`` (128).
* **Tri-modal gated fusion**: ``z_glob = W_p phi``; per-feature gates
  ``softmax_m(W_g [z_vis; z_prop; z_glob] + b_g)`` over the three modalities;
  ``z = sum_m alpha_m * z_m``.
* **Structure head**: MLP [128, 64, 21] -> interaction frame relative to the TCP at ``t``
  (rot6d 6 + position 3, m), reference wrench (6, IF axes, N / N*m), mask logits (6, IF axes).
* **Action head (MIP)**: see :class:`MIPHead`; a chunk of T_a relative TCP poses at 50 Hz
  (9 per step: position m in TCP(t) axes + rot6d of the rotation relative to TCP(t)).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the torch idiom)
from torch import nn

__all__ = [
    "LocalPolicyConfig",
    "LocalPolicyNet",
    "LossWeights",
    "FiLM",
    "PhiConditioning",
    "WristEncoder",
    "ProprioEncoder",
    "GatedFusion",
    "StructureHead",
    "MIPHead",
    "rot6d_to_matrix",
    "local_policy_losses",
    "STRUCT_DIM",
    "STAT_NAMES",
]

STRUCT_DIM = 21  # rot6d 6 + position 3 + wrench 6 + mask logits 6
INPUT_CLIP = 6.0  # standard deviations
STAT_NAMES = ("proprio", "phi", "action", "wrench")  # normalisation buffers "<name>_mean/_std"
FRAME_POS_SCALE = 0.01  # m: the frame position output is in cm


@dataclass(frozen=True)
class LocalPolicyConfig:
    """Everything that fixes the network's shape (saved as ``config.json`` ``model``).

    ``history`` = T_o (steps of ``dt`` s), ``horizon`` = T_a (steps of ``dt`` s), ``dt`` the
    50 Hz step (s), ``phi_dim`` the global feature's size, ``proprio_dim`` the per-step history
    features, ``action_dim`` 9 (position + rot6d), ``widths`` the 4 ResNet stage widths,
    ``mip_t_star`` and ``mip_noise`` the MIP head's second-step time and training-noise
    scale (in normalised action units).
    """

    image_size: int = 64
    widths: tuple[int, int, int, int] = (16, 32, 64, 128)
    blocks_per_stage: int = 2
    embed_dim: int = 128
    phi_dim: int = 90
    proprio_dim: int = 18
    history: int = 32
    horizon: int = 16
    action_dim: int = 9
    dt: float = 0.02
    gru_hidden: int = 128
    head_hidden: tuple[int, int] = (128, 64)
    mip_hidden: int = 256
    mip_t_star: float = 0.9
    mip_noise: float = 1.0

    def __post_init__(self) -> None:
        ints = {"image_size": 16, "blocks_per_stage": 1, "embed_dim": 8, "phi_dim": 1,
                "proprio_dim": 1, "history": 1, "horizon": 1, "action_dim": 9, "gru_hidden": 8,
                "mip_hidden": 8}
        for name, lo in ints.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"model.{name} must be an int >= {lo}, got {v!r}")
        if self.action_dim != 9:
            raise ValueError(f"model.action_dim must be 9 (position + rot6d), got {self.action_dim}")
        for name, n in (("widths", 4), ("head_hidden", 2)):
            v = getattr(self, name)
            if (not isinstance(v, tuple) or len(v) != n
                    or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v)):
                raise ValueError(f"model.{name} must be {n} positive ints, got {v!r}")
        if not (isinstance(self.dt, float) and 0.0 < self.dt < 1.0):
            raise ValueError(f"model.dt must be a float in (0, 1) s, got {self.dt!r}")
        if not (isinstance(self.mip_t_star, float) and 0.0 < self.mip_t_star < 1.0):
            raise ValueError(f"model.mip_t_star must be a float in (0, 1), got {self.mip_t_star!r}")
        if not (isinstance(self.mip_noise, float) and self.mip_noise >= 0.0):
            raise ValueError(f"model.mip_noise must be a float >= 0, got {self.mip_noise!r}")

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> LocalPolicyConfig:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ``ValueError`` naming them."""
        if not isinstance(d, dict):
            raise ValueError(f"model config must be an object, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        missing = sorted(names - set(d))
        if unknown or missing:
            raise ValueError(f"model config: unknown keys {unknown}, missing keys {missing}")
        kw = {}
        for k, v in d.items():
            if isinstance(v, list):
                v = tuple(v)
            if k in ("dt", "mip_t_star", "mip_noise") and isinstance(v, int) and not isinstance(
                    v, bool):
                v = float(v)
            kw[k] = v
        return cls(**kw)


@dataclass(frozen=True)
class LossWeights:
    """``lambda_act * L_MIP + lambda_frame * L_frame + lambda_wrench * L_wrench +
    lambda_mask * L_mask`` (supplementary "Training"; 1, 1, 1, 0.1)."""

    act: float = 1.0
    frame: float = 1.0
    wrench: float = 1.0
    mask: float = 0.1


# -- building blocks ----------------------------------------------------------------------------
class FiLM(nn.Module):
    """Feature-wise affine modulation ``(1 + gamma(phi)) x + beta(phi)`` of ``channels`` features.

    ``x`` is (B, C) or (B, C, H, W); ``phi`` (B, phi_dim). The projection starts at zero, so an
    untrained FiLM is the identity.
    """

    def __init__(self, phi_dim: int, channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(phi_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.channels = channels

    def params(self, phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gamma, beta)``, each (B, C)."""
        g, b = self.proj(phi).chunk(2, dim=-1)
        return g, b

    @staticmethod
    def apply(x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        """Modulate ``x`` with precomputed ``gamma``, ``beta`` (B, C)."""
        if x.dim() == 4:
            gamma = gamma[:, :, None, None]
            beta = beta[:, :, None, None]
        return x * (1.0 + gamma) + beta

    def forward(self, x: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        g, b = self.params(phi)
        return self.apply(x, g, b)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity or 1x1-conv shortcut, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.short = None
        if stride != 1 or c_in != c_out:
            self.short = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                       nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        s = x if self.short is None else self.short(x)
        return F.relu(y + s)


class WristEncoder(nn.Module):
    """ResNet-18-style wrist image encoder with FiLM on every block output -> (B, embed_dim)."""

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        w = cfg.widths
        self.stem = nn.Sequential(nn.Conv2d(3, w[0], 3, 2, 1, bias=False), nn.BatchNorm2d(w[0]),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        blocks = []
        c = w[0]
        for i, c_out in enumerate(w):
            for j in range(cfg.blocks_per_stage):
                blocks.append(BasicBlock(c, c_out, 2 if (i > 0 and j == 0) else 1))
                c = c_out
        self.blocks = nn.ModuleList(blocks)
        self.channels = [b.conv2.out_channels for b in blocks]
        # One projection for all FiLM layers: a single matmul per image at inference.
        self.film = FiLM(cfg.phi_dim, sum(self.channels))
        self.proj = nn.Linear(w[-1], cfg.embed_dim)

    def forward(self, image: torch.Tensor, phi: torch.Tensor,
                film: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """``image`` (B, 3, H, W) float in [-0.5, 0.5]; ``phi`` normalised (B, phi_dim).
        ``film``: :meth:`film_terms` of that phi, computed before (the same values)."""
        x = self.stem(image)
        if film is not None:
            for blk, (scale, shift) in zip(self.blocks, film, strict=True):
                x = blk(x) * scale + shift
            return self.proj(x.mean(dim=(2, 3)))
        gamma, beta = self.film.params(phi)
        k = 0
        for blk, c in zip(self.blocks, self.channels, strict=True):
            x = FiLM.apply(blk(x), gamma[:, k:k + c], beta[:, k:k + c])
            k += c
        return self.proj(x.mean(dim=(2, 3)))

    def film_terms(self, phi: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per block, the ``(1 + gamma, beta)`` of normalised ``phi`` shaped (B, C, 1, 1): what
        :meth:`FiLM.apply` multiplies and adds (an image stream recomputes it only per phi)."""
        gamma, beta = self.film.params(phi)
        out, k = [], 0
        for c in self.channels:
            out.append((1.0 + gamma[:, k:k + c][:, :, None, None], beta[:, k:k + c][:, :, None, None]))
            k += c
        return out


class ProprioEncoder(nn.Module):
    """GRU over the (normalised) history with FiLM on its input and output projections."""

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        h = cfg.gru_hidden
        self.inp = nn.Linear(cfg.proprio_dim, h)
        self.film_in = FiLM(cfg.phi_dim, h)
        self.gru = nn.GRU(h, h, batch_first=True)
        self.out = nn.Linear(h, cfg.embed_dim)
        self.film_out = FiLM(cfg.phi_dim, cfg.embed_dim)

    def forward(self, seq: torch.Tensor, phi: torch.Tensor,
                film: PhiConditioning | None = None) -> torch.Tensor:
        """``seq`` (B, T_o, P), ``phi`` (B, phi_dim), both normalised -> (B, embed_dim).
        ``film``: the FiLM parameters of ``phi`` computed before (:meth:`LocalPolicyNet.condition`;
        the same values)."""
        if film is None:
            g, b = self.film_in.params(phi)
            x = F.relu(self.inp(seq) * (1.0 + g[:, None, :]) + b[:, None, :])
            _, h_last = self.gru(x)
            return self.film_out(self.out(h_last[-1]), phi)
        x = F.relu(self.inp(seq) * film.in_scale + film.in_shift)
        _, h_last = self.gru(x)
        return self.out(h_last[-1]) * film.out_scale + film.out_shift


class GatedFusion(nn.Module):
    """Softmax gates over [vision, proprioception, projected phi], per feature."""

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.proj_phi = nn.Linear(cfg.phi_dim, d)
        self.gate = nn.Linear(3 * d, 3 * d)
        self.d = d

    def forward(self, z_vis: torch.Tensor, z_prop: torch.Tensor, phi: torch.Tensor,
                z_glob: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """-> ``(z_fused (B, d), gates (B, 3, d))``; the gates sum to 1 over the modalities.
        ``z_glob``: ``proj_phi(phi)`` computed before (the same values)."""
        if z_glob is None:
            z_glob = self.proj_phi(phi)
        z = torch.stack([z_vis, z_prop, z_glob], dim=1)
        a = torch.softmax(self.gate(z.flatten(1)).view(-1, 3, self.d), dim=1)
        return (a * z).sum(dim=1), a


class StructureHead(nn.Module):
    """MLP [128, 64, 21]: frame rot6d (6), frame position (3), wrench (6), mask logits (6)."""

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        h1, h2 = cfg.head_hidden
        self.net = nn.Sequential(nn.Linear(cfg.embed_dim, h1), nn.ReLU(), nn.Linear(h1, h2),
                                 nn.ReLU(), nn.Linear(h2, STRUCT_DIM))
        # Start the rot6d output at the identity frame (a well-defined Gram-Schmidt input).
        with torch.no_grad():
            self.net[-1].bias[:6] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])

    def forward(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        y = self.net(z)
        return {"frame_rot6d": y[:, 0:6], "frame_pos": y[:, 6:9], "wrench_n": y[:, 9:15],
                "mask_logits": y[:, 15:21]}


class MIPHead(nn.Module):
    """Minimal Iterative Policy action head: Pan et al., "Much Ado About Noising: Dispelling the
    Myths of Generative Robotic Control" (2025, arXiv:2512.01809), the section that introduces
    MIP, in the form of the authors' reference code (``mip/losses.py: mip_loss`` and
    ``mip/samplers.py: mip_sampler``).

    One network ``f(c, a_in, t)`` (an MLP on ``[c; a_in; t]``) used for both steps; ``c`` is the
    fused feature, ``a`` the normalised, flattened action chunk (T_a * 9), ``t* = mip_t_star``
    (0.9), ``sigma = mip_noise`` (1):

    * training: ``a0 = f(c, 0, 0)`` (the supervised intermediate step) and
      ``a1 = f(c, a + (1 - t*) sigma z, t*)`` with ``z ~ N(0, I)`` (training-time noise around the
      target); ``L_MIP = mse(a0, a) + mse(a1, a)``;
    * inference (exactly two passes, deterministic): ``a0 = f(c, 0, 0)``, ``a = f(c, a0, t*)``.

    Difference from the reference code: it weights the two squared errors by ``1 / t*^2`` and
    ``1 / (1 - t*)^2`` (and sums them over the action dimensions); we take the plain mean squared
    error that the Force Policy supplement names, so that ``lambda_act = 1`` keeps its balance
    with the structure losses. (The paper's original sampler feeds ``t* a0`` to the second step;
    the reference code's current sampler, used here, feeds ``a0``, matching its training input.)
    """

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        n = cfg.horizon * cfg.action_dim
        h = cfg.mip_hidden
        self.net = nn.Sequential(nn.Linear(cfg.embed_dim + n + 1, h), nn.SiLU(), nn.Linear(h, h),
                                 nn.SiLU(), nn.Linear(h, n))
        self.n = n
        self.t_star = cfg.mip_t_star
        self.noise = cfg.mip_noise

    def step(self, c: torch.Tensor, a_in: torch.Tensor, t: float) -> torch.Tensor:
        """One pass ``f(c, a_in, t)``: (B, embed), (B, n), scalar -> (B, n)."""
        tt = torch.full((c.shape[0], 1), float(t), dtype=c.dtype, device=c.device)
        return self.net(torch.cat([c, a_in, tt], dim=1))

    def infer(self, c: torch.Tensor) -> torch.Tensor:
        """The two inference passes -> normalised chunk (B, n)."""
        a0 = self.step(c, torch.zeros(c.shape[0], self.n, dtype=c.dtype, device=c.device), 0.0)
        return self.step(c, a0, self.t_star)

    def loss(self, c: torch.Tensor, target: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """``L_MIP`` for normalised flattened targets (B, n); noise drawn from ``generator``
        (on the CPU, so a seed gives the same noise on every device)."""
        a0 = self.step(c, torch.zeros_like(target), 0.0)
        z = torch.randn(target.shape, generator=generator, dtype=target.dtype, device="cpu")
        a_t = target + (1.0 - self.t_star) * self.noise * z.to(target.device)
        a1 = self.step(c, a_t, self.t_star)
        return F.mse_loss(a0, target) + F.mse_loss(a1, target)


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """(B, 6) ``[x; y]`` column pair -> (B, 3, 3) rotation (Gram-Schmidt; columns x, y, z)."""
    a1, a2 = r6[:, 0:3], r6[:, 3:6]
    b1 = F.normalize(a1, dim=1, eps=1e-8)
    b2 = F.normalize(a2 - (b1 * a2).sum(dim=1, keepdim=True) * b1, dim=1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=1)
    return torch.stack([b1, b2, b3], dim=2)


# -- the network --------------------------------------------------------------------------------
class PhiConditioning(NamedTuple):
    """What the per-step network computes from ``phi`` alone (:meth:`LocalPolicyNet.condition`):
    ``phi_n`` normalised (B, phi_dim); the FiLM terms ``1 + gamma`` and ``beta`` of the
    proprioception encoder's input projection (``in_scale``, ``in_shift``: (B, 1, H)) and output
    projection (``out_scale``, ``out_shift``: (B, embed)); the fusion's projected ``z_glob``.
    phi changes with each global chunk: a 50 Hz caller computes this once per phi."""

    phi_n: torch.Tensor
    in_scale: torch.Tensor
    in_shift: torch.Tensor
    out_scale: torch.Tensor
    out_shift: torch.Tensor
    z_glob: torch.Tensor


class LocalPolicyNet(nn.Module):
    """The whole local policy; see the module docstring. Normalisation statistics are buffers
    ``<name>_mean`` / ``<name>_std`` for ``name`` in :data:`STAT_NAMES` (identity until
    :meth:`set_stats`)."""

    def __init__(self, cfg: LocalPolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        shapes = {"proprio": (cfg.proprio_dim,), "phi": (cfg.phi_dim,),
                  "action": (cfg.horizon, cfg.action_dim), "wrench": (6,)}
        for name, shape in shapes.items():
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_std", torch.ones(shape))
        self.vision = WristEncoder(cfg)
        self.proprio = ProprioEncoder(cfg)
        self.fusion = GatedFusion(cfg)
        self.structure = StructureHead(cfg)
        self.action = MIPHead(cfg)

    # -- normalisation --------------------------------------------------------------------------
    def set_stats(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Install ``{name: (mean, std)}`` for every name of :data:`STAT_NAMES` (std > 0)."""
        for name in STAT_NAMES:
            mean, std = stats[name]
            buf_m, buf_s = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
            mean = torch.as_tensor(mean, dtype=buf_m.dtype)
            std = torch.as_tensor(std, dtype=buf_s.dtype)
            if mean.shape != buf_m.shape or std.shape != buf_s.shape:
                raise ValueError(f"stats {name}: shapes {tuple(mean.shape)}, {tuple(std.shape)}, "
                                 f"expected {tuple(buf_m.shape)}")
            if not bool(torch.isfinite(mean).all()) or not bool((std > 0).all()):
                raise ValueError(f"stats {name}: mean must be finite and std > 0")
            buf_m.copy_(mean)
            buf_s.copy_(std)

    def norm(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def norm_input(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """:meth:`norm` clipped to +-:data:`INPUT_CLIP` standard deviations: an input far outside
        the demonstrations saturates instead of driving the network anywhere."""
        return self.norm(name, x).clamp(-INPUT_CLIP, INPUT_CLIP)

    def denorm(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{name}_std") + getattr(self, f"{name}_mean")

    @staticmethod
    def image_input(image: torch.Tensor) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> float in [-0.5, 0.5]."""
        return image.float() / 255.0 - 0.5

    # -- forward passes -------------------------------------------------------------------------
    def encode_vision(self, image: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        """``z_vis`` (B, embed) from uint8 images (B, 3, H, W) and raw ``phi`` (B, phi_dim); the
        part a real-time caller recomputes only when a new frame (or a new phi) arrives."""
        return self.vision(self.image_input(image), self.norm_input("phi", phi))

    def condition(self, phi: torch.Tensor) -> PhiConditioning:
        """The :class:`PhiConditioning` of raw ``phi`` (B, phi_dim)."""
        phi_n = self.norm_input("phi", phi)
        g_in, b_in = self.proprio.film_in.params(phi_n)
        g_out, b_out = self.proprio.film_out.params(phi_n)
        return PhiConditioning(phi_n, 1.0 + g_in[:, None, :], b_in[:, None, :], 1.0 + g_out, b_out,
                               self.fusion.proj_phi(phi_n))

    def fuse(self, z_vis: torch.Tensor, proprio: torch.Tensor, phi: torch.Tensor,
             cond: PhiConditioning | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(z_fused, gates)`` from ``z_vis`` and raw history (B, T_o, P) and phi; ``cond``:
        :meth:`condition` of that phi, computed before (the same values)."""
        if cond is None:
            phi_n = self.norm_input("phi", phi)
            z_prop = self.proprio(self.norm_input("proprio", proprio), phi_n)
            return self.fusion(z_vis, z_prop, phi_n)
        z_prop = self.proprio(self.norm_input("proprio", proprio), cond.phi_n, cond)
        return self.fusion(z_vis, z_prop, cond.phi_n, cond.z_glob)

    def forward(self, image: torch.Tensor, proprio: torch.Tensor,
                phi: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training-side outputs (normalised wrench and ``z_fused`` for the MIP loss)."""
        z, gates = self.fuse(self.encode_vision(image, phi), proprio, phi)
        out = self.structure(z)
        out["z_fused"] = z
        out["gates"] = gates
        return out

    def predict_from(self, z_vis: torch.Tensor, proprio: torch.Tensor, phi: torch.Tensor,
                     cond: PhiConditioning | None = None) -> dict[str, torch.Tensor]:
        """Physical predictions from a (cached) ``z_vis`` (and ``cond``, :meth:`condition`):
        ``frame_R`` (B, 3, 3) relative to the TCP, ``frame_pos`` (B, 3) m in TCP axes,
        ``wrench`` (B, 6) IF axes, ``mask_prob`` (B, 6), ``actions`` (B, T_a, 9) relative poses,
        ``gates`` (B, 3, embed)."""
        z, gates = self.fuse(z_vis, proprio, phi, cond)
        s = self.structure(z)
        cfg = self.cfg
        acts = self.action.infer(z).view(-1, cfg.horizon, cfg.action_dim)
        return {"frame_R": rot6d_to_matrix(s["frame_rot6d"]),
                "frame_pos": s["frame_pos"] * FRAME_POS_SCALE,
                "wrench": self.denorm("wrench", s["wrench_n"]),
                "mask_prob": torch.sigmoid(s["mask_logits"]),
                "actions": self.denorm("action", acts), "gates": gates}

    def predict(self, image: torch.Tensor, proprio: torch.Tensor,
                phi: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`predict_from` with the vision embedding computed here."""
        return self.predict_from(self.encode_vision(image, phi), proprio, phi)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def local_policy_losses(net: LocalPolicyNet, batch: dict[str, torch.Tensor],
                        weights: LossWeights = LossWeights(),
                        generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The four losses and their weighted sum ``total`` for one batch.

    ``batch`` (physical units): ``image`` (B,3,H,W) uint8, ``proprio`` (B,T_o,P), ``phi``
    (B,phi_dim), ``actions`` (B,T_a,9), ``frame_R`` (B,3,3) relative to the TCP, ``frame_valid``
    (B,) 1 where the frame is defined (not free space), optional ``frame_pos`` (B,3) m (zeros
    when absent), ``mask`` (B,6) 0/1, ``wrench`` (B,6) IF
    axes with NaN where mask == 0.

    * ``L_MIP``: :meth:`MIPHead.loss` on normalised actions.
    * ``L_frame``: squared Frobenius error of the Gram-Schmidt rotation plus the squared frame
      position error (cm; its target is 0: the IF origin is at the TCP, paper section IV-A), on
      rows with a defined frame.
    * ``L_wrench``: MSE of the normalised reference wrench on force-controlled axes only.
    * ``L_mask``: binary cross-entropy of the mask logits.
    """
    out = net(batch["image"], batch["proprio"], batch["phi"])
    target = net.norm("action", batch["actions"]).flatten(1)
    l_act = net.action.loss(out["z_fused"], target, generator)
    valid = batch["frame_valid"].to(out["frame_rot6d"].dtype)
    R = rot6d_to_matrix(out["frame_rot6d"])
    pos_t = batch.get("frame_pos")
    pos_t = torch.zeros_like(out["frame_pos"]) if pos_t is None else pos_t / FRAME_POS_SCALE
    per = ((R - batch["frame_R"]) ** 2).sum(dim=(1, 2)) + ((out["frame_pos"] - pos_t) ** 2).sum(1)
    l_frame = (per * valid).sum() / valid.sum().clamp(min=1.0)
    w = batch["wrench"]
    on = (batch["mask"] > 0.5) & torch.isfinite(w)
    w_n = net.norm("wrench", torch.where(on, w, torch.zeros_like(w)))
    err = torch.where(on, (out["wrench_n"] - w_n) ** 2, torch.zeros_like(w_n))
    l_wrench = err.sum() / on.sum().clamp(min=1).to(err.dtype)
    l_mask = F.binary_cross_entropy_with_logits(out["mask_logits"], batch["mask"].float())
    total = (weights.act * l_act + weights.frame * l_frame + weights.wrench * l_wrench
             + weights.mask * l_mask)
    return {"total": total, "act": l_act, "frame": l_frame, "wrench": l_wrench, "mask": l_mask}
