"""The global-policy interface: what the user's visuomotor policy sees and returns, the adapters
that make common shapes work without edits, discovery of a policy in a plug-in file, and the
validation that ``fp-adapter wrap`` runs on one observation before anything moves.

**Observation** (a dict, the tasks' observation dict; times in s on the episode clock):
``t`` (time of the state), ``tcp_pose`` ``[x, y, z, qw, qx, qy, qz]`` (m, world),
``tcp_twist`` ``[v, w]`` (m/s, rad/s, world axes), ``wrench`` ``[f, m]`` (N, N*m, robot on
environment, about the TCP, world axes, gravity-compensated), ``gripper`` (m; 0 for a rigid tool),
``images``: camera name -> ``{"rgb": uint8 HxWx3, "depth": float32 HxW m or None, "t": s,
"K": 3x3 px, "pose": camera in world (OpenCV axes)}`` (the latest frame, 15 Hz), and ``meta``.

**Output**: an action chunk of *absolute* TCP poses with time stamps, in any of these forms:

* an :class:`~fp_adapter.runtime.action_chunk.ActionChunk` (``t`` absolute, ``t_obs = obs["t"]``);
* a dict with ``"poses"`` (or ``"actions"``) (N, 7) or (N, 8) (8th column: gripper), and the
  times as ``"t"`` (absolute, s), ``"t_rel"`` (s after ``obs["t"]``) or ``"dt"`` (s between
  waypoints, the first due at ``obs["t"]``); optional ``"gripper"`` (N,) and ``"phi"``;
* an array (N, 7) / (N, 8) (or (1, N, 7|8), torch tensors too): waypoints ``action_dt`` s apart,
  the first due at ``obs["t"]`` (``action_dt``: the policy's attribute of that name, else
  :data:`DEFAULT_ACTION_DT`);
* a tuple ``(chunk, phi)`` of one of the above and the global feature.

The global feature phi (1-D, finite) conditions the local force policy; where a policy gives
none, :func:`derive_phi` derives one (the chunk's motion relative to the TCP and a coarse global
image).

**Shapes** (:func:`policy_shape`): ``native`` (``reset()`` + ``__call__(obs)``), ``lerobot``
(``reset``, ``select_action(batch)``, ``predict_action_chunk(batch)``: a LeRobot policy whose
actions are absolute TCP poses [+ gripper]), ``infer`` (``infer(obs) -> dict``: an openpi / RISE-2
style remote client), ``callable`` (a plain function of ``obs``). Optional attributes the runner
honours: ``image_size`` (px, square renders), ``cameras`` (names to render), ``action_dt`` (s),
``train_seeds`` (the layout seeds of its training demonstrations: evaluations warn when theirs
overlap).
"""

from __future__ import annotations

import inspect
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from fp_adapter.plugins.manager import PluginError, plugin_source, registrations
from fp_adapter.runtime.action_chunk import ActionChunk, ChunkError, resample_to_grid, validate_chunk
from fp_adapter.runtime.policies import Observation
from fp_adapter.spatial import quat_to_matrix

__all__ = [
    "PolicyContext",
    "GlobalPolicyAdapter",
    "NativeAdapter",
    "CallableAdapter",
    "LeRobotAdapter",
    "InferClientAdapter",
    "Candidate",
    "DEFAULT_ACTION_DT",
    "DERIVED_PHI_DIM",
    "policy_shape",
    "adapt",
    "observation_dict",
    "lerobot_batch",
    "to_action_chunk",
    "derive_phi",
    "find_candidates",
    "hook_candidate",
    "select_candidate",
    "validate_policy",
    "register_module_policies",
]

