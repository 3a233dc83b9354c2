"""``--policy lerobot:PATH``: a trained LeRobot checkpoint directory (``config.json``,
``model.safetensors`` and the policy's processor pipelines, as ``lerobot-train`` saves them under
``checkpoints/<step>/pretrained_model``) as the global policy, with nothing written by the user.

It calls exactly two LeRobot entry points (:func:`load_checkpoint`):
``lerobot.policies.factory.get_policy_class(type).from_pretrained(PATH)`` and
``lerobot.policies.factory.make_pre_post_processors(config, pretrained_path=PATH)``, so the
checkpoint's own normalisation runs on the way in and out. LeRobot 0.4.x needs torch < 2.11: in
fp_adapter's own environment it is usually absent, and then the way to run such a checkpoint is
``fp-adapter serve lerobot:PATH`` inside LeRobot's environment and ``--policy ws://HOST:PORT``
here (:mod:`fp_adapter.serving.serve`).

The conventions are those of ``fp-adapter export lerobot`` (:mod:`fp_adapter.data.lerobot_export`):
the policy sees ``observation.state`` (8,) = TCP pose (scalar-first quaternion in the export's
hemisphere) + gripper, ``observation.environment_state`` (6,) = the wrench,
``observation.images.<camera>`` (3, H, W) float in [0, 1] for each camera its config asks for,
and ``task``. Its chunk's action ``k`` (absolute TCP pose [+ gripper]) is due
``(k + 1) * action_dt`` after the observation (``action_dt``: ``--option action_dt=S``, default
the export's 0.1 s); quaternions are normalised (ACT's are not: norms of 0.76 were seen) and put
into the observation's hemisphere. LeRobot's loading chatter goes to stderr, never to stdout
(``wrap --json``).

The global feature φ that conditions a local force policy is the policy's own: the input of one
of its submodules, averaged over every axis but the feature axis. For ACT it is the input of
``model.action_head``, the transformer decoder's output over the chunk (``dim_model`` = 512
values): what the policy plans, from images, state and wrench. ``--option phi_module=NAME``
names another submodule (a dotted path under the policy); ``phi_module=none``, or a policy type
with no default, leaves φ to :func:`~fp_adapter.plugins.global_policy.derive_phi`.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.data.lerobot_export import ENV_KEY, STATE_KEY, hemisphere, image_key
from fp_adapter.plugins.global_policy import GlobalPolicyAdapter
from fp_adapter.runtime.action_chunk import ChunkError

__all__ = ["LeRobotCheckpointAdapter", "load_checkpoint", "lerobot_observation",
           "chunk_from_actions", "DEFAULT_ACTION_DT", "PHI_MODULES"]

DEFAULT_ACTION_DT = 0.1  # s: the export's --action-dt default
# The submodule whose input is φ, by LeRobot policy type (module docstring).
PHI_MODULES = {"act": "model.action_head"}
_MIN_QUAT_NORM = 0.2  # below this a predicted quaternion carries no orientation: refuse it


def load_checkpoint(path: Path) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` of the LeRobot checkpoint directory ``path``
    on the CPU (the two LeRobot entry points of the module docstring); a ``RuntimeError`` when
    LeRobot is not importable, naming the alternative."""
    cfg_file = path / "config.json"
    try:
        policy_type = json.loads(cfg_file.read_text())["type"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"lerobot:{path}: {cfg_file} is not a LeRobot policy config with a "
                         f"'type' ({exc})") from exc
    with contextlib.redirect_stdout(sys.stderr):
        try:
            from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        except ImportError as exc:
            raise RuntimeError(
                f"lerobot:{path} needs LeRobot in this environment ({exc}); or serve it from "
                f"LeRobot's environment with `fp-adapter serve lerobot:{path}` and use "
                f"--policy ws://HOST:PORT") from exc
        policy = get_policy_class(policy_type).from_pretrained(str(path))
        policy.eval()
        device = {"device": "cpu"}
        pre, post = make_pre_post_processors(
            policy.config, pretrained_path=str(path),
            preprocessor_overrides={"device_processor": device},
            postprocessor_overrides={"device_processor": device})
    return policy, pre, post


def _input_keys(policy: Any) -> set[str] | None:
    feats = getattr(getattr(policy, "config", None), "input_features", None)
    return None if not isinstance(feats, Mapping) else set(feats)


def lerobot_observation(obs: Mapping[str, Any], wanted: set[str] | None = None) -> dict:
    """The unbatched LeRobot observation of fp_adapter's observation dict (torch tensors; the
    preprocessor adds the batch dimension): the keys of the module docstring, images only of
    the cameras in ``wanted`` (the policy's input features; None: every camera). A wanted key
    the observation cannot supply is a ``ValueError`` naming it."""
    import torch

    pose = np.asarray(obs["tcp_pose"], float).copy()
    pose[3:] = hemisphere(pose[3:] / np.linalg.norm(pose[3:]))
    state = np.concatenate([pose, [float(obs.get("gripper", 0.0))]]).astype(np.float32)
    out: dict[str, Any] = {STATE_KEY: torch.from_numpy(state),
                           ENV_KEY: torch.from_numpy(np.asarray(obs["wrench"], np.float32))}
    for cam, frame in (obs.get("images") or {}).items():
        key = image_key(cam)
        if wanted is None or key in wanted:
            rgb = np.asarray(frame["rgb"], np.float32) / 255.0
            out[key] = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))
    if wanted is not None:
        missing = sorted(k for k in wanted if k not in out)
        if missing:
            raise ValueError(f"the policy wants {missing}, which the observation does not have "
                             f"(cameras: {sorted(obs.get('images') or {})})")
    out["task"] = str((obs.get("meta") or {}).get("task", ""))
    return out


