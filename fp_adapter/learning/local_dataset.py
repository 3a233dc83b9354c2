"""Training windows of the local force policy, cut from labelled demonstrations.

Every quantity here has one definition shared by training and deployment
(:mod:`fp_adapter.learning.local_inference` calls the same functions on its observation buffer):

* **Samples** sit at the label times ``t`` (50 Hz, ``/labels/<method>``); a sample needs a wrist
  frame at or before ``t`` (the latest one is used), and none comes from before a recovery
  demonstration's ``imitation_from_s`` (its operator's deliberate error).
* **Streams are sampled causally**: :func:`hold_index` takes the latest sample at or before each
  query time (clamped to the first sample before the stream starts). No stream is assumed to have
  a fixed rate.
* **Proprioception** (T_o steps of ``dt`` = 20 ms ending at ``t``, oldest first), per step ``k``
  with TCP pose ``(p_k, R_k)`` and wrench ``(f_k, m_k)`` (robot on environment, about the TCP,
  world axes) and the TCP pose ``(p_t, R_t)`` at ``t``; the columns of
  :data:`PROPRIO_FEATURES`:
  ``R_t^T (p_k - p_t)`` (m), ``rot6d(R_t^T R_k)``, ``R_t^T f_k`` (N), ``R_t^T m_k`` (N*m) and the
  world's up axis in TCP(k) axes ``R_k^T e_z`` (the gravity cue a wrist-held frame needs).
* **Action chunk** (T_a steps): target poses at ``t + j dt``, ``j = 1..T_a``, relative to the
  measured TCP at ``t``: ``R_t^T (p_j - p_t)`` (m) and ``rot6d(R_t^T R_j)``, 9 per step.
  ``rot6d(R)`` is ``[R[:, 0], R[:, 1]]`` (the first two columns, as in the labels). The targets
  (:data:`TARGETS`, :func:`target_stream`) are the **commanded** pose targets of the episode's
  command stream by default (what the operator's leader device commanded: it leads the TCP
  while the environment pushes back, so a chunk learned from it builds the contact force the
  demonstration built), or the **measured** TCP poses (the option that shows the difference), or
  **hybrid**: the commanded pose, except along the command's force-controlled translational axes,
  where the commanded position is arbitrary (the force loop, not the target, moves the tool
  there) and the measured one is taken (orientation: commanded); meant for a position-only
  global policy, which otherwise learns targets that stop short of a surface the operator
  pressed under force control (docs/evaluation.md, "Commanded targets").
  **At the episode's end** (:data:`EPISODE_ENDS`) a chunk that reaches past the last sample is
  held at the last target by default (``"hold"``: the tool stops there), or continues at the
  target's velocity over its last :data:`EXTEND_FIT_S` (``"extend"``, orientation held,
  :func:`extend_stream`). An episode ends the tick its task succeeds, often in mid-motion (a
  scrape stroke ends as the last cell comes off): held targets then teach the policy to stop
  where it cannot see the end, short of it (docs/evaluation.md, "Scrape: the stroke stops short").
* **Targets** from the labels: the interaction frame relative to the TCP at ``t`` (labels with
  ``frame = "world"`` are re-expressed), the mask (IF axes), the reference wrench (IF axes, NaN
  where the mask is 0) and whether the frame is defined (mode not ``free``).
* **phi, the global feature**, comes from a :class:`PhiSource` evaluated at the global camera's
  frame times ``t_j`` (the moments a ~10-15 Hz global policy observes): :class:`PolicyPhi` runs a
  frozen global policy (its :class:`~fp_adapter.plugins.global_policy.GlobalPolicyAdapter`) on the
  episode's observation at ``t_j`` and keeps the phi of its chunk (the policy's own, or the one
  the adapter derives when it gives none), exactly what the scheduler hands the local policy at
  deployment; :class:`DerivedPhi`, the default when no global policy is given, applies the
  adapter's fallback :func:`fp_adapter.plugins.global_policy.derive_phi` to the chunk an ideal global
  policy would return at ``t_j`` (the demonstration's own TCP path over the next 1 s at 10 Hz,
  first waypoint at ``t_j``) with the same observation. A sample at ``t`` uses the phi of the
  latest ``t_j <= t - age``, ``age`` uniform in ``[0, phi_max_age]`` (a global chunk's staleness
  at deployment; fixed draws for validation).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from fp_adapter.data.command_stream import CommandStream, require_commands
from fp_adapter.data.labels import Labels, load_labels
from fp_adapter.data.reader import Episode, load_episode
from fp_adapter.data.schema import DemoFormatError
from fp_adapter.runtime.action_chunk import ActionChunk
from fp_adapter.spatial import matrices_to_rot6d, rot6d_to_matrices, unit_quats_to_matrices

__all__ = [
    "DT",
    "imitated",
    "PROPRIO_FEATURES",
    "PoseStream",
    "EpisodeSamples",
    "LocalDataset",
    "hold_index",
    "relative_pose9",
    "proprio_features",
    "action_targets",
    "TARGETS",
    "target_stream",
    "EPISODE_ENDS",
    "extend_stream",
    "PhiSource",
    "DerivedPhi",
    "PolicyPhi",
    "episode_observation",
    "episode_frames",
    "prepare_image",
    "load_episode_samples",
    "load_dataset",
    "split_episodes",
    "compute_stats",
]

DT = 0.02  # s: the local policy's step (50 Hz)
TARGETS = ("commanded", "measured", "hybrid")  # where the action chunk's poses come from
EPISODE_ENDS = ("hold", "extend")  # what a chunk past the episode's last sample holds
EXTEND_FIT_S = 0.1  # s: the span over which "extend" takes the target's final velocity
_EXTEND_STEP_S = 0.01  # s: spacing of the extension's samples
PROPRIO_FEATURES = (
    "dp_x", "dp_y", "dp_z",  # m, TCP(t) axes
    "r6_0", "r6_1", "r6_2", "r6_3", "r6_4", "r6_5",  # rot6d of R_t^T R_k
    "f_x", "f_y", "f_z", "m_x", "m_y", "m_z",  # N, N*m, TCP(t) axes
    "up_x", "up_y", "up_z",  # world +z in TCP(k) axes
)
FORCE_COLUMNS = slice(9, 15)  # f_x .. m_z in PROPRIO_FEATURES
_TIME_TOL = 1e-9  # s: a sample stamped at the query time counts as "at or before" it


def imitated(ep: Episode, t: np.ndarray) -> np.ndarray:
    """Which episode times ``t`` (s) are imitation targets: all but those before a recovery
    demonstration's ``imitation_from_s`` (its operator's deliberate error)."""
    return np.asarray(t) >= ep.imitation_from_s - _TIME_TOL
_STD_FLOOR = 1e-3
_WRENCH_STD_FLOOR = 0.1  # N / N*m
# Floors of the input standard deviations, in each feature's units: what a deployment may vary
# that the demonstrations did not (a scripted expert never tilts its tool, so the rotation and
# gravity features are constant in the demos: a 1e-3 floor would turn a 1 degree tilt at
# deployment into a 17-sigma input). 2 mm, 0.05 (~3 degrees), 0.5 N, 0.05 N*m, 0.05.
PROPRIO_STD_FLOOR = np.array([2e-3] * 3 + [0.05] * 6 + [0.5] * 3 + [0.05] * 3 + [0.05] * 3,
                             dtype=np.float32)
PHI_STD_FLOOR = 0.02  # phi values (derived phi: m, rot6d, image intensities in [0, 1])


# -- streams and geometry -----------------------------------------------------------------------
@dataclass
class PoseStream:
    """Time-stamped TCP poses (and wrenches): ``t`` (N,) s increasing, ``p`` (N,3) m world,
    ``R`` (N,3,3) world, ``wrench`` (N,6) robot on environment about the TCP, world axes (or None
    for a path without wrenches, such as a global chunk)."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    wrench: np.ndarray | None = None

    @classmethod
    def from_pose7(cls, t: np.ndarray, pose7: np.ndarray,
                   wrench: np.ndarray | None = None) -> PoseStream:
        """From ``[x, y, z, qw, qx, qy, qz]`` rows."""
        pose7 = np.asarray(pose7, dtype=float)
        return cls(np.asarray(t, dtype=float), pose7[:, :3].copy(),
                   unit_quats_to_matrices(pose7[:, 3:]),
                   None if wrench is None else np.asarray(wrench, dtype=float))