DEFAULT_ACTION_DT = 0.1  # s between waypoints of an array output without times
_PHI_SAMPLES = 8  # chunk samples in a derived phi
_PHI_POOL = 4  # image pooled to 4x4 per channel in a derived phi
DERIVED_PHI_DIM = _PHI_SAMPLES * 6 + _PHI_POOL * _PHI_POOL * 3


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory (hook ``fp_register_global_policies``) is given.

    ``task`` / ``backend``: names; ``options``: ``--option key=value`` pairs (strings);
    ``privileged_at(t)``: the simulator's privileged task state (object poses, ...) at episode
    time ``t`` (s), or None outside simulation (a privileged stand-in needs it);
    ``plugin_path``: the plug-in file (to resolve relative paths), or None; ``seed``: the base seed.
    """

    task: str
    backend: str
    options: Mapping[str, str] = field(default_factory=dict)
    privileged_at: Callable[[float], dict] | None = None
    plugin_path: Path | None = None
    seed: int = 0


# -- observations -------------------------------------------------------------------------------
def observation_dict(obs: Observation) -> dict:
    """The policy's observation dict for a scheduler :class:`Observation`: ``obs.extra`` (the
    sensors' dict, when it is one) with the state fields taken from ``obs`` itself."""
    d: dict[str, Any] = dict(obs.extra) if isinstance(obs.extra, Mapping) else {}
    d["t"] = float(obs.t)
    d["tcp_pose"] = np.asarray(obs.tcp_pose, float).copy()
    d["tcp_twist"] = np.asarray(obs.tcp_twist, float).copy()
    d["wrench"] = np.asarray(obs.wrench, float).copy()
    d.setdefault("gripper", 0.0)
    d.setdefault("images", {})
    d.setdefault("meta", {})
    return d


