"""``fp-adapter wrap``: load a user's policy file, find the policy, validate it on one observation,
run it as the global plug-in in a task, or package it as an installable plug-in.

The steps (:func:`wrap`): load the file as a plug-in (:func:`fp_adapter.plugin_manager.
load_plugin_file`); find its policy (:func:`fp_adapter.global_policy.find_candidates`: what its
``fp_register_global_policies`` registers, else one object of a supported shape; several is an
error listing them, unless ``policy`` names one); build it with a
:class:`~fp_adapter.global_policy.PolicyContext`; reset the task and validate the policy on the
first observation (``deadline_s`` for the first inference; chunk shape, finite values, increasing
time stamps, workspace; a policy still running at the deadline is abandoned); with ``local`` (a
local-policy checkpoint) load it (:func:`load_local`), run it once on the same observation with
the phi the global policy gave (:func:`validate_local`: a phi of the wrong size, an exception or an
invalid output is an error naming what the checkpoint needs) and run the method
``force-policy``, else the method ``method``; then :func:`fp_adapter.rollout.evaluate`. Trials use
held-out test seeds by default (:data:`fp_adapter.seeds.TEST_SEED_START`); ``seed_warning`` says
when they overlap the demonstrations of a trained component in use (:func:`seed_sources`). The
simulator is closed on every path, errors included.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fp_adapter.global_policy import (
    Candidate,
    PolicyContext,
    find_candidates,
    hook_candidate,
    select_candidate,
    validate_policy,
)
from fp_adapter.plugin_manager import (
    PluginError,
    load_plugin_file,
    make_plugin_manager,
    registrations,
)
from fp_adapter.rollout import (
    METHODS,
    PrivilegedFeed,
    RolloutConfig,
    evaluate,
    first_observation,
    make_env,
    resolve_task,
)
from fp_adapter.seeds import TEST_SEED_START, overlap_warning

__all__ = ["WrapRequest", "wrap", "find_policy", "load_local", "local_summary", "pair_phi",
           "policy_cameras", "policy_image_size", "save_plugin_package", "parse_options",
           "validate_local", "LocalPolicyMismatch", "seed_sources", "phi_source",
           "LOCAL_THREADS"]

#: Default torch intra-op threads of the local force policy: measured with a PyBullet rollout
#: running beside it (``fp-adapter bench local-policy --loaded``, docs/evaluation.md), one thread
#: keeps the 50 Hz step's p95 far below its 20 ms period where two collapse under load.
LOCAL_THREADS = 1


class LocalPolicyMismatch(ValueError):
    """The local force policy cannot run on what the global policy supplies (one line)."""


@dataclass(frozen=True)
class WrapRequest:
    """What ``fp-adapter wrap`` was asked to do (see the CLI's help for each field)."""

    file: str | None = None
    policy: str | None = None
    task: str = "push-and-flip"
    backend: str = "pybullet"
    local: str | None = None
    method: str | None = None
    trials: int = 1
    seed: int = TEST_SEED_START
    latency_s: float | None = None
    deadline_s: float = 1.0
    options: dict = field(default_factory=dict)
    image_size: int | None = None
    max_seconds: float | None = None
    save_plugin: str | None = None
    local_latency_s: float | None = None
    variant: str = "default"
    trace: bool = False

    def resolved_method(self) -> str:
        """``method``, defaulting to ``force-policy`` with a local checkpoint and
        ``global+scheduler`` without; a mismatch is a ``ValueError``."""
        method = self.method or ("force-policy" if self.local else "global+scheduler")
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; methods are {', '.join(METHODS)}")
        if (method == "force-policy") != (self.local is not None):
            raise ValueError("method force-policy needs --local CKPT (a local force policy "
                             "checkpoint)" if method == "force-policy" else
                             f"--local is only used by method force-policy, not {method!r}")
        return method


def load_local(path: str, threads: int | None = LOCAL_THREADS):
    """The local force policy of the checkpoint directory ``path``
    (:class:`~fp_adapter.local_inference.LocalForcePolicy`, ``threads`` intra-op threads:
    :data:`LOCAL_THREADS` keeps its latency flat when other processes share the cores) and the
    checkpoint's config."""
    from fp_adapter.local_checkpoint import load_checkpoint
    from fp_adapter.local_inference import LocalForcePolicy

    net, cfg = load_checkpoint(path)
    camera = str(cfg["features"].get("camera", "wrist"))
    return LocalForcePolicy(net, camera=camera, threads=threads), cfg


def parse_options(pairs: tuple[str, ...] | list[str]) -> dict[str, str]:
    """``["k=v", ...]`` -> ``{"k": "v"}``; a pair without ``=`` is a ``ValueError``."""
    out: dict[str, str] = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--option {item!r}: expected KEY=VALUE")
        out[key.strip()] = value
    return out


def find_policy(file: str | None, policy: str | None, pm) -> tuple[Candidate, Any, Any]:
    """The policy to run: from ``file`` (a plug-in file) or, without a file, the installed
    policy named ``policy``. Returns the candidate, the module (or None) and its PluginInfo."""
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
    cams = adapter.cameras
    if cams is None:
        return None
    if isinstance(cams, str) or not all(isinstance(c, str) for c in cams):
        raise PluginError(source, label, f"attribute cameras must be a tuple of camera names, got "
                                         f"{cams!r}")
    return tuple(cams)


def policy_image_size(req: WrapRequest, adapter, source: str, label: str) -> int:
    if req.image_size is not None:
        return int(req.image_size)
    size = adapter.image_size
    if size is None:
        return 128
    if not isinstance(size, int) or not 16 <= size <= 1024:
        raise PluginError(source, label, f"attribute image_size must be an int in 16..1024 px, "
                                         f"got {size!r}")
    return size


def wrap(req: WrapRequest, on_trial=None) -> dict:
    """Run ``fp-adapter wrap`` (module docstring); returns the result object (the rollout's keys
    plus ``plugin``, ``validation``), or with ``save_plugin`` the written package."""
    method = req.resolved_method()
    if req.save_plugin is not None and req.file is None:
        raise ValueError("--save-plugin needs a policy FILE to package")
    pm = make_plugin_manager()
    task = resolve_task(req.task, pm)
    backends = registrations("backends", pm)
    if req.backend not in backends:
        raise ValueError(f"unknown backend {req.backend!r}; backends are "
                         f"{', '.join(sorted(backends))}")
    cand, module, info = find_policy(req.file, req.policy, pm)
    feed = PrivilegedFeed()
    plugin_path = Path(info.path) if info is not None and info.path else None
    ctx = PolicyContext(task, req.backend, dict(req.options), feed, plugin_path, req.seed)
    adapter = cand.build(ctx)
    cameras = policy_cameras(adapter, cand.source, cand.label)
    size = policy_image_size(req, adapter, cand.source, cand.label)
    local, local_cfg = (None, None) if req.local is None else load_local(req.local)
    if local_cfg is not None:
        pair_phi(adapter, local_cfg)
    if local is not None and cameras is not None and local.camera not in cameras:
        cameras = (*cameras, local.camera)
    cfg = RolloutConfig(task=task, backend=req.backend, trials=req.trials, seed=req.seed,
                        latency_s=req.latency_s, image_size=size, cameras=cameras,
                        max_duration_s=req.max_seconds, method=method,
                        local_latency_s=req.local_latency_s, variant=req.variant,
                        trace=req.trace)
    env = make_env(task, req.backend, size, cameras, pm, req.variant)
    try:
        env.reset(seed=req.seed)
        from fp_adapter.robot_interface import SimRobot

        robot = SimRobot(env)
        feed.robot = robot
        c = cfg.scheduler
        obs0 = first_observation(robot)
        report = validate_policy(adapter, obs0, cand.source, req.deadline_s, c.workspace,
                                 c.dt_exec)
        if local is not None:
            report["local"] = validate_local(local, adapter, obs0, req.local, local_cfg, c,
                                             cand.name)
        feed.robot = None
        if req.save_plugin is not None:
            out = save_plugin_package(Path(info.path), Path(req.save_plugin), module, cand)
            return {"plugin": cand.source, "policy": cand.name, "validation": report,
                    "package": str(out), "install": f"pip install {out}"}
        res = evaluate(adapter, cfg, env=env, feed=feed, policy_name=cand.name,
                       privileged=cand.privileged, on_trial=on_trial, pm=pm, local=local)
    finally:
        env.close()
    res["plugin"] = cand.source
    res["validation"] = report
    res["phi_source"] = phi_source(adapter, cand.name)
    if local_cfg is not None:
        res.update(local_summary(req.local, local_cfg))
    seeds = range(req.seed, req.seed + req.trials)
    res["seed_warning"] = overlap_warning(seeds, seed_sources(adapter, cand.name, req.local,
                                                               local_cfg))
    return res


def phi_source(adapter: Any, policy: str) -> str:
    """Where the phi fed to the local policy really comes from: ``derived``
    (:func:`~fp_adapter.global_policy.derive_phi`) or the global policy ``policy`` itself."""
    return "derived" if adapter.phi_derived else policy


def seed_sources(adapter: Any, policy: str, local_path: str | None,
                 local_cfg: dict | None) -> dict[str, list[int] | None]:
    """The trained components of a run and the layout seeds of their training demonstrations
    (None: not recorded), for :func:`fp_adapter.seeds.overlap_warning`: the local checkpoint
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
    its output as the scheduler will (:func:`fp_adapter.scheduler.validate_local_action`, its
    motion chunk inside the workspace of the scheduler ``config``). Raises
    :class:`LocalPolicyMismatch` (one line: what the checkpoint needs, what the policy gave, what
    to do); returns ``{"phi_dim", "inference_s"}``. The local policy is reset afterwards."""
    import dataclasses
    import time

    import numpy as np

    from fp_adapter.action_chunk import ChunkError, validate_chunk
    from fp_adapter.scheduler import validate_local_action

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
    (``phi.source == "derived"``) gets :func:`~fp_adapter.global_policy.derive_phi` of every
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
    return m.group(1) if m else Path(str(label).split(":")[0]).stem


# -- packaging ----------------------------------------------------------------------------------
_PYPROJECT = """[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "{version}"
description = "fp_adapter global-policy plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`"
requires-python = ">=3.10"
dependencies = ["fp-adapter"]

[project.entry-points.fp_adapter]
{entry} = "{target}"

[tool.setuptools]
packages = ["{package}"]
"""

_INIT_HOOK = '''"""fp_adapter plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`
from {src}.

The policy file is ``policy.py``; it implements fp_adapter hooks itself, and the entry point
registers that module.
"""
'''

_INIT_OBJECT = '''"""fp_adapter plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`
from {src}.

The policy file is ``policy.py``; this module registers its policy object ``{attr}`` through the
``fp_register_global_policies`` hook (run it with ``fp-adapter wrap --policy {name}``).
"""

from fp_adapter.global_policy import register_module_policies
from fp_adapter.hookspecs import hookimpl

from . import policy as _policy


@hookimpl
def fp_register_global_policies(register):
    register_module_policies(_policy, register, name={name!r})
'''

_README = """# {dist}

An fp_adapter global-policy plug-in packaged by `fp-adapter wrap --save-plugin` from `{src}`.

```bash
pip install {dest}
fp-adapter plugins               # lists "{entry}" (origin: entry point)
fp-adapter wrap --policy {name} --task flip --trials 2
```

Only the policy file was packaged (as `{package}/policy.py`): anything it reads from next to the
original file (a checkpoint, a sibling module) must be installed or passed with `--option`.
"""


def _identifier(stem: str) -> str:
    s = "".join(c if c.isalnum() else "_" for c in stem.lower()).strip("_")
    return s if s and not s[0].isdigit() else f"p_{s}"


def save_plugin_package(src: Path, dest: Path, module, cand: Candidate) -> Path:
    """Write an installable plug-in package around the policy file ``src`` into ``dest`` (new or
    empty): ``pyproject.toml`` with an ``fp_adapter`` entry point, the package
    ``fp_adapter_plugin_<stem>`` holding ``policy.py`` (a copy) and ``__init__.py``, and a
    README. Written into a temporary directory and moved into place, so an error leaves
    nothing half-written. Returns ``dest``."""
    from fp_adapter.output_paths import ensure_new_dir

    dest = ensure_new_dir(dest, "--save-plugin")
    ident = _identifier(src.stem)
    package = f"fp_adapter_plugin_{ident}"
    dist = package.replace("_", "-")
    hook_based = cand.kind == "hook" or bool(module is not None and any(
        getattr(getattr(module, a, None), "fp_adapter_impl", None) is not None for a in dir(module)))
    version = str(getattr(module, "__version__", "0.1.0"))
    target = f"{package}.policy" if hook_based else package
    fmt = {"dist": dist, "version": version, "name": cand.name, "entry": ident, "target": target,
           "package": package, "src": src, "attr": cand.name, "dest": dest}
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        os.chmod(tmp, 0o755)
        pkg = tmp / package
        pkg.mkdir()
        shutil.copyfile(src, pkg / "policy.py")
        init = (_INIT_HOOK if hook_based else _INIT_OBJECT).format(**fmt)
        (pkg / "__init__.py").write_text(init)
        (tmp / "pyproject.toml").write_text(_PYPROJECT.format(**fmt))
        (tmp / "README.md").write_text(_README.format(**fmt))
        (tmp / "fp_adapter_plugin.json").write_text(json.dumps(
            {"policy": cand.name, "entry_point": ident, "target": target, "source": str(src)},
            indent=1) + "\n")
        if dest.exists():
            dest.rmdir()
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest
