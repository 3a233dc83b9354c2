"""One description of a run and one builder for it, shared by every entry point (``fp-adapter
wrap``, the workers of ``fp-adapter eval``, ``train --global-policy``, model selection and the
examples), in the manner of LeRobot's config / ``make_policy`` pairing.

:class:`RunSpec` holds everything a run is made of: the task (and object ``variant``), the
backend, the method (:data:`fp_adapter.methods.RUN_METHODS`), the global policy (a plug-in file, an
installed policy's name or a name of :data:`REFERENCE_POLICIES`; ``policy_name`` picks one of
several in a file; ``options`` go to its factory), the local force policy checkpoint, the
injected latencies, the validation deadline, the router and its contact gate, controller-limit
overrides, a scripted push, video, the image size, the cap on simulated seconds, and how the
trials are spread (``trials``, ``seed``, ``workers``, ``executor``). Every option is checked once,
in :meth:`RunSpec.__post_init__`, with an error naming the option.

:func:`build_policy` makes the global policy of a spec; :func:`build_run` makes the whole
:class:`Run`: the global policy (paired with the local policy's phi source), the local policy,
the rollout configuration and the (not yet reset) simulated environment with its cameras, video
camera and push. :meth:`Run.validate` checks both policies on the first observation of the
spec's first seed (``deadline_s`` for the first inference).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fp_adapter.data.seeds import TEST_SEED_START
from fp_adapter.evaluation.rollout import (
    PrivilegedFeed,
    RolloutConfig,
    check_limit_overrides,
    first_observation,
    make_robot,
    resolve_task,
)
from fp_adapter.methods import RUN_METHODS
from fp_adapter.plugins.global_policy import (
    Candidate,
    PolicyContext,
    find_candidates,
    hook_candidate,
    select_candidate,
    validate_policy,
)
from fp_adapter.plugins.manager import (
    PluginError,
    load_plugin_file,
    make_plugin_manager,
    registrations,
)
from fp_adapter.runtime.disturbance import Disturbance
from fp_adapter.runtime.router import DEFAULT_ROUTER, router_config

__all__ = ["RunSpec", "Run", "build_run", "build_policy", "default_method", "REFERENCE_POLICIES",
           "EXECUTORS", "resolve_policy_file", "policy_label", "LOCAL_THREADS",
           "LocalPolicyMismatch", "load_local", "parse_options", "find_policy", "policy_cameras",
           "policy_image_size", "phi_source", "seed_sources", "validate_local", "pair_phi",
           "local_summary"]

REPO = Path(__file__).resolve().parents[2]
#: The reference global-policy plug-ins' folder: ``plugins/`` of the checkout, installed as the
#: package ``fp_adapter_plugins`` (the folder itself in an editable install).
_PLUGINS_SPEC = importlib.util.find_spec("fp_adapter_plugins")
PLUGINS_DIR = (Path(next(iter(_PLUGINS_SPEC.submodule_search_locations))) if _PLUGINS_SPEC
               else REPO / "plugins")
#: Names of the reference global-policy plug-ins shipped in ``plugins/``.
REFERENCE_POLICIES = {"scripted-privileged": PLUGINS_DIR / "scripted_global.py",
                      "vision-global": PLUGINS_DIR / "vision_global.py",
                      "vision-force-global": PLUGINS_DIR / "vision_force_global.py",
                      "foar-global": PLUGINS_DIR / "foar_global.py"}
EXECUTORS = ("local", "ray")
VIDEO_CAMERA = "video"
VIDEO_SIZE = (320, 240)  # px

#: Default torch intra-op threads of the local force policy: measured with a PyBullet rollout
#: running beside it (``fp-adapter bench local-policy --loaded``, docs/evaluation.md), one thread
#: keeps the 50 Hz step's p95 far below its 20 ms period where two collapse under load.
LOCAL_THREADS = 1


class LocalPolicyMismatch(ValueError):
    """The local force policy cannot run on what the global policy supplies (one line)."""


def default_method(local: str | None) -> str:
    """The method of a run that names none: ``force-policy`` with a local checkpoint, else
    ``global+scheduler``."""
    return "force-policy" if local is not None else "global+scheduler"


def _check_seconds(name: str, value: float | None, *, positive: bool = False) -> None:
    """``value`` (s) is None or finite and >= 0 (> 0 with ``positive``); else a ``ValueError``
    naming the option ``name``."""
    if value is None:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'} s, "
                         f"got {value!r}")


@dataclass(frozen=True)
class RunSpec:
    """One run: what to build (:func:`build_run`) and how to spread its trials (the CLI's help
    of ``wrap`` / ``eval`` describes each option).

    ``policy``: a plug-in file (``.py``), an installed policy's name or a name of
    :data:`REFERENCE_POLICIES`; ``policy_name``: which of several policies in a file;
    ``options``: ``KEY=VALUE`` strings for its factory. ``method``: None resolves to
    :func:`default_method`. ``local``: a local force policy checkpoint directory (method
    ``force-policy`` only). Trial ``k`` uses layout seed ``seed + k``. ``latency_s`` /
    ``local_latency_s``: injected inference latencies (s; None: measured). ``deadline_s``: the
    validation deadline of the first inference (s). ``image_size``: square renders (px; None:
    the policy's ``image_size``, else 128). ``max_seconds``: cap on simulated seconds per trial.
    ``disturbance``: keyword arguments of :class:`~fp_adapter.runtime.disturbance.Disturbance` (an
    external push on the arm), or None. ``demos``: demonstrations whose force band the evaluation
    reports. ``video``: an annotated mp4 per trial. ``threads``: torch intra-op threads per worker.
    ``router`` / ``contact_gate_n``: :func:`fp_adapter.runtime.router.router_config`.
    ``controller_limits``: overrides of the task's
    :class:`~fp_adapter.runtime.contact_limits.ContactLimits` fields, or None.
    """

    task: str = "push-and-flip"
    policy: str | None = None
    method: str | None = None
    backend: str = "pybullet"
    local: str | None = None
    trials: int = 1
    seed: int = TEST_SEED_START
    workers: int = 1
    executor: str = "local"
    variant: str = "default"
    options: dict = field(default_factory=dict)
    policy_name: str | None = None
    latency_s: float | None = None
    local_latency_s: float | None = None
    deadline_s: float = 1.0
    image_size: int | None = None
    max_seconds: float | None = None
    disturbance: dict | None = None
    demos: str | None = None
    video: bool = False
    threads: int = LOCAL_THREADS
    contact_gate_n: float | None = None
    router: str = DEFAULT_ROUTER
    controller_limits: dict | None = None

    def __post_init__(self) -> None:
        if self.policy is None:
            raise ValueError("give a policy FILE, or --policy NAME of an installed policy "
                             "(see `fp-adapter plugins`)")
        method = self.method or default_method(self.local)
        if method not in RUN_METHODS:
            raise ValueError(f"unknown method {method!r}; methods are {', '.join(RUN_METHODS)}")
        if (method == "force-policy") != (self.local is not None):
            raise ValueError("method force-policy needs --local CKPT (a local force policy "
                             "checkpoint)" if self.local is None else
                             f"--local is only used by method force-policy, not {method!r}")
        object.__setattr__(self, "method", method)
        router_config(self.router, self.contact_gate_n)  # raises for a bad router / gate
        if self.controller_limits is not None:
            check_limit_overrides(self.controller_limits)
        if self.executor not in EXECUTORS:
            raise ValueError(f"unknown executor {self.executor!r}; executors are "
                             f"{', '.join(EXECUTORS)}")
        if self.trials < 1 or self.workers < 1 or self.threads < 1:
            raise ValueError(f"trials, workers and threads must be >= 1, got {self.trials}, "
                             f"{self.workers}, {self.threads}")
        _check_seconds("--latency", self.latency_s)
        _check_seconds("--local-latency", self.local_latency_s)
        _check_seconds("--deadline", self.deadline_s, positive=True)
        _check_seconds("--max-seconds", self.max_seconds, positive=True)
        if self.image_size is not None and not 16 <= self.image_size <= 1024:
            raise ValueError(f"--image-size must be 16..1024 px, got {self.image_size!r}")
        if self.disturbance:
            Disturbance(**self.disturbance)  # raises naming the bad field
        if self.executor == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise RuntimeError("--executor ray needs Ray: pip install 'fp-adapter[ray]'"
                                   ) from None
        if self.local is not None and not Path(self.local).is_dir():
            raise FileNotFoundError(f"--local {self.local}: no such checkpoint directory")
        if self.demos is not None and not Path(self.demos).is_dir():
            raise FileNotFoundError(f"--demos {self.demos}: no such directory")

    def rollout_config(self, task: str, image_size: int = 128,
                       cameras: tuple[str, ...] | None = None) -> RolloutConfig:
        """The :class:`~fp_adapter.evaluation.rollout.RolloutConfig` of this run for the resolved task
        name ``task``, rendering ``image_size`` px ``cameras``; 50 Hz traces are kept."""
        return RolloutConfig(
            task=task, backend=self.backend, trials=self.trials, seed=self.seed,
            latency_s=self.latency_s, image_size=image_size, cameras=cameras,
            max_duration_s=self.max_seconds, method=self.method,
            local_latency_s=self.local_latency_s, variant=self.variant, trace=True,
            contact_gate_n=self.contact_gate_n, router=self.router,
            controller_limits=self.controller_limits)


def resolve_policy_file(policy: str) -> tuple[str | None, str | None]:
    """``(file, installed_name)`` for the ``--policy`` value: a ``.py`` path (its loader says
    when it does not exist), a reference plug-in's name (its file), a policy spec
    (``ws://HOST:PORT``, ``lerobot:PATH``: :mod:`fp_adapter.serving.policy_specs`), or else an installed
    policy's name."""
    from fp_adapter.serving.policy_specs import is_policy_spec

    if is_policy_spec(policy):
        return None, policy
    p = Path(policy).expanduser()
    if p.suffix == ".py":
        return str(p), None
    if policy in REFERENCE_POLICIES:
        return str(REFERENCE_POLICIES[policy]), policy
    return None, policy


def policy_label(policy: str, policy_name: str | None = None) -> str:
    """The name a result is filed under for the ``--policy`` value: a reference plug-in's name
    (also when given as its file), an installed policy's name, or the plug-in file's stem (with
    ``-<policy_name>`` when one of several policies in it was chosen), so that two different
    files never share result names; a policy spec's
    :func:`fp_adapter.serving.policy_specs.spec_label`."""
    from fp_adapter.serving.policy_specs import is_policy_spec, spec_label

    if is_policy_spec(policy):
        return spec_label(policy)
    p = Path(policy).expanduser()
    if p.suffix != ".py":
        return policy
    for name, ref in REFERENCE_POLICIES.items():
        if p.resolve() == ref.resolve() and policy_name in (None, name):
            return name
    return p.stem if policy_name is None else f"{p.stem}-{policy_name}"


# -- the parts of a run ------------------------------------------------------------------------
def load_local(path: str, threads: int | None = LOCAL_THREADS):
    """The local force policy of the checkpoint directory ``path``
    (:class:`~fp_adapter.learning.local_inference.LocalForcePolicy`, ``threads`` intra-op threads:
    :data:`LOCAL_THREADS` keeps its latency flat when other processes share the cores) and the
    checkpoint's config."""
    from fp_adapter.learning.local_checkpoint import load_checkpoint
    from fp_adapter.learning.local_inference import LocalForcePolicy

    net, cfg = load_checkpoint(path)
    camera = str(cfg["features"].get("camera", "wrist"))
    return LocalForcePolicy(net, camera=camera, threads=threads), cfg


def parse_options(pairs: tuple[str, ...] | list[str], flag: str = "--option") -> dict[str, str]:
    """``["k=v", ...]`` -> ``{"k": "v"}``; a pair without ``=`` is a ``ValueError`` naming the
    command-line ``flag`` it came from."""
    out: dict[str, str] = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
        out[key.strip()] = value
    return out


def find_policy(file: str | None, policy: str | None, pm) -> tuple[Candidate, Any, Any]:
    """The policy to run: from ``file`` (a plug-in file) or, without a file, the installed
    policy named ``policy``, or a policy spec (``ws://HOST:PORT``, ``lerobot:PATH``:
    :mod:`fp_adapter.serving.policy_specs`) given as either. Returns the candidate, the module (or None)
    and its PluginInfo."""
    from fp_adapter.serving.policy_specs import is_policy_spec, spec_candidate

    for spec in (file, policy):
        if is_policy_spec(spec):
            return spec_candidate(spec), None, None
    if file is not None:
        module, info = load_plugin_file(pm, file)
        cands = find_candidates(module, pm, info.name)
        return select_candidate(cands, policy, info.source), module, info
    if policy is None:
        raise ValueError("give a policy FILE, or --policy NAME of an installed policy "
                         "(see `fp-adapter plugins`)")
    regs = registrations("global_policies", pm)
    if policy not in regs:
        raise ValueError(f"no installed policy named {policy!r}; installed: "
                         f"{', '.join(sorted(regs)) or 'none'}")
    return hook_candidate(regs[policy]), None, None


def policy_cameras(adapter, source: str, label: str) -> tuple[str, ...] | None:
    """The camera names the policy asks for (its ``cameras`` attribute), or None: all."""
    cams = adapter.cameras
    if cams is None:
        return None
    if isinstance(cams, str) or not all(isinstance(c, str) for c in cams):
        raise PluginError(source, label, f"attribute cameras must be a tuple of camera names, got "
                                         f"{cams!r}")
    return tuple(cams)


def policy_image_size(image_size: int | None, adapter, source: str, label: str) -> int:
    """The square render size (px): ``image_size`` when given, else the policy's
    ``image_size`` attribute (checked: an int in 16..1024), else 128."""
    if image_size is not None:
        return int(image_size)
    size = adapter.image_size
    if size is None:
        return 128
    if not isinstance(size, int) or not 16 <= size <= 1024:
        raise PluginError(source, label, f"attribute image_size must be an int in 16..1024 px, "
                                         f"got {size!r}")
    return size


def phi_source(adapter: Any, policy: str) -> str:
    """Where the phi fed to the local policy really comes from: ``derived``
    (:func:`~fp_adapter.plugins.global_policy.derive_phi`) or the global policy ``policy`` itself."""
    return "derived" if adapter.phi_derived else policy


def seed_sources(adapter: Any, policy: str, local_path: str | None,
                 local_cfg: dict | None) -> dict[str, list[int] | None]:
    """The trained components of a run and the layout seeds of their training demonstrations
    (None: not recorded), for :func:`fp_adapter.data.seeds.overlap_warning`: the local checkpoint
    (``training.demo_seeds`` in its config) and the global policy when it says it was trained
    (its ``train_seeds`` attribute: a list, or None for a checkpoint that records none). A global
    policy without the attribute is not assumed to be trained on these tasks' demos."""
    out: dict[str, list[int] | None] = {}
    if local_cfg is not None:
        seeds = local_cfg.get("training", {}).get("demo_seeds")
        out[f"local policy {local_path}"] = None if seeds is None else [int(x) for x in seeds]
    target = getattr(adapter, "target", None)
    if target is not None and hasattr(target, "train_seeds"):
        seeds = target.train_seeds
        out[f"global policy {policy}"] = None if seeds is None else [int(x) for x in seeds]
    return out


def validate_local(local: Any, adapter: Any, obs: Any, path: str | None, local_cfg: dict | None,
                   config: Any, policy: str) -> dict:
    """Run the local policy once on the validation observation ``obs`` with the phi the global
    policy gave in its first chunk (``adapter.first_chunk``, after :func:`pair_phi`), and check
    its output as the scheduler will (:func:`fp_adapter.runtime.policies.validate_local_action`, its
    motion chunk inside the workspace of the scheduler ``config``). Raises
    :class:`LocalPolicyMismatch` (one line: what the checkpoint needs, what the policy gave, what
    to do); returns ``{"phi_dim", "inference_s"}``. The local policy is reset afterwards."""
    import dataclasses
    import time

    import numpy as np

    from fp_adapter.runtime.action_chunk import ChunkError, validate_chunk
    from fp_adapter.runtime.policies import validate_local_action

    chunk = adapter.first_chunk
    phi = None if chunk is None or chunk.phi is None else np.asarray(chunk.phi).reshape(-1)
    got = "no phi" if phi is None else (f"{phi.shape[0]} values of "
                                        f"{'derived phi' if adapter.phi_derived else 'its own phi'}")
    need = getattr(getattr(local, "cfg", None), "phi_dim", None)
    trained_on = _phi_name((local_cfg or {}).get("phi", {})) or "unknown"
    fix = ("train a local policy on this policy's phi (`fp-adapter train DEMOS --out CKPT "
           "--global-policy FILE`) or on derived phi (`fp-adapter train DEMOS --out CKPT`, which "
           "any global policy can supply)")
    if need is not None and phi is not None and phi.shape[0] != need:
        raise LocalPolicyMismatch(
            f"local policy {path} needs phi of {need} values (trained on {trained_on} phi) but "
            f"global policy {policy} gives {got}: {fix}")
    local.reset()
    t0 = time.perf_counter()
    try:
        act = local(dataclasses.replace(obs, phi=phi))
        validate_local_action(act, np.asarray(config.max_wrench, float))
        validate_chunk(act.motion, workspace=config.workspace)
    except ChunkError as exc:
        raise LocalPolicyMismatch(f"local policy {path} with global policy {policy} ({got}): "
                                  f"invalid output on the first observation: {exc}") from exc
    except Exception as exc:
        raise LocalPolicyMismatch(
            f"local policy {path} (trained on {trained_on} phi) fails with global policy {policy} "
            f"({got}): {type(exc).__name__}: {' '.join(str(exc).split())}; {fix}") from exc
    finally:
        local.reset()
    return {"phi_dim": None if phi is None else int(phi.shape[0]),
            "inference_s": round(time.perf_counter() - t0, 4)}


def pair_phi(adapter: Any, local_cfg: dict) -> None:
    """Give the local policy the phi it was trained on: a checkpoint trained on derived phi
    (``phi.source == "derived"``) gets :func:`~fp_adapter.plugins.global_policy.derive_phi` of every
    global chunk, whatever phi the global policy has of its own; one trained on a frozen
    policy's phi gets that policy's (the local policy checks the dimension)."""
    if local_cfg.get("phi", {}).get("source") == "derived":
        adapter.always_derive_phi = True


def local_summary(path: str, cfg: dict) -> dict:
    """What a result records of the local checkpoint at ``path``: its path, the label method it
    learned from, the backend of its training demos (when the checkpoint says) and its phi source
    (``derived``, or the label of the frozen global policy whose phi it was trained on)."""
    training = cfg.get("training", {})
    phi = cfg.get("phi", {})
    return {"local": str(path),
            "local_labels": cfg.get("features", {}).get("label_method"),
            "local_train_backend": training.get("demo_backend"),
            "local_phi": _phi_name(phi)}


def _phi_name(phi: dict) -> str | None:
    """``derived``, or the name of the frozen policy whose phi a checkpoint learned from (its
    config records the candidate's label, e.g. ``"...: vision-global (... policy 'x')"``)."""
    label = phi.get("policy")
    if not label:
        return phi.get("source")
    m = re.search(r"policy '([^']+)'", str(label))
    if m:
        return m.group(1)
    m = re.match(r"(?:wss?://|lerobot:)\S*?: (\S+)", str(label))  # a policy spec: its name
    return m.group(1) if m else Path(str(label).split(":")[0]).stem


# -- the run ------------------------------------------------------------------------------------
@dataclass
class Run:
    """A built run (:func:`build_run`): the global policy ``policy`` (its ``candidate``, found
    in ``plugin_info``'s file or among the installed policies), the ``local`` policy and its
    checkpoint config, the rollout ``config``, the ``robot`` trials run against (the registered
    ``sim`` robot, not yet started: the Robot protocol and its trial evaluator; closed by
    :meth:`close`) and the ``feed`` of privileged state. ``label``: the name
    results are filed under (:func:`policy_label`)."""

    spec: RunSpec
    task: str
    pm: Any
    candidate: Candidate
    module: Any
    plugin_info: Any
    feed: PrivilegedFeed
    context: PolicyContext
    policy: Any
    local: Any
    local_config: dict | None
    config: RolloutConfig
    robot: Any
    label: str

    def rebuild_policy(self, seed: int) -> None:
        """(Re)build the global policy with ``seed`` in its context, paired with the local
        policy's phi source, so that a trial does not depend on the trials before it."""
        self.policy = self.candidate.build(dataclasses.replace(self.context, seed=seed))
        if self.local_config is not None:
            pair_phi(self.policy, self.local_config)

    def validate(self) -> dict:
        """Reset the environment with the spec's seed and check the global policy on its first
        observation (within ``spec.deadline_s``; :func:`~fp_adapter.plugins.global_policy.
        validate_policy`) and the local policy on the same observation with the phi the global
        policy gave (:func:`validate_local`). Returns the validation report (the local policy's
        under ``local``); raises ``PluginError`` / :class:`LocalPolicyMismatch`."""
        robot = self.robot
        robot.start(self.spec.seed)  # resets the environment with the spec's seed
        self.feed.robot = robot
        try:
            c = self.config.scheduler
            obs0 = first_observation(robot)
            report = validate_policy(self.policy, obs0, self.candidate.source,
                                     self.spec.deadline_s, c.workspace, c.dt_exec)
            if self.local is not None:
                report["local"] = validate_local(self.local, self.policy, obs0, self.spec.local,
                                                 self.local_config, c, self.candidate.name)
        finally:
            self.feed.robot = None
        return report

    @property
    def local_info(self) -> dict:
        """What a result records of the local checkpoint (:func:`local_summary`), or {}."""
        if self.local_config is None:
            return {}
        return local_summary(str(self.spec.local), self.local_config)

    def close(self) -> None:
        self.robot.close()

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_policy(spec: RunSpec, pm=None, feed: PrivilegedFeed | None = None,
                 task: str | None = None) -> tuple[Candidate, Any, Any, PolicyContext, Any]:
    """The global policy of ``spec``: ``(candidate, module, plugin_info, context, adapter)``
    (``spec.policy`` names a file, an installed policy, or else a reference plug-in's file),
    built with ``spec.seed`` and ``spec.options``; ``feed`` gives it privileged state (None:
    none outside simulation); ``task``: the resolved task name (default: ``spec.task``)."""
    pm = pm if pm is not None else make_plugin_manager()
    file, installed = resolve_policy_file(spec.policy)  # type: ignore[arg-type]
    if installed is not None and installed in registrations("global_policies", pm):
        file = None  # an installed policy of this name wins over the reference plug-in's file
    cand, module, info = find_policy(file, spec.policy_name if file else installed, pm)
    plugin_path = Path(info.path) if info is not None and info.path else None
    ctx = PolicyContext(task or spec.task, spec.backend, dict(spec.options), feed, plugin_path,
                        spec.seed)
    return cand, module, info, ctx, cand.build(ctx)


def build_run(spec: RunSpec, pm=None) -> Run:
    """Make the run of ``spec`` (:class:`Run`): resolve the task and backend, build the global
    policy, load the local policy (``spec.threads`` intra-op threads) and pair the global
    policy's phi with it, choose the cameras (the policy's, plus the local policy's and, with
    ``spec.video``, the video camera) and the image size, and make the environment with the
    spec's object variant and push. Raises ``ValueError`` for an unknown task or backend and
    the policy's or the checkpoint's own errors; nothing is left open on an error."""
    pm = pm if pm is not None else make_plugin_manager()
    task = resolve_task(spec.task, pm)
    backends = registrations("backends", pm)
    if spec.backend not in backends:
        raise ValueError(f"unknown backend {spec.backend!r}; backends are "
                         f"{', '.join(sorted(backends))}")
    feed = PrivilegedFeed()
    cand, module, info, ctx, adapter = build_policy(spec, pm, feed, task)
    local, local_cfg = (None, None) if spec.local is None else load_local(spec.local,
                                                                          spec.threads)
    if local_cfg is not None:
        pair_phi(adapter, local_cfg)
    cameras = policy_cameras(adapter, cand.source, cand.label)
    size = policy_image_size(spec.image_size, adapter, cand.source, cand.label)
    if local is not None and cameras is not None and local.camera not in cameras:
        cameras = (*cameras, local.camera)
    config = spec.rollout_config(task, size, cameras)
    robot = make_robot(config, pm, disturbance=spec.disturbance or None,
                       video_camera=(VIDEO_CAMERA, *VIDEO_SIZE) if spec.video else None)
    return Run(spec=spec, task=task, pm=pm, candidate=cand, module=module, plugin_info=info,
               feed=feed, context=ctx, policy=adapter, local=local, local_config=local_cfg,
               config=config, robot=robot, label=policy_label(spec.policy, spec.policy_name))