def lerobot_batch(obs: Mapping[str, Any]) -> dict:
    """A LeRobot-style batch of one: ``observation.state`` (1, 8) float32 = tcp pose + gripper,
    ``observation.wrench`` (1, 6), ``observation.images.<camera>`` (1, 3, H, W) float32 in [0, 1],
    and ``task`` ([task name]). Torch tensors when torch is importable, numpy arrays otherwise."""
    state = np.concatenate([np.asarray(obs["tcp_pose"], np.float32),
                            [np.float32(obs.get("gripper", 0.0))]])[None]
    batch: dict[str, Any] = {"observation.state": state,
                             "observation.wrench": np.asarray(obs["wrench"], np.float32)[None]}
    for cam, frame in (obs.get("images") or {}).items():
        rgb = np.asarray(frame["rgb"])
        batch[f"observation.images.{cam}"] = (rgb.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        torch = None
    if torch is not None:
        batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    batch["task"] = [str((obs.get("meta") or {}).get("task", ""))]
    return batch


# -- outputs ------------------------------------------------------------------------------------
def _to_numpy(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    try:
        return np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ChunkError("malformed", f"{name} is not numeric ({type(x).__name__})") from exc


def _pose_columns(a: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.shape[1] not in (7, 8) or a.shape[0] < 1:
        raise ChunkError("malformed", f"{name} has shape {tuple(a.shape)}: expected (N, 7) "
                                      f"[x, y, z, qw, qx, qy, qz] or (N, 8) with the gripper")
    return a[:, :7], (a[:, 7] if a.shape[1] == 8 else None)


def to_action_chunk(out: Any, t_obs: float, action_dt: float = DEFAULT_ACTION_DT) -> ActionChunk:
    """Convert a policy output (module docstring) for the observation at ``t_obs`` (s) into an
    :class:`ActionChunk`; raises :class:`ChunkError` naming what is malformed. Finite values,
    times and quaternions are checked later by
    :func:`fp_adapter.runtime.action_chunk.validate_chunk`."""
    phi = None
    if (isinstance(out, tuple) and len(out) == 2
            and (isinstance(out[0], (ActionChunk, Mapping)) or np.ndim(_maybe_np(out[0])) >= 2)):
        out, phi = out
        phi = _to_numpy(phi, "phi").reshape(-1)
    if isinstance(out, ActionChunk):
        return out if phi is None else replace(out, phi=phi)
    if out is None:
        raise ChunkError("malformed", "the policy returned None instead of an action chunk")
    if isinstance(out, Mapping):
        key = next((k for k in ("poses", "actions", "action") if k in out), None)
        if key is None:
            raise ChunkError("malformed", f"dict output without 'poses' or 'actions' (keys: "
                                          f"{sorted(map(str, out))})")
        poses, grip = _pose_columns(_to_numpy(out[key], key), key)
        n = poses.shape[0]
        if "t" in out:
            t = _to_numpy(out["t"], "t").reshape(-1)
        elif "t_rel" in out:
            t = t_obs + _to_numpy(out["t_rel"], "t_rel").reshape(-1)
        else:
            dt = float(_to_numpy(out.get("dt", action_dt), "dt").reshape(-1)[0])
            if not (math.isfinite(dt) and dt > 0):
                raise ChunkError("malformed", f"dt = {dt} s must be finite and > 0")
            t = t_obs + dt * np.arange(n)
        if t.shape != (n,):
            raise ChunkError("malformed", f"{t.shape[0]} times for {n} poses")
        if "gripper" in out and out["gripper"] is not None:
            grip = _to_numpy(out["gripper"], "gripper").reshape(-1)
        if phi is None and out.get("phi") is not None:
            phi = _to_numpy(out["phi"], "phi").reshape(-1)
        return ActionChunk(t=t, poses=poses, t_obs=t_obs, gripper=grip, phi=phi)
    poses, grip = _pose_columns(_to_numpy(out, "output"), "output")
    t = t_obs + action_dt * np.arange(poses.shape[0])
    return ActionChunk(t=t, poses=poses, t_obs=t_obs, gripper=grip, phi=phi)


def _maybe_np(x: Any) -> Any:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else x


def derive_phi(obs: Mapping[str, Any], chunk: ActionChunk) -> np.ndarray:
    """A global feature for a policy that gives none (:data:`DERIVED_PHI_DIM` values): the
    chunk's motion relative to the current TCP at 8 evenly spaced times of its span (position
    offsets in m and rotation vectors in rad, world axes) and the global camera image (or the
    first camera's) average-pooled to 4x4 per channel, in [0, 1] (zeros without an image)."""
    from fp_adapter.runtime.action_chunk import matrices_to_rotvecs
    from fp_adapter.spatial import unit_quats_to_matrices

    p0 = np.asarray(obs["tcp_pose"], float)
    t = np.asarray(chunk.t, float)
    poses = np.asarray(chunk.poses, float)
    ts = np.linspace(t[0], t[-1], _PHI_SAMPLES) if t.shape[0] > 1 else np.full(_PHI_SAMPLES, t[0])
    idx = np.clip(np.searchsorted(t, ts), 0, t.shape[0] - 1)
    pos = poses[idx, :3] - p0[:3]
    qn = np.linalg.norm(poses[idx, 3:], axis=1, keepdims=True)
    if not np.all(np.isfinite(qn)) or np.any(qn < 1e-6):
        raise ChunkError("malformed", "a quaternion of the chunk is zero or not finite")
    q = poses[idx, 3:] / qn
    R0 = quat_to_matrix(p0[3:] / np.linalg.norm(p0[3:]))
    rot = matrices_to_rotvecs(unit_quats_to_matrices(q) @ R0.T)
    img = np.zeros(_PHI_POOL * _PHI_POOL * 3)
    images = obs.get("images") or {}
    frame = images.get("global") or next(iter(images.values()), None)
    if frame is not None:
        rgb = np.asarray(frame["rgb"], float) / 255.0
        h, w = rgb.shape[0] // _PHI_POOL * _PHI_POOL, rgb.shape[1] // _PHI_POOL * _PHI_POOL
        if h and w:
            img = rgb[:h, :w].reshape(_PHI_POOL, h // _PHI_POOL, _PHI_POOL, w // _PHI_POOL, 3)
            img = img.mean(axis=(1, 3)).reshape(-1)
    return np.concatenate([pos.reshape(-1), rot.reshape(-1), img])


# -- adapters -----------------------------------------------------------------------------------
class GlobalPolicyAdapter:
    """Wraps a user policy as the scheduler's ``GlobalPolicy``: ``reset()`` and
    ``__call__(Observation) -> ActionChunk`` (with ``t_obs = obs.t`` and a phi). ``label`` names
    the policy in messages; ``call_name`` the user method that inference calls.
    ``always_derive_phi``: replace the policy's own phi by :func:`derive_phi` (set when the local
    force policy was trained on derived phi, which any global policy can supply)."""

    shape = "native"
    call_name = "__call__"
    always_derive_phi = False

    def __init__(self, target: Any, label: str = "policy") -> None:
        self.target = target
        self.label = label
        self.action_dt = float(getattr(target, "action_dt", DEFAULT_ACTION_DT))
        self.image_size = getattr(target, "image_size", None)
        self.cameras = getattr(target, "cameras", None)
        self.train_seeds = getattr(target, "train_seeds", None)
        self.phi_derived = False
        self.first_chunk: ActionChunk | None = None

    def reset(self) -> None:
        """Forget the episode (calls the target's ``reset()`` when it has one)."""
        fn = getattr(self.target, "reset", None)
        if callable(fn):
            fn()

    def infer(self, obs: dict) -> Any:
        """One inference of the target on the observation dict."""
        return self.target(obs)

    def __call__(self, obs: Observation) -> ActionChunk:
        d = observation_dict(obs)
        chunk = to_action_chunk(self.infer(d), float(obs.t), self.action_dt)
        if chunk.phi is None or self.always_derive_phi:
            self.phi_derived = True
            chunk = replace(chunk, phi=derive_phi(d, chunk))
        return chunk


class NativeAdapter(GlobalPolicyAdapter):
    """An object with ``reset()`` and ``__call__(obs)``."""

    shape = "native"


class CallableAdapter(GlobalPolicyAdapter):
    """A plain callable ``f(obs)``; ``reset()`` does nothing unless the callable has one."""

    shape = "callable"


class LeRobotAdapter(GlobalPolicyAdapter):
    """A LeRobot-style policy (``reset``, ``select_action``, ``predict_action_chunk``) whose
    actions are absolute TCP poses [+ gripper]. ``predict_action_chunk(batch)`` is used when
    present; otherwise ``select_action`` is called ``config.n_action_steps`` times (LeRobot pops
    one action of its queued chunk per call)."""

    shape = "lerobot"

    def __init__(self, target: Any, label: str = "policy") -> None:
        super().__init__(target, label)
        self.call_name = ("predict_action_chunk" if callable(
            getattr(target, "predict_action_chunk", None)) else "select_action")
        steps = getattr(getattr(target, "config", None), "n_action_steps", 1)
        self.steps = int(steps) if isinstance(steps, int) and steps >= 1 else 1

    def infer(self, obs: dict) -> Any:
        batch = lerobot_batch(obs)
        device = _device_of(self.target)
        if device is not None:
            batch = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
        if self.call_name == "predict_action_chunk":
            return _to_numpy(self.target.predict_action_chunk(batch), "predict_action_chunk")
        rows = [_to_numpy(self.target.select_action(batch), "select_action").reshape(-1)
                for _ in range(self.steps)]
        return np.stack(rows)


class InferClientAdapter(GlobalPolicyAdapter):
    """A remote-policy client with ``infer(obs) -> dict`` (openpi / RISE-2 style); the reply has
    ``"actions"`` (or ``"poses"``) and optionally ``"t"`` / ``"t_rel"`` / ``"dt"``, ``"phi"``."""

    shape = "infer"
    call_name = "infer"

    def infer(self, obs: dict) -> Any:
        reply = self.target.infer(obs)
        if not isinstance(reply, Mapping):
            raise ChunkError("malformed", f"infer() returned {type(reply).__name__}, expected a "
                                          f"dict with 'actions'")
        return reply


def _device_of(target: Any):
    params = getattr(target, "parameters", None)
    if not callable(params):
        return None
    try:
        return next(iter(params())).device
    except (StopIteration, TypeError, AttributeError):
        return None


_ADAPTERS = {"native": NativeAdapter, "callable": CallableAdapter, "lerobot": LeRobotAdapter,
             "infer": InferClientAdapter}


def _takes_obs(obj: Any) -> bool:
    """Whether calling ``obj`` takes exactly one required argument, named ``obs`` or
    ``observation`` (how a plain function of the observation is told from other callables)."""
    try:
        params = list(inspect.signature(obj).parameters.values())
    except (TypeError, ValueError):
        return False
    required = [p for p in params if p.default is p.empty
                and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return len(required) == 1 and required[0].name in ("obs", "observation")


def policy_shape(obj: Any) -> str | None:
    """The supported shape of ``obj`` (``lerobot``, ``infer``, ``native``, ``callable``) or None.
    Classes and modules are never policies (instantiate the class); a callable without
    ``reset()`` counts only when its one required argument is named ``obs`` (or
    ``observation``), so helper functions and decorators are not mistaken for policies."""
    if obj is None or isinstance(obj, (type, ModuleType)):
        return None
    if inspect.isfunction(obj) or inspect.ismethod(obj) or inspect.isbuiltin(obj):
        return "callable" if _takes_obs(obj) else None
    if callable(getattr(obj, "select_action", None)) or callable(
            getattr(obj, "predict_action_chunk", None)):
        return "lerobot"
    if callable(getattr(obj, "infer", None)):
        return "infer"
    if callable(obj):
        if callable(getattr(obj, "reset", None)):
            return "native"
        return "callable" if _takes_obs(obj) else None
    return None


def adapt(obj: Any, label: str = "policy") -> GlobalPolicyAdapter:
    """The adapter for ``obj`` (already an adapter: returned as it is); a ``ValueError`` when
    the shape is not supported."""
    if isinstance(obj, GlobalPolicyAdapter):
        return obj
    shape = policy_shape(obj)
    if shape is None:
        raise ValueError(f"{label}: {type(obj).__name__} is not a supported policy shape (an "
                         f"object with reset() and __call__(obs), a LeRobot-style policy, an "
                         f"infer(obs) client, or a function of obs)")
    return _ADAPTERS[shape](obj, label)


# -- discovery in a plug-in file ----------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    """A policy found in a plug-in: ``name``, ``kind`` (``hook`` or ``object``), ``label`` for
    messages (names the hook or attribute), the ``source`` file, whether it is ``privileged``, and
    ``build(context) -> GlobalPolicyAdapter``."""

    name: str
    kind: str
    label: str
    source: str
    privileged: bool
    description: str
    build: Callable[[PolicyContext], GlobalPolicyAdapter]

    def describe(self) -> str:
        """``name (label)``, for listings in messages."""
        return f"{self.name} ({self.label})"


def hook_candidate(reg) -> Candidate:
    """The candidate of a policy registered through ``fp_register_global_policies``."""
    label = f"{reg.hook}: policy {reg.name!r}"

    def build(ctx: PolicyContext) -> GlobalPolicyAdapter:
        try:
            obj = reg.factory(ctx)
        except PluginError:
            raise
        except Exception as exc:
            raise PluginError(reg.source, label, f"factory raised {type(exc).__name__}: "
                                                 f"{exc}") from exc
        try:
            return adapt(obj, label)
        except ValueError as exc:
            raise PluginError(reg.source, label, f"factory returned {type(obj).__name__}, not a "
                                                 f"supported policy shape") from exc

    return Candidate(reg.name, "hook", label, reg.source, bool(reg.extra.get("privileged")),
                     reg.description, build)


def _object_candidate(attr: str, obj: Any, source: str) -> Candidate:
    shape = policy_shape(obj)
    label = f"object {attr!r} ({shape})"
    adapter = _ADAPTERS[shape](obj, label)
    doc = (inspect.getdoc(obj) or "").strip().splitlines() if inspect.isfunction(obj) else []
    return Candidate(attr, "object", label, source, bool(getattr(obj, "privileged", False)),
                     doc[0] if doc else "", lambda ctx: adapter)


def find_candidates(module: ModuleType, pm=None, plugin_name: str | None = None) -> list[Candidate]:
    """The policies of a plug-in module: what its own ``fp_register_global_policies``
    implementation registers (when ``pm`` has it registered as ``plugin_name``), else its public
    module-level objects of a supported shape (functions only when defined in the module and
    taking ``obs``)."""
    source = str(getattr(module, "__file__", module.__name__))
    if pm is not None and plugin_name is not None:
        source = plugin_source(pm, plugin_name)
        regs = registrations("global_policies", pm, plugin=plugin_name)
        if regs:
            return [hook_candidate(r) for r in regs.values()]
    out = []
    for attr, obj in vars(module).items():
        if attr.startswith("_") or policy_shape(obj) is None:
            continue
        if inspect.isfunction(obj) and obj.__module__ != module.__name__:
            continue
        out.append(_object_candidate(attr, obj, source))
    return out


def select_candidate(cands: list[Candidate], wanted: str | None, source: str) -> Candidate:
    """The one candidate to run: the one named ``wanted``, or the only one; otherwise a
    :class:`PluginError` listing them."""
    hook = "fp_register_global_policies"
    if wanted is not None:
        for c in cands:
            if c.name == wanted:
                return c
        have = ", ".join(c.describe() for c in cands) or "none"
        raise PluginError(source, hook, f"no policy named {wanted!r} (found: {have})")
    if not cands:
        raise PluginError(source, hook, "no global policy found: implement the hook "
                                        "fp_register_global_policies, or define one object with "
                                        "reset() and __call__(obs), a LeRobot-style policy, an "
                                        "infer(obs) client, or a function of obs")
    if len(cands) > 1:
        raise PluginError(source, hook, f"{len(cands)} candidate policies: "
                                        f"{', '.join(c.describe() for c in cands)}; keep one or "
                                        f"choose with --policy NAME")
    return cands[0]


def register_module_policies(module: ModuleType, register, name: str | None = None) -> None:
    """Register the single object-shaped policy of ``module`` through ``register`` (what the
    package written by ``fp-adapter wrap --save-plugin`` does); ``name`` defaults to the
    attribute name."""
    cands = find_candidates(module)
    cand = select_candidate(cands, None, str(getattr(module, "__file__", module.__name__)))
    obj = getattr(module, cand.name)
    register(name or cand.name, lambda ctx: obj, description=cand.description,
             privileged=bool(getattr(obj, "privileged", False)))


# -- validation ---------------------------------------------------------------------------------
def _first_call(adapter: GlobalPolicyAdapter, obs: Observation,
                deadline_s: float) -> tuple[bool, Any, BaseException | None, float]:
    """Run ``adapter(obs)`` in a daemon thread and wait for it at most ``deadline_s`` (s).
    Returns ``(finished, chunk, error, elapsed_s)``. A call still running at the deadline is
    abandoned: Python cannot stop a thread, so it runs on in the background (a daemon: it never
    keeps the process alive) and its result is ignored."""
    box: dict[str, Any] = {}

    def run() -> None:
        t0 = time.perf_counter()
        try:
            box["chunk"] = adapter(obs)
        except BaseException as exc:  # noqa: BLE001 - reported by the caller
            box["error"] = exc
        box["elapsed"] = time.perf_counter() - t0

    th = threading.Thread(target=run, name="fp-validate-first-inference", daemon=True)
    t0 = time.perf_counter()
    th.start()
    th.join(deadline_s)
    if "elapsed" not in box:
        return False, None, None, time.perf_counter() - t0
    return True, box.get("chunk"), box.get("error"), float(box["elapsed"])


def validate_policy(adapter: GlobalPolicyAdapter, obs: Observation, source: str,
                    deadline_s: float = 1.0,
                    workspace: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
                    dt_exec: float = 0.02) -> dict:
    """Reset the policy and run one inference on ``obs``: it must finish within ``deadline_s``
    (s) and return a chunk with finite values, unit quaternions, strictly increasing time stamps
    ending after ``obs.t``, positions inside ``workspace`` (m, world), and a finite phi. Raises
    :class:`PluginError` naming ``source``, the policy and the problem; returns a summary
    (waypoints, horizon_s, inference_s, phi_dim, phi_derived); the checked chunk (with its phi)
    is kept as ``adapter.first_chunk``.

    The inference runs in a daemon thread that is abandoned at the deadline (a hung policy
    cannot hang the caller; the error says so). A finished call's output is checked before its
    duration, so an output that is both late and malformed is reported as malformed."""
    label = adapter.label
    try:
        adapter.reset()
    except Exception as exc:
        raise PluginError(source, label, f"reset() raised {type(exc).__name__}: {exc}") from exc
    done, chunk, error, elapsed = _first_call(adapter, obs, deadline_s)
    if not done:
        raise PluginError(source, label, f"first inference did not finish within the validation "
                                         f"deadline of {deadline_s:.2f} s (--deadline): abandoned "
                                         f"it (its thread cannot be stopped and is left running "
                                         f"in the background)")
    if isinstance(error, ChunkError):
        raise PluginError(source, label, f"{adapter.call_name}() output: {error}") from error
    if isinstance(error, Exception):
        raise PluginError(source, label, f"{adapter.call_name}() raised {type(error).__name__}: "
                                         f"{error}") from error
    if error is not None:  # KeyboardInterrupt, SystemExit raised inside the policy
        raise error
    try:
        ch = validate_chunk(chunk, workspace=workspace)
        if ch.t_obs > obs.t + 1e-6:
            raise ChunkError("malformed", f"t_obs {ch.t_obs:.4f} s is later than the observation "
                                          f"({obs.t:.4f} s)")
        resample_to_grid(ch, dt_exec)
    except ChunkError as exc:
        raise PluginError(source, label, f"{adapter.call_name}() output: {exc}") from exc
    if elapsed > deadline_s:
        raise PluginError(source, label, f"first inference took {elapsed:.2f} s, more than the "
                                         f"validation deadline of {deadline_s:.2f} s (--deadline)")
    phi = ch.phi
    if phi is not None and phi.ndim != 1:
        raise PluginError(source, label, f"phi has shape {phi.shape}, expected a 1-D vector")
    adapter.first_chunk = ch
    return {"waypoints": int(ch.t.shape[0]), "horizon_s": round(float(ch.t[-1] - obs.t), 4),
            "inference_s": round(elapsed, 4), "phi_dim": 0 if phi is None else int(phi.shape[0]),
            "phi_derived": adapter.phi_derived}