def hold_index(times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each query time (s); 0 before the first sample."""
    idx = np.searchsorted(times, np.asarray(query, dtype=float) + _TIME_TOL, side="right") - 1
    return np.clip(idx, 0, len(times) - 1)


def relative_pose9(p0: np.ndarray, R0: np.ndarray, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Poses ``(p, R)`` (B, K, 3) / (B, K, 3, 3) relative to ``(p0, R0)`` (B, 3) / (B, 3, 3):
    ``[R0^T (p - p0), matrices_to_rot6d(R0^T R)]`` -> (B, K, 9)."""
    R0t = np.swapaxes(R0, 1, 2)
    dp = np.einsum("bij,bkj->bki", R0t, p - p0[:, None, :])
    dR = np.einsum("bij,bkjl->bkil", R0t, R)
    return np.concatenate([dp, matrices_to_rot6d(dR)], axis=-1)


def proprio_features(stream: PoseStream, t: np.ndarray, history: int,
                     dt: float = DT) -> np.ndarray:
    """(B, T_o, 18) float32 history ending at each ``t`` (B,) s; columns
    :data:`PROPRIO_FEATURES` (module docstring)."""
    if stream.wrench is None:
        raise ValueError("proprio_features needs a stream with wrenches")
    t = np.asarray(t, dtype=float)
    i0 = hold_index(stream.t, t)
    q = t[:, None] - dt * np.arange(history - 1, -1, -1)[None, :]
    ik = hold_index(stream.t, q)
    p0, R0 = stream.p[i0], stream.R[i0]
    rel = relative_pose9(p0, R0, stream.p[ik], stream.R[ik])
    R0t = np.swapaxes(R0, 1, 2)
    w = stream.wrench[ik]
    f = np.einsum("bij,bkj->bki", R0t, w[..., :3])
    m = np.einsum("bij,bkj->bki", R0t, w[..., 3:])
    up = stream.R[ik][..., 2, :]  # R_k^T e_z is the third row of R_k
    return np.concatenate([rel, f, m, up], axis=-1).astype(np.float32)


def action_targets(stream: PoseStream, t: np.ndarray, horizon: int,
                   dt: float = DT, targets: PoseStream | None = None) -> np.ndarray:
    """(B, T_a, 9) float32 poses of ``targets`` (default: ``stream`` itself) at ``t + j dt``,
    ``j = 1..T_a`` (held at the end of the stream), relative to the TCP of ``stream`` at each
    ``t`` (B,) s."""
    t = np.asarray(t, dtype=float)
    tgt = stream if targets is None else targets
    i0 = hold_index(stream.t, t)
    ij = hold_index(tgt.t, t[:, None] + dt * np.arange(1, horizon + 1)[None, :])
    return relative_pose9(stream.p[i0], stream.R[i0], tgt.p[ij], tgt.R[ij]).astype(np.float32)


def extend_stream(stream: PoseStream, span_s: float, fit_s: float = EXTEND_FIT_S) -> PoseStream:
    """``stream`` followed by ``span_s`` s more of samples every 10 ms that continue its last
    position at its mean velocity over the final ``fit_s`` s (m/s, world; zero for a stream
    shorter than one sample), orientation held at the last one; no wrenches. ``span_s <= 0``
    returns ``stream`` itself."""
    if span_s <= 0.0:
        return stream
    t, p = stream.t, stream.p
    j = int(hold_index(t, np.array([t[-1] - fit_s]))[0])
    span = t[-1] - t[j]
    v = (p[-1] - p[j]) / span if span > 0.0 else np.zeros(3)
    tau = _EXTEND_STEP_S * np.arange(1, int(np.ceil(span_s / _EXTEND_STEP_S)) + 1)
    return PoseStream(np.concatenate([t, t[-1] + tau]),
                      np.concatenate([p, p[-1] + tau[:, None] * v[None, :]]),
                      np.concatenate([stream.R, np.repeat(stream.R[-1:], tau.size, axis=0)]))


def target_stream(ep: Episode, targets: str, episode_end: str = "hold",
                  extend_s: float = 0.0) -> PoseStream:
    """The poses an action chunk is learned from, at the episode's state times: ``"commanded"``
    the command stream's pose target in force at each tick
    (:meth:`~fp_adapter.data.command_stream.CommandStream.pose_at`; a
    :class:`~fp_adapter.data.schema.DemoFormatError` for an episode without one, saying to
    use measured targets or recollect), ``"measured"`` the recorded TCP poses, ``"hybrid"`` the
    commanded pose with the measured position along the row's force-controlled translational
    axes (:func:`hybrid_targets`). ``episode_end = "extend"`` continues the stream ``extend_s``
    s past the episode's end (:func:`extend_stream`); ``"hold"`` returns it as recorded."""
    if episode_end not in EPISODE_ENDS:
        raise ValueError(f"episode_end must be one of {EPISODE_ENDS}, got {episode_end!r}")
    s = ep.state
    if targets == "measured":
        goal = PoseStream.from_pose7(s.t, s.tcp_pose)
    elif targets == "commanded":
        goal = PoseStream.from_pose7(s.t, require_commands(ep).pose_at(s.t))
    elif targets == "hybrid":
        goal = PoseStream.from_pose7(s.t, hybrid_targets(require_commands(ep), s.t, s.tcp_pose))
    else:
        raise ValueError(f"targets must be one of {TARGETS}, got {targets!r}")
    return extend_stream(goal, extend_s) if episode_end == "extend" else goal


def hybrid_targets(commands: CommandStream, t: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """(N, 7) poses at times ``t`` (s): the commanded pose target, whose position along each
    force-controlled translational axis of the row in force (its ``force_frame``, world axes) is
    replaced by the ``measured`` (N, 7) TCP position's; orientation commanded."""
    cmd = commands.pose_at(t)
    i = commands.index_at(t)
    F = unit_quats_to_matrices(commands.force_frame[i])  # (N, 3, 3): columns = axes, world
    along = np.einsum("nji,nj->ni", F, measured[:, :3] - cmd[:, :3])  # force-frame components
    along *= commands.force_axes[i, :3]
    out = cmd.copy()
    out[:, :3] += np.einsum("nij,nj->ni", F, along)
    return out


def prepare_image(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 HxWx3 RGB -> (3, size, size) uint8 (area-resized when the size differs)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"wrist image must be uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
    if rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


# -- phi sources --------------------------------------------------------------------------------
CameraFrames = dict  # camera name -> list of {"rgb", "depth", "t", "K", "pose"} frame dicts


def episode_frames(ep: Episode) -> CameraFrames:
    """Every camera's frames of ``ep`` decoded, as the observation dicts' image entries."""
    out: CameraFrames = {}
    for name, seq in ep.cameras.items():
        out[name] = [{"rgb": fr.rgb, "depth": fr.depth, "t": fr.t, "K": fr.K, "pose": fr.pose}
                     for fr in seq]
    return out


def episode_observation(ep: Episode, frames: CameraFrames, t: float) -> dict:
    """The observation dict a policy would get at ``t`` (s): the state at or before ``t``
    (``tcp_pose``, ``tcp_twist``, ``wrench``, ``gripper``), each camera's latest frame at or before
    ``t`` (cameras without one yet are left out) and ``meta``."""
    s = ep.state
    i = int(hold_index(s.t, np.array([t]))[0])
    images = {}
    for name, fr in frames.items():
        ts = ep.cameras[name].t
        if len(ts) and ts[0] <= t + _TIME_TOL:
            images[name] = fr[int(hold_index(ts, np.array([t]))[0])]
    return {"t": float(t), "tcp_pose": s.tcp_pose[i].copy(), "tcp_twist": s.tcp_twist[i].copy(),
            "wrench": s.wrench[i].copy(), "gripper": float(s.gripper[i]), "images": images,
            "meta": dict(ep.meta)}


class PhiSource(Protocol):
    """Where phi comes from: ``name``, ``dim`` (None until known), ``describe()`` (JSON for the
    checkpoint's config) and ``episode_phi(ep, frames)`` -> ``(t_j (M,), phi (M, dim))`` at the
    times ``t_j`` a global policy observes."""

    name: str
    dim: int | None

    def describe(self) -> dict: ...

    def episode_phi(self, ep: Episode, frames: CameraFrames) -> tuple[np.ndarray, np.ndarray]: ...


def _observe_times(ep: Episode, camera: str) -> np.ndarray:
    if camera not in ep.cameras or len(ep.cameras[camera]) == 0:
        raise DemoFormatError(ep.path, f"cameras/{camera}", "missing or empty: phi is computed at "
                                                           "its frame times")
    return ep.cameras[camera].t


def _check_phi(phi: np.ndarray, src: PhiSource, ep: Episode) -> np.ndarray:
    if phi.ndim != 2 or not np.all(np.isfinite(phi)):
        raise ValueError(f"{ep.path}: phi source {src.name!r} gave a non-finite or non-vector phi")
    if src.dim is None:
        src.dim = int(phi.shape[1])
    elif phi.shape[1] != src.dim:
        raise ValueError(f"{ep.path}: phi source {src.name!r} gave {phi.shape[1]} values, "
                         f"{src.dim} before")
    return phi.astype(np.float32)


class DerivedPhi:
    """The fallback phi (no global policy): :func:`fp_adapter.plugins.global_policy.derive_phi` of the
    demonstration's own path as the chunk (``steps`` waypoints ``chunk_dt`` s apart, the first at
    the observation) with the observation at each frame of ``camera``."""

    name = "derived"

    def __init__(self, camera: str = "global", chunk_dt: float = 0.1, steps: int = 10) -> None:
        from fp_adapter.plugins.global_policy import DERIVED_PHI_DIM

        self.camera = camera
        self.chunk_dt = float(chunk_dt)
        self.steps = int(steps)
        self.dim: int | None = DERIVED_PHI_DIM

    def describe(self) -> dict:
        return {"source": self.name, "dim": self.dim, "camera": self.camera,
                "chunk_dt": self.chunk_dt, "chunk_steps": self.steps,
                "function": "fp_adapter.global_policy.derive_phi"}

    def episode_phi(self, ep: Episode, frames: CameraFrames) -> tuple[np.ndarray, np.ndarray]:
        from fp_adapter.plugins.global_policy import derive_phi

        tj = _observe_times(ep, self.camera)
        s = ep.state
        out = []
        for t in tj:
            obs = episode_observation(ep, frames, float(t))
            ct = t + self.chunk_dt * np.arange(self.steps)
            chunk = ActionChunk(t=ct, poses=s.tcp_pose[hold_index(s.t, ct)], t_obs=float(t))
            out.append(derive_phi(obs, chunk))
        return tj.copy(), _check_phi(np.stack(out), self, ep)


class PolicyPhi:
    """phi of a frozen global policy: ``policy`` is a scheduler ``GlobalPolicy`` (for a plug-in,
    its :class:`~fp_adapter.plugins.global_policy.GlobalPolicyAdapter`, which derives a phi when the
    policy gives none), reset per episode and called on the observation at each frame of
    ``camera``; ``label`` names it in the config."""

    name = "policy"

    def __init__(self, policy: Any, label: str, camera: str = "global") -> None:
        self.policy = policy
        self.label = label
        self.camera = camera
        self.dim: int | None = None

    def describe(self) -> dict:
        return {"source": self.name, "dim": self.dim, "camera": self.camera, "policy": self.label}

    def episode_phi(self, ep: Episode, frames: CameraFrames) -> tuple[np.ndarray, np.ndarray]:
        from fp_adapter.runtime.policies import Observation

        tj = _observe_times(ep, self.camera)
        self.policy.reset()
        out = []
        for t in tj:
            d = episode_observation(ep, frames, float(t))
            obs = Observation(float(t), d["tcp_pose"], d["tcp_twist"], d["wrench"], None, d)
            chunk = self.policy(obs)
            if getattr(chunk, "phi", None) is None:
                raise ValueError(f"{ep.path}: global policy {self.label!r} returned no phi at "
                                 f"t = {t:.3f} s")
            out.append(np.asarray(chunk.phi, dtype=float).reshape(-1))
        return tj.copy(), _check_phi(np.stack(out), self, ep)


# -- episodes -----------------------------------------------------------------------------------
@dataclass
class EpisodeSamples:
    """The samples of one episode: ``t`` (L,) s; ``image_index`` (L,) into ``images``
    (M, 3, S, S) uint8; ``proprio`` (L, T_o, 18) and ``actions`` (L, T_a, 9) float32; targets
    ``frame_R`` (L, 3, 3) relative to the TCP at ``t``, ``frame_valid`` (L,) bool, ``mask``
    (L, 6) float32, ``wrench`` (L, 6) float32 IF axes (NaN where not force-controlled); phi at
    the global observation times ``phi_t`` (G,) s: ``phi`` (G, D) float32."""

    path: Path
    t: np.ndarray
    image_index: np.ndarray
    images: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    frame_R: np.ndarray
    frame_valid: np.ndarray
    mask: np.ndarray
    wrench: np.ndarray
    phi_t: np.ndarray
    phi: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _label_array(labels: Labels, name: str, path: Path) -> np.ndarray:
    if name not in labels.arrays:
        raise DemoFormatError(path, f"labels/{labels.method}/{name}",
                              "missing (the local policy needs t, R or rot6d, mask, wrench_ref)")
    return labels.arrays[name]


def _label_frames(labels: Labels, path: Path, R_tcp: np.ndarray) -> np.ndarray:
    """Label frames relative to the TCP at the label times."""
    if "R" in labels.arrays:
        R = labels.arrays["R"]
    elif "rot6d" in labels.arrays:
        R = rot6d_to_matrices(labels.arrays["rot6d"])
    else:
        raise DemoFormatError(path, f"labels/{labels.method}/R",
                              "missing (neither R nor rot6d is present)")
    frame = labels.attrs.get("frame")
    if frame == "world":
        return np.einsum("bji,bjk->bik", R_tcp, R)
    if frame == "tcp":
        return R
    raise DemoFormatError(path, f"labels/{labels.method}@frame", f"is {frame!r}, need tcp/world")


def load_episode_samples(path: str | os.PathLike, method: str, image_size: int, history: int,
                         horizon: int, phi_source: PhiSource, camera: str = "wrist",
                         dt: float = DT, targets: str = "commanded",
                         episode_end: str = "hold") -> EpisodeSamples:
    """Cut one labelled episode into samples (module docstring; ``targets``: one of
    :data:`TARGETS`; ``episode_end``: one of :data:`EPISODE_ENDS`). Raises
    :class:`DemoFormatError` (a ``ValueError`` naming the file and
    field) without ``method`` labels, a needed field or, for commanded targets, a command
    stream."""
    path = Path(path)
    ep = load_episode(path)
    if method not in ep.labels:
        raise DemoFormatError(path, f"labels/{method}", "missing: label the demonstrations "
                                                        "first (fp_adapter.frames.labelling.label_dir)")
    labels = load_labels(path, method)
    goal = target_stream(ep, targets, episode_end, horizon * dt)
    t = _label_array(labels, "t", path)
    cam = ep.images(camera)
    if len(cam) == 0:
        raise DemoFormatError(path, f"cameras/{camera}", "has no frames")
    # no sample before the first frame, nor from a recovery demonstration's deliberate error
    keep = (t >= cam.t[0] - _TIME_TOL) & imitated(ep, t)
    s = ep.state
    stream = PoseStream.from_pose7(s.t, s.tcp_pose, s.wrench)
    R_tcp = stream.R[hold_index(stream.t, t)]
    frame_R = _label_frames(labels, path, R_tcp)
    mask = _label_array(labels, "mask", path).astype(np.float32)
    wrench = _label_array(labels, "wrench_ref", path).astype(np.float32)
    wrench = np.where(mask > 0.5, wrench, np.nan).astype(np.float32)
    if "mode" in labels.arrays:
        modes = np.array([m.decode() if isinstance(m, bytes) else str(m)
                          for m in labels.arrays["mode"]])
        valid = modes != "free"
    else:
        valid = mask.any(axis=1)
    t = t[keep]
    frames = episode_frames(ep)
    phi_t, phi = phi_source.episode_phi(ep, frames)
    images = np.stack([prepare_image(fr["rgb"], image_size) for fr in frames[camera]])
    return EpisodeSamples(
        path=path, t=t, image_index=hold_index(cam.t, t), images=images,
        proprio=proprio_features(stream, t, history, dt),
        actions=action_targets(stream, t, horizon, dt, goal),
        frame_R=frame_R[keep].astype(np.float32), frame_valid=valid[keep], mask=mask[keep],
        wrench=wrench[keep], phi_t=phi_t, phi=phi)


def split_episodes(paths: Sequence[Path], val_fraction: float,
                   seed: int) -> tuple[list[Path], list[Path]]:
    """Seeded split by episode: ``round(val_fraction * n)`` validation episodes (at least one when
    ``val_fraction > 0`` and n >= 2), the rest for training; both keep the sorted order."""
    paths = list(paths)
    n = len(paths)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, n - 1)
    chosen = set(np.random.default_rng(seed).permutation(n)[:n_val].tolist())
    return ([p for i, p in enumerate(paths) if i not in chosen],
            [p for i, p in enumerate(paths) if i in chosen])


class LocalDataset:
    """Samples of several episodes, batched in memory (no worker processes: 2-core machines).

    ``phi_max_age`` (s): the global chunk's staleness bound (module docstring).
    """

    def __init__(self, episodes: list[EpisodeSamples], phi_max_age: float = 0.5) -> None:
        if not episodes:
            raise ValueError("a dataset needs at least one episode")
        self.episodes = episodes
        self.phi_max_age = float(phi_max_age)
        self.ep_index = np.concatenate([np.full(len(e), i) for i, e in enumerate(episodes)])
        self.row_index = np.concatenate([np.arange(len(e)) for e in episodes])

    def __len__(self) -> int:
        return int(self.ep_index.shape[0])

    @property
    def paths(self) -> list[Path]:
        return [e.path for e in self.episodes]

    def phi(self, items: np.ndarray, ages: np.ndarray) -> np.ndarray:
        """phi (len(items), D) of samples ``items``: the latest global observation at or before
        ``t - age`` (the first one when none is that old)."""
        out = []
        for k, i in enumerate(items):
            ep = self.episodes[self.ep_index[i]]
            j = hold_index(ep.phi_t, np.array([ep.t[self.row_index[i]] - ages[k]]))[0]
            out.append(ep.phi[j])
        return np.stack(out)

    def batch(self, items: np.ndarray, rng: np.random.Generator,
              shift_px: int = 0, force_scale: tuple[float, float] = (1.0, 1.0)
              ) -> dict[str, torch.Tensor]:
        """Tensors for sample indices ``items``; phi ages, image shifts (random translations
        of up to ``shift_px``, edge-padded) and force-history scales drawn from ``rng``.

        ``force_scale = (lo, hi)``: the measured force and moment history of each sample is
        multiplied by one log-uniform factor in ``[lo, hi]`` (the targets are not). In a
        demonstration the measured force equals the reference the expert held, so a network can
        learn to copy the measured magnitude into its reference; in closed loop that copy has
        every force as a fixed point and the reference drifts. Scaling keeps the directions and
        the contact events and makes the magnitude something to infer from the task."""
        items = np.asarray(items)
        eps = self.ep_index[items]
        rows = self.row_index[items]
        imgs = np.stack([self.episodes[e].images[self.episodes[e].image_index[r]]
                         for e, r in zip(eps, rows, strict=True)])
        if shift_px > 0:
            imgs = _random_shift(imgs, shift_px, rng)
        ages = rng.uniform(0.0, self.phi_max_age, len(items))
        g = lambda name: np.stack([getattr(self.episodes[e], name)[r]  # noqa: E731
                                   for e, r in zip(eps, rows, strict=True)])
        proprio = g("proprio")
        lo, hi = force_scale
        if (lo, hi) != (1.0, 1.0):
            k = np.exp(rng.uniform(np.log(lo), np.log(hi), len(items))).astype(np.float32)
            proprio[..., FORCE_COLUMNS] *= k[:, None, None]
        return {
            "image": torch.from_numpy(imgs),
            "proprio": torch.from_numpy(proprio),
            "phi": torch.from_numpy(self.phi(items, ages)),
            "actions": torch.from_numpy(g("actions")),
            "frame_R": torch.from_numpy(g("frame_R")),
            "frame_valid": torch.from_numpy(g("frame_valid").astype(np.float32)),
            "mask": torch.from_numpy(g("mask")),
            "wrench": torch.from_numpy(g("wrench")),
        }


def _random_shift(imgs: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Translate each (3, S, S) image by up to ``pad`` px (edge padding), as in DrQ."""
    n, _, h, w = imgs.shape
    padded = np.pad(imgs, ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    dx = rng.integers(0, 2 * pad + 1, n)
    dy = rng.integers(0, 2 * pad + 1, n)
    return np.stack([padded[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(n)])


def load_dataset(paths: Sequence[Path], method: str, image_size: int, history: int,
                 horizon: int, phi_source: PhiSource, phi_max_age: float = 0.5,
                 camera: str = "wrist", progress: bool = False,
                 targets: str = "commanded", episode_end: str = "hold") -> LocalDataset:
    """:class:`LocalDataset` of the episodes ``paths`` (errors name the file); ``targets``: where
    the action chunks come from (:data:`TARGETS`); ``episode_end``: what they hold past an
    episode's end (:data:`EPISODE_ENDS`)."""
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc="loading episodes", unit="ep", leave=False)
    eps = [load_episode_samples(p, method, image_size, history, horizon, phi_source, camera,
                                targets=targets, episode_end=episode_end) for p in it]
    return LocalDataset(eps, phi_max_age)


# -- statistics ---------------------------------------------------------------------------------
def _mean_std(x: np.ndarray, axis: int | tuple[int, ...], floor: float) -> tuple[np.ndarray, ...]:
    x = x.astype(np.float64)
    return (x.mean(axis=axis).astype(np.float32),
            np.maximum(x.std(axis=axis), floor).astype(np.float32))


def compute_stats(ds: LocalDataset, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Normalisation statistics ``{name: (mean, std)}`` of a (training) dataset: ``proprio`` per
    feature, ``phi`` per value (ages drawn as in training), ``action`` per step and value,
    ``wrench`` per axis over the force-controlled rows (0 / 1 on an axis never force-controlled).
    Standard deviations are floored: inputs at :data:`PROPRIO_STD_FLOOR` / :data:`PHI_STD_FLOOR`,
    actions at 1e-3, the wrench at 0.1 N or N*m."""
    pro = np.concatenate([e.proprio for e in ds.episodes])
    act = np.concatenate([e.actions for e in ds.episodes])
    n = len(ds)
    items = np.random.default_rng(seed).permutation(n)[:min(n, 20000)]
    phi = ds.phi(items, np.random.default_rng(seed + 1).uniform(0.0, ds.phi_max_age, len(items)))
    w = np.concatenate([e.wrench for e in ds.episodes]).astype(np.float64)
    w_mean = np.zeros(6, np.float32)
    w_std = np.ones(6, np.float32)
    for k in range(6):
        col = w[:, k][np.isfinite(w[:, k])]
        if col.size >= 2:
            w_mean[k] = col.mean()
            w_std[k] = max(col.std(), _WRENCH_STD_FLOOR)
    p_mean, p_std = _mean_std(pro, (0, 1), _STD_FLOOR)
    phi_mean, phi_std = _mean_std(phi, 0, PHI_STD_FLOOR)
    return {"proprio": (p_mean, np.maximum(p_std, PROPRIO_STD_FLOOR)), "phi": (phi_mean, phi_std),
            "action": _mean_std(act, 0, _STD_FLOOR), "wrench": (w_mean, w_std)}

