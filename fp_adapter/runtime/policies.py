"""What the scheduler's two policies see and return (section IV-B/C of the paper): the
:class:`Observation` handed to both, the protocols of the global (visuomotor) policy and of the
local force policy, the local policy's output :class:`LocalAction`, and the check every local
action passes before it reaches the router (:func:`validate_local_action`).

:class:`LocalPolicy` is the protocol the scheduler runs; the network behind the trained one is
:class:`~fp_adapter.learning.local_network.LocalPolicyNet`, and
:class:`~fp_adapter.learning.local_inference.LocalForcePolicy` is the runtime wrapper over its
checkpoint that implements this protocol.

Times are float64 seconds of the episode clock; poses ``[x, y, z, qw, qx, qy, qz]`` in the world;
twists ``[v, w]`` and wrenches ``[f, m]`` (robot on environment, about the TCP) in world axes unless
a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from fp_adapter.runtime.action_chunk import ActionChunk, ChunkError
from fp_adapter.spatial import quat_multiply_rows, quat_normalize, quat_to_matrix

__all__ = ["Observation", "GlobalPolicy", "LocalPolicy", "LocalAction", "validate_local_action"]


# -- what policies see and return ---------------------------------------------------------------
@dataclass(frozen=True)
class Observation:
    """What the scheduler hands a policy: ``t`` (s) when the state was measured, the measured TCP
    ``tcp_pose`` (7,), ``tcp_twist`` (6,) and ``wrench`` (6,), the latest global feature ``phi``
    (or None), and ``extra``: whatever the user's ``obs_fn(t)`` returns (images, ...)."""

    t: float
    tcp_pose: np.ndarray
    tcp_twist: np.ndarray
    wrench: np.ndarray
    phi: np.ndarray | None = None
    extra: Any = None


class GlobalPolicy(Protocol):
    """The user's visuomotor policy: ``reset()``, and a call returning an
    :class:`~fp_adapter.runtime.action_chunk.ActionChunk` whose ``t_obs`` is ``obs.t``."""

    def reset(self) -> None: ...

    def __call__(self, obs: Observation) -> ActionChunk: ...


@dataclass(frozen=True)
class LocalAction:
    """Output of the local force policy, computed from the observation at ``t_obs`` (s).

    * ``frame``: interaction frame orientation relative to the TCP at ``t_obs`` (quaternion
      ``[w, x, y, z]``, TCP axes); its origin is the TCP.
    * ``mask_prob``: (6,) probability that each frame axis ``[x, y, z, rx, ry, rz]`` is
      force-controlled (the selection mask before thresholding; the router's signal).
    * ``wrench``: (6,) reference wrench in frame axes (N, N*m), robot on environment.
    * ``motion``: the motion chunk as absolute TCP poses (:meth:`from_deltas` builds one from the
      relative motions ``Delta s`` a local policy predicts).
    """

    t_obs: float
    frame: np.ndarray
    mask_prob: np.ndarray
    wrench: np.ndarray
    motion: ActionChunk

    @staticmethod
    def from_deltas(t_obs: float, tcp_pose: np.ndarray, t: np.ndarray, deltas: np.ndarray,
                    frame: np.ndarray, mask_prob: np.ndarray, wrench: np.ndarray) -> LocalAction:
        """Compose relative motions with the TCP pose at the observation: ``deltas`` (N, 7) are
        ``[dp, dq]`` in TCP axes, ``p = p0 + R0 dp``, ``q = q0 * dq``; ``t`` (N,) their due times."""
        p0 = np.asarray(tcp_pose[:3], float)
        q0 = np.asarray(tcp_pose[3:], float)
        R0 = quat_to_matrix(q0)
        d = np.asarray(deltas, float)
        poses = np.empty((d.shape[0], 7))
        poses[:, :3] = p0 + d[:, :3] @ R0.T
        poses[:, 3:] = quat_multiply_rows(q0, d[:, 3:])
        return LocalAction(t_obs, np.asarray(frame, float), np.asarray(mask_prob, float),
                           np.asarray(wrench, float),
                           ActionChunk(t=np.asarray(t, float), poses=poses, t_obs=t_obs,
                                       source="local"))


class LocalPolicy(Protocol):
    """The local force policy: ``reset()`` and a call returning a :class:`LocalAction`."""

    def reset(self) -> None: ...

    def __call__(self, obs: Observation) -> LocalAction: ...


def validate_local_action(act: Any, max_wrench: np.ndarray) -> dict[str, np.ndarray]:
    """Check a local policy's output: a :class:`LocalAction` with a (4,) unit quaternion
    ``frame``, (6,) ``mask_prob`` in [0, 1] and a (6,) ``wrench`` within ``+-max_wrench`` (N,
    N*m), all finite. Returns those three as float arrays (the frame normalised); raises
    :class:`ChunkError` naming the field. The motion chunk is checked by the caller."""
    if not isinstance(act, LocalAction):
        raise ChunkError("malformed", f"expected a LocalAction, got {type(act).__name__}")
    vals = {}
    for name, n in (("frame", 4), ("mask_prob", 6), ("wrench", 6)):
        try:
            a = np.array(getattr(act, name), dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ChunkError("malformed", f"{name} is not numeric") from exc
        if a.shape != (n,):
            raise ChunkError("malformed", f"{name} has {a.size} values, expected {n}")
        if not np.all(np.isfinite(a)):
            raise ChunkError("nonfinite", f"{name} contains NaN or inf")
        vals[name] = a
    if np.any(vals["mask_prob"] < 0) or np.any(vals["mask_prob"] > 1):
        raise ChunkError("malformed", "mask probabilities outside [0, 1]")
    if np.any(np.abs(vals["wrench"]) > max_wrench):
        raise ChunkError("malformed", f"reference wrench {vals['wrench'].round(2).tolist()} "
                                      f"beyond the max contact wrench")
    if abs(np.linalg.norm(vals["frame"]) - 1.0) > 0.1:
        raise ChunkError("malformed", f"frame quaternion norm "
                                      f"{np.linalg.norm(vals['frame']):.3f} is not 1")
    vals["frame"] = quat_normalize(vals["frame"])
    return vals