def chunk_from_actions(actions: np.ndarray, obs: Mapping[str, Any], action_dt: float) -> dict:
    """The chunk dict of LeRobot actions ``(H, 7 | 8)`` (absolute TCP poses [+ gripper]) for the
    observation ``obs``: action k at ``t_rel = (k + 1) * action_dt``, quaternions normalised and
    in the hemisphere of the observation's. ``ChunkError`` for a wrong width or a quaternion
    of (almost) zero norm."""
    a = np.array(actions, dtype=float)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.shape[1] not in (7, 8):
        raise ChunkError("malformed", f"LeRobot actions of shape {a.shape}: expected (H, 7) "
                                      f"absolute TCP poses or (H, 8) with the gripper (the "
                                      f"`fp-adapter export lerobot` action)")
    qn = np.linalg.norm(a[:, 3:7], axis=1)
    if not np.all(np.isfinite(qn)) or np.any(qn < _MIN_QUAT_NORM):
        raise ChunkError("malformed", f"quaternion norms {np.nanmin(qn):.3f}..{np.nanmax(qn):.3f}"
                                      f": too small to normalise")
    q = a[:, 3:7] / qn[:, None]
    a[:, 3:7] = hemisphere(q, np.asarray(obs["tcp_pose"], float)[3:])
    out = {"poses": a[:, :7], "t_rel": action_dt * np.arange(1, a.shape[0] + 1)}
    if a.shape[1] == 8:
        out["gripper"] = a[:, 7]
    return out


class LeRobotCheckpointAdapter(GlobalPolicyAdapter):
    """``lerobot:PATH`` (module docstring). ``loader`` replaces :func:`load_checkpoint`
    (tests); ``action_dt`` (s) is the export's."""

    shape = "lerobot-checkpoint"
    call_name = "predict_action_chunk"

    def __init__(self, path: str | Path, action_dt: float = DEFAULT_ACTION_DT,
                 label: str | None = None, loader=load_checkpoint,
                 phi_module: str | None = "default") -> None:
        path = Path(path).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"lerobot:{path}: no such checkpoint directory")
        policy, pre, post = loader(path)
        super().__init__(policy, label or f"LeRobot checkpoint {path}")
        self.path = path
        self.preprocessor = pre
        self.postprocessor = post
        self.action_dt = float(action_dt)
        if not (np.isfinite(self.action_dt) and self.action_dt > 0):
            raise ValueError(f"lerobot:{path}: action_dt = {action_dt} s must be > 0")
        self.wanted = _input_keys(policy)
        cams = sorted(k[len("observation.images."):] for k in (self.wanted or ())
                      if k.startswith("observation.images."))
        self.cameras = tuple(cams) if cams else None
        self.image_size = _image_size(policy, self.wanted)
        self._phi: Any = None
        self.phi_module = self._hook_phi(policy, phi_module)

    def _hook_phi(self, policy: Any, name: str | None) -> str | None:
        """Register the forward pre-hook that keeps φ's module input; the module's name, or None
        when φ is left to ``derive_phi``. An unknown name is a ``ValueError`` naming it."""
        if name == "default":
            name = PHI_MODULES.get(str(getattr(policy, "name", "")))
        if name is None or name.lower() == "none":
            return None
        module = policy
        for part in name.split("."):
            module = getattr(module, part, None)
            if module is None or not hasattr(module, "register_forward_pre_hook"):
                raise ValueError(f"lerobot:{self.path}: phi_module={name!r}: the policy has no "
                                 f"submodule {part!r} there (phi_module=none derives φ)")

        def keep(_module: Any, args: tuple) -> None:
            self._phi = args[0]

        module.register_forward_pre_hook(keep)
        return name

    def _take_phi(self) -> np.ndarray | None:
        """φ of the last inference: the hooked input, batch item 0, averaged over every axis but
        the last (None without a hook; a ``ChunkError`` if the hook did not run)."""
        if self.phi_module is None:
            return None
        x, self._phi = self._phi, None
        if x is None:
            raise ChunkError("malformed", f"phi_module={self.phi_module!r} did not run during "
                                          f"inference: name a module the policy calls")
        x = x.detach().float().cpu().numpy()
        x = x[0] if x.ndim > 1 else x
        return x.reshape(-1, x.shape[-1]).mean(axis=0)

    def reset(self) -> None:
        """Empty the policy's action queue (and reset stateful processors)."""
        self.target.reset()
        for proc in (self.preprocessor, self.postprocessor):
            fn = getattr(proc, "reset", None)
            if callable(fn):
                fn()

    def infer(self, obs: dict) -> Any:
        import torch

        batch = self.preprocessor(lerobot_observation(obs, self.wanted))
        with torch.no_grad(), contextlib.redirect_stdout(sys.stderr):
            chunk = self.target.predict_action_chunk(batch)
            if chunk.ndim == 2:
                chunk = chunk[None]
            actions = torch.stack([self.postprocessor(chunk[:, i]) for i in
                                   range(chunk.shape[1])], dim=1)
        out = chunk_from_actions(actions.detach().cpu().numpy(), obs, self.action_dt)
        phi = self._take_phi()
        if phi is not None:
            out["phi"] = phi
        return out


def _image_size(policy: Any, wanted: set[str] | None) -> int | None:
    """The square image size (px) the policy was trained on, when its image features agree."""
    feats = getattr(getattr(policy, "config", None), "input_features", None) or {}
    sizes = set()
    for key in wanted or ():
        if key.startswith("observation.images."):
            shape = tuple(getattr(feats[key], "shape", ()) or ())
            if len(shape) == 3 and shape[1] == shape[2]:
                sizes.add(int(shape[1]))
    return sizes.pop() if len(sizes) == 1 else None
