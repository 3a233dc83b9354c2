"""``fp-adapter eval``: stage-wise evaluation of a method on a task, trials in parallel processes.

An :class:`EvalSpec` names the task (and object ``variant``), the backend, the global policy (a
plug-in file or an installed policy name; the reference plug-ins by name, see
:data:`REFERENCE_POLICIES`), the method (:data:`fp_adapter.rollout.METHODS`) and, for
``force-policy``, the local-policy checkpoint. Trial ``k`` uses layout seed ``seed + k``: use seeds
the demonstrations did not (the collection commands in the README use 500-3100; evaluations
start at 20000).

Execution (:func:`run_eval`): ``workers`` processes (``spawn``), each building the policy, the
local policy and the simulator once and running its share of the seeds; ``executor="ray"`` runs
the same workers as Ray actors (``pip install 'fp-adapter[ray]'``; ``ray.init()`` joins the
cluster named by ``RAY_ADDRESS`` or starts a local one). Results do not depend on the number of
workers when the latencies are injected (``latency_s`` / ``local_latency_s``); with measured
latencies (the default) they depend on the machine's speed, as a real deployment would.

Output (:func:`write_results`) under ``out_dir``: ``<name>.json`` (the result object: the keys of
:func:`fp_adapter.rollout.summarize` plus ``stage_names``, ``ci95``, ``command``, the spec, the
local checkpoint's label method and training backend, pushed-distance statistics on flip, the
in-band fraction against the demonstrations' force band when ``demos`` is given, ``policy_label``
and ``phi_source`` (what the file is named after), ``seed_warning`` (evaluation seeds that overlap
the demonstrations of a trained component in use, else None), and the local policy's first-call
check under ``validation.local``),
``traces/<name>/trial_<seed>.npz`` (50 Hz: ``t``, ``wrench``, ``tcp_pose``, ``authority``),
``plots/<name>_force.png`` (contact-force profiles against the demos' band) and, with ``video``,
``videos/<name>/trial_<seed>.mp4``. Every file is written atomically, and an existing result is
never replaced unless asked (:func:`write_results`).

The result records the router (``router``: ``"contact-gated"``, the default, or ``"paper"``, and
``contact_gate_n``) and the controller limits every trial commanded (``controller_limits``: the
task's, ``source`` ``"task:<name>"``, or ``EvalSpec.controller_limits`` overrides, ``source``
``"override"``); a non-default router or gate is also part of the file name.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import io
import json
import math
import multiprocessing as mp
import os
import shlex
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.rollout import METHODS, RolloutConfig, resolve_task, summarize
from fp_adapter.router import DEFAULT_CONTACT_GATE_N, DEFAULT_ROUTER, PAPER, router_config
from fp_adapter.seeds import overlap_warning

__all__ = [
    "EvalSpec",
    "REFERENCE_POLICIES",
    "EXECUTORS",
    "run_eval",
    "write_results",
    "result_name",
    "resolve_policy_file",
    "policy_label",
]

REPO = Path(__file__).resolve().parents[1]
#: Names of the reference global-policy plug-ins shipped in ``plugins/``.
REFERENCE_POLICIES = {"scripted-privileged": REPO / "plugins" / "scripted_global.py",
                      "vision-global": REPO / "plugins" / "vision_global.py",
                      "vision-force-global": REPO / "plugins" / "vision_force_global.py",
                      "foar-global": REPO / "plugins" / "foar_global.py"}
EXECUTORS = ("local", "ray")
VIDEO_CAMERA = "video"
VIDEO_SIZE = (320, 240)  # px


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation (see the CLI's help for each field). ``policy``: a plug-in file, an
    installed policy name or a name of :data:`REFERENCE_POLICIES`; ``policy_name`` picks one of
    several policies in a file. ``disturbance``: keyword arguments of ``sims.env.Disturbance``
    (an external push on the arm), or None. ``router``: ``"contact-gated"`` (default) or
    ``"paper"`` (:func:`fp_adapter.router.router_config`); ``contact_gate_n``: the gate (N) of the
    contact-gated router (None: 1 N). ``controller_limits``: overrides of the task's
    :class:`~sims.tasks.base.ContactLimits` fields (``stiffness``, ``max_contact_wrench``,
    ``max_force_axis_speed``), or None."""

    task: str
    policy: str
    method: str = "force-policy"
    backend: str = "pybullet"
    local: str | None = None
    trials: int = 10
    seed: int = 20000
    workers: int = 1
    executor: str = "local"
    variant: str = "default"
    options: dict = field(default_factory=dict)
    policy_name: str | None = None
    latency_s: float | None = None
    local_latency_s: float | None = None
    image_size: int | None = None
    max_seconds: float | None = None
    disturbance: dict | None = None
    demos: str | None = None
    video: bool = False
    threads: int = 1
    contact_gate_n: float | None = None
    router: str = DEFAULT_ROUTER
    controller_limits: dict | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; methods are {', '.join(METHODS)}")
        router_config(self.router, self.contact_gate_n)  # raises for a bad router / gate
        if self.controller_limits is not None:
            from fp_adapter.rollout import check_limit_overrides

            check_limit_overrides(self.controller_limits)
        if (self.method == "force-policy") != (self.local is not None):
            raise ValueError("method force-policy needs --local CKPT" if self.local is None else
                             f"--local is only used by method force-policy, not {self.method!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"unknown executor {self.executor!r}; executors are "
                             f"{', '.join(EXECUTORS)}")
        if self.executor == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise RuntimeError("--executor ray needs Ray: pip install 'fp-adapter[ray]'"
                                   ) from None
        if self.trials < 1 or self.workers < 1:
            raise ValueError(f"trials and workers must be >= 1, got {self.trials}, {self.workers}")
        if self.local is not None and not Path(self.local).is_dir():
            raise FileNotFoundError(f"--local {self.local}: no such checkpoint directory")
        if self.demos is not None and not Path(self.demos).is_dir():
            raise FileNotFoundError(f"--demos {self.demos}: no such directory")


def resolve_policy_file(policy: str) -> tuple[str | None, str | None]:
    """``(file, installed_name)`` for the ``--policy`` value: an existing ``.py`` file, a
    reference plug-in's name (its file), or else an installed policy's name."""
    p = Path(policy).expanduser()
    if p.suffix == ".py":
        if not p.is_file():
            raise FileNotFoundError(f"--policy {policy}: no such file")
        return str(p), None
    if policy in REFERENCE_POLICIES:
        return str(REFERENCE_POLICIES[policy]), policy
    return None, policy


def policy_label(policy: str, policy_name: str | None = None) -> str:
    """The name a result is filed under for the ``--policy`` value: a reference plug-in's name
    (also when given as its file), an installed policy's name, or the plug-in file's stem (with
    ``-<policy_name>`` when one of several policies in it was chosen), so that two different
    files never share result names."""
    p = Path(policy).expanduser()
    if p.suffix != ".py":
        return policy
    for name, ref in REFERENCE_POLICIES.items():
        if p.resolve() == ref.resolve() and policy_name in (None, name):
            return name
    return p.stem if policy_name is None else f"{p.stem}-{policy_name}"


def result_name(spec: EvalSpec, policy: str, labels: str | None, local_phi: str | None = None,
                train_backend: str | None = None) -> str:
    """The file stem of a result: ``task__backend__method__policy[__labels][__phi][__trained-on]
    [__variant][__push][__zero-force]`` (``zero-force``: ``--option zero_force=true``, the
    ablation of the force-aware baselines); ``policy`` is :func:`policy_label`, ``local_phi`` the
    phi the local policy was really fed (``derived`` or the global policy's own; see
    :func:`fp_adapter.wrap.phi_source`)."""
    parts = [resolve_task(spec.task), spec.backend, spec.method, policy]
    if spec.method == "force-policy" and labels and labels != "adaptive":
        parts.append(f"{labels}-labels")
    if spec.method == "force-policy" and local_phi and local_phi != "derived":
        parts.append(f"phi-{local_phi}")
    if spec.method == "force-policy" and train_backend and train_backend != spec.backend:
        parts.append(f"trained-on-{train_backend}")
    if spec.variant != "default":
        parts.append(spec.variant)
    if spec.disturbance:
        parts.append("push")
    if spec.method == "force-policy":
        router = getattr(spec, "router", None) or DEFAULT_ROUTER
        gate = getattr(spec, "contact_gate_n", None)
        if router == PAPER:
            parts.append("paper-router")
        elif gate is not None and gate != DEFAULT_CONTACT_GATE_N:
            parts.append(f"gate{gate:g}N")
    if getattr(spec, "controller_limits", None):
        parts.append("limits-override")
    options = getattr(spec, "options", None) or {}
    if str(options.get("zero_force", "")).strip().lower() in ("true", "1", "yes"):
        parts.append("zero-force")  # the ablation of the force-aware baselines (issue 16)
    return "__".join(_slug(p) for p in parts)


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-+." else "-" for c in str(s))


# -- the worker: one policy + local policy + simulator, many seeds -----------------------------
class _Worker:
    """Everything one process needs to run trials of ``spec``."""

    def __init__(self, spec: EvalSpec) -> None:
        import torch

        from fp_adapter.global_policy import PolicyContext, validate_policy
        from fp_adapter.plugin_manager import make_plugin_manager
        from fp_adapter.robot_interface import SimRobot
        from fp_adapter.rollout import PrivilegedFeed, first_observation, make_env
        from fp_adapter.wrap import (
            find_policy,
            load_local,
            local_summary,
            phi_source,
            policy_cameras,
            policy_image_size,
            seed_sources,
            validate_local,
        )

        torch.set_num_threads(spec.threads)
        self.spec = spec
        pm = make_plugin_manager()
        task = resolve_task(spec.task, pm)
        file, installed = resolve_policy_file(spec.policy)
        cand, _module, info = find_policy(file, spec.policy_name if file else installed, pm)
        self.feed = PrivilegedFeed()
        plugin_path = Path(info.path) if info is not None and info.path else None
        self.ctx = PolicyContext(task, spec.backend, dict(spec.options), self.feed, plugin_path,
                                 spec.seed)
        self.cand = cand
        self.local, self.local_info, self._local_cfg = None, {}, None
        if spec.local is not None:
            self.local, self._local_cfg = load_local(spec.local, threads=spec.threads)
            self.local_info = local_summary(spec.local, self._local_cfg)
        self._build_policy(spec.seed)
        cameras = policy_cameras(self.policy, cand.source, cand.label)
        size = policy_image_size(_SizeReq(spec.image_size), self.policy, cand.source, cand.label)
        if self.local is not None and cameras is not None and self.local.camera not in cameras:
            cameras = (*cameras, self.local.camera)
        self.config = RolloutConfig(
            task=task, backend=spec.backend, trials=spec.trials, seed=spec.seed,
            latency_s=spec.latency_s, image_size=size, cameras=cameras,
            max_duration_s=spec.max_seconds, method=spec.method,
            local_latency_s=spec.local_latency_s, variant=spec.variant, trace=True,
            contact_gate_n=spec.contact_gate_n, router=spec.router,
            controller_limits=spec.controller_limits)
        self.env = make_env(task, spec.backend, size, cameras, pm, spec.variant)
        if spec.video:
            self.env.cameras = (*self.env.cameras, _video_camera())
        if spec.disturbance:
            from sims.env import Disturbance

            self.env.set_disturbance(Disturbance(**spec.disturbance))
        self.env.reset(seed=spec.seed)
        robot = SimRobot(self.env)
        self.feed.robot = robot
        c = self.config.scheduler
        obs0 = first_observation(robot)
        self.validation = validate_policy(self.policy, obs0, cand.source, 1.0, c.workspace,
                                          c.dt_exec)
        if self.local is not None:
            self.validation["local"] = validate_local(self.local, self.policy, obs0, spec.local,
                                                      self._local_cfg, c, cand.name)
        self.feed.robot = None
        self.label = policy_label(spec.policy, spec.policy_name)
        self.phi_source = phi_source(self.policy, self.label)
        self.seed_sources = seed_sources(self.policy, self.label, spec.local, self._local_cfg)

    def run(self, seed: int) -> dict:
        """One trial with layout seed ``seed``. The policy is rebuilt with ``seed`` in its
        context and the global RNGs are seeded with it, so that a trial's outcome does not depend
        on which worker ran it or on the trials before it."""
        import torch

        from fp_adapter.rollout import run_trial

        self._build_policy(seed)
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        frames: list[np.ndarray] | None = [] if self.spec.video else None
        res = run_trial(self.policy, self.env, seed, self.config, self.feed, self.local,
                        on_step=None if frames is None else _VideoTap(frames))
        if frames is not None:
            res["video_frames"] = np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)
        return res

    def _build_policy(self, seed: int) -> None:
        """(Re)build the global policy with ``seed`` in its context, paired with the local
        policy's phi source."""
        from fp_adapter.wrap import pair_phi

        self.policy = self.cand.build(dataclasses.replace(self.ctx, seed=seed))
        if self._local_cfg is not None:
            pair_phi(self.policy, self._local_cfg)

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class _SizeReq:
    image_size: int | None


def _video_camera():
    from sims.env import default_cameras

    cam = default_cameras(*VIDEO_SIZE)[0]
    return dataclasses.replace(cam, name=VIDEO_CAMERA)


class _VideoTap:
    """Collects the video camera's frames (15 Hz) with a status line, from ``run_trial``'s
    per-step callback."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames = frames
        self._t = -math.inf

    def __call__(self, env: Any, reading: Any, out: Any) -> None:
        fr = env.latest_image(VIDEO_CAMERA)
        if fr is None or fr.t <= self._t:
            return
        self._t = fr.t
        from fp_adapter.eval_video import annotate

        f = float(np.linalg.norm(reading.wrench[:3]))
        stages = " ".join(f"{k}:{v:g}" for k, v in env.task.tracker.scores().items())
        self.frames.append(annotate(fr.rgb, f"t {fr.t:5.2f} s  |f| {f:5.1f} N  {out.authority}",
                                    stages))


_STATE: dict[str, Any] = {}


def _init_worker(spec: EvalSpec) -> None:
    # An initializer that raises only breaks the pool ("terminated abruptly"): keep the error and
    # raise it from the first job instead, so the user sees what is wrong.
    try:
        _STATE["worker"] = _Worker(spec)
    except Exception as exc:  # noqa: BLE001 - re-raised by _worker()
        _STATE["error"] = exc


def _worker() -> _Worker:
    exc = _STATE.get("error")
    if exc is not None:
        kind = ValueError if isinstance(exc, ValueError) else (
            FileNotFoundError if isinstance(exc, FileNotFoundError) else RuntimeError)
        raise kind(str(exc))  # a plain type: custom exceptions may not unpickle in the parent
    return _STATE["worker"]


def _run_seed(seed: int) -> dict:
    return _worker().run(seed)


def _info_of(w: _Worker) -> dict:
    return {"policy": w.cand.name, "privileged": w.cand.privileged, "plugin": w.cand.source,
            "validation": w.validation, "stage_names": list(w.env.task.stages),
            "policy_label": w.label, "phi_source": w.phi_source, "seed_sources": w.seed_sources,
            **w.local_info}


def _worker_info(_: int) -> dict:
    return _info_of(_worker())


# -- executors ----------------------------------------------------------------------------------
def _run_local(spec: EvalSpec, seeds: list[int], on_trial: Callable[[dict], None]) -> tuple[
        dict, list[dict]]:
    if spec.workers == 1:
        w = _Worker(spec)
        try:
            out = []
            for s in seeds:
                out.append(w.run(s))
                on_trial(out[-1])
            return _info_of(w), out
        finally:
            w.close()
    ctx = mp.get_context("spawn")
    n = min(spec.workers, len(seeds))
    with cf.ProcessPoolExecutor(n, mp_context=ctx, initializer=_init_worker,
                                initargs=(spec,)) as pool:
        info = pool.submit(_worker_info, 0).result()
        futs = {pool.submit(_run_seed, s): s for s in seeds}
        results = {}
        for fut in cf.as_completed(futs):
            r = fut.result()
            results[futs[fut]] = r
            on_trial(r)
    return info, [results[s] for s in seeds]


def _run_ray(spec: EvalSpec, seeds: list[int], on_trial: Callable[[dict], None]) -> tuple[
        dict, list[dict]]:
    import ray

    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    actor_cls = ray.remote(num_cpus=spec.threads)(_RayWorker)
    actors = [actor_cls.remote(spec) for _ in range(min(spec.workers, len(seeds)))]
    try:
        info = ray.get(actors[0].info.remote())
        pending = {}
        queue = list(seeds)
        for a in actors:
            if queue:
                pending[a.run.remote(queue.pop(0))] = a
        results = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            a = pending.pop(done[0])
            r = ray.get(done[0])
            results[r["seed"]] = r
            on_trial(r)
            if queue:
                pending[a.run.remote(queue.pop(0))] = a
        return info, [results[s] for s in seeds]
    finally:
        for a in actors:
            ray.kill(a)


class _RayWorker:
    """A :class:`_Worker` as a Ray actor."""

    def __init__(self, spec: EvalSpec) -> None:
        self.w = _Worker(spec)

    def info(self) -> dict:
        return _info_of(self.w)

    def run(self, seed: int) -> dict:
        return self.w.run(seed)


# -- the evaluation ---------------------------------------------------------------------------
def run_eval(spec: EvalSpec, on_trial: Callable[[dict], None] | None = None) -> dict:
    """Run the trials of ``spec`` and return the result object (module docstring) with the
    per-trial ``trace`` arrays (and ``video_frames``) still inside ``per_trial``;
    :func:`write_results` writes and strips them."""
    from fp_adapter.report import ci95

    seeds = [spec.seed + k for k in range(spec.trials)]
    run = _run_local if spec.executor == "local" else _run_ray
    info, trials = run(spec, seeds, on_trial or (lambda r: None))
    cfg = RolloutConfig(task=resolve_task(spec.task), backend=spec.backend, trials=spec.trials,
                        seed=spec.seed, latency_s=spec.latency_s, method=spec.method,
                        local_latency_s=spec.local_latency_s, variant=spec.variant,
                        contact_gate_n=spec.contact_gate_n, router=spec.router,
                        controller_limits=spec.controller_limits)
    names = tuple(info["stage_names"])
    res = summarize(trials, cfg, info["policy"], info["privileged"], names)
    res["stage_names"] = list(names)
    res["ci95"] = {n: [round(v, 4) for v in ci95([tr["stages"][n] for tr in trials])]
                   for n in names}
    if "pushed_distance_cm" in trials[0]:
        d = np.array([tr["pushed_distance_cm"] for tr in trials], float)
        res["pushed_distance_cm_std"] = round(float(d.std(ddof=1)) if d.size > 1 else 0.0, 3)
        res["pushed_distance_cm_max"] = round(float(d.max()), 3)
    res.update({k: info.get(k) for k in ("local", "local_labels", "local_train_backend",
                                         "local_phi")})
    res.update({"policy_label": info["policy_label"], "phi_source": info["phi_source"],
                "seed_warning": overlap_warning(seeds, info["seed_sources"])})
    res.update({"plugin": info["plugin"], "validation": info["validation"],
                "disturbance": _effective_disturbance(spec.disturbance),
                "workers": spec.workers,
                "executor": spec.executor})
    if spec.demos is not None:
        _add_band(res, spec.demos)
    return res


def _effective_disturbance(d: dict | None) -> dict | None:
    """The push as applied: every field of ``sims.env.Disturbance``, defaults filled in."""
    if not d:
        return None
    from sims.env import Disturbance

    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(Disturbance(**d)).items()}


def _add_band(res: dict, demos: str) -> None:
    from fp_adapter.eval_plots import demo_force_band, in_band_fraction

    band = demo_force_band(demos)
    res["force_band_n"] = [round(float(x), 3) for x in band["band"]]
    fr = []
    for tr in res["per_trial"]:
        tc = tr.get("trace")
        if tc is not None:
            f = in_band_fraction(tc["t"], tc["wrench"], band["band"])
            tr["in_band_fraction"] = round(f, 4) if math.isfinite(f) else None  # None: no contact
            if tr["in_band_fraction"] is not None:
                fr.append(tr["in_band_fraction"])
    res["in_band_fraction"] = round(float(np.mean(fr)), 4) if fr else None
    res["_band"] = band


def write_results(res: dict, out_dir: str | os.PathLike, command: str | None = None,
                  plot: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Write ``res`` (from :func:`run_eval`) under ``out_dir`` (module docstring); returns the
    written paths. ``res`` loses its arrays (traces, frames) and keeps the paths instead. An
    existing result of the same name is replaced only with ``overwrite``; otherwise this one is
    written as ``<name>__run2`` (``__run3``, ...) and ``written["renamed_from"]`` says so."""
    from fp_adapter.eval_video import write_video

    out = Path(out_dir)
    labels = res.get("local_labels")
    spec_like = _NameSpec(res["task"], res["backend"], res["method"], res["variant"],
                          res.get("disturbance"), res.get("contact_gate_n"), res.get("router"),
                          (res.get("controller_limits") or {}).get("source") == "override")
    phi = res.get("phi_source", res.get("local_phi"))
    name = result_name(spec_like, res.get("policy_label", res["policy"]), labels,  # type: ignore[arg-type]
                       phi, res.get("local_train_backend"))
    base, k = name, 1
    while not overwrite and (out / f"{name}.json").exists():
        k += 1
        name = f"{base}__run{k}"
    res["name"] = name
    if command is None:
        argv = list(sys.argv)
        if argv and Path(argv[0]).name == "fp-adapter":
            argv[0] = "fp-adapter"
        command = " ".join(shlex.quote(a) for a in argv)
    res["command"] = command
    band = res.pop("_band", None)
    traces = []
    written: dict[str, Any] = {"traces": [], "videos": []}
    for tr in res["per_trial"]:
        tc = tr.pop("trace", None)
        frames = tr.pop("video_frames", None)
        if tc is not None:
            p = out / "traces" / name / f"trial_{tr['seed']}.npz"
            _save_npz_atomic(p, tc)
            tr["trace_file"] = str(p.relative_to(out))
            traces.append({**tc, "success": tr["success"], "seed": tr["seed"]})
            written["traces"].append(str(p))
        if frames is not None and len(frames):
            p = out / "videos" / name / f"trial_{tr['seed']}.mp4"
            write_video(p, frames, fps=15.0)
            tr["video_file"] = str(p.relative_to(out))
            written["videos"].append(str(p))
    if plot and traces:
        from fp_adapter.eval_plots import plot_force_profiles

        p = out / "plots" / f"{name}_force.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        title = f"{res['task']} / {res['backend']} / {res['method']} ({res['policy']})"
        plot_force_profiles(traces, band, p, title)
        res["force_plot"] = str(p.relative_to(out))
        written["plot"] = str(p)
    p = out / f"{name}.json"
    _write_json_atomic(p, res)
    written["result"] = str(p)
    if name != base:
        written["renamed_from"] = str(out / f"{base}.json")
    return written


@dataclass(frozen=True)
class _NameSpec:
    task: str
    backend: str
    method: str
    variant: str
    disturbance: dict | None
    contact_gate_n: float | None = None
    router: str | None = None
    controller_limits: bool = False


def _write_json_atomic(path: Path, obj: Any) -> None:
    from fp_adapter.local_checkpoint import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, (json.dumps(obj, indent=1, default=_json_default) + "\n").encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from fp_adapter.local_checkpoint import atomic_write

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, buf.getvalue())


def stage_line(res: dict) -> str:
    """One human-readable line of a result: stages, final with CI, d, faults."""
    st = "  ".join(f"{k} {100 * v:.1f}%" for k, v in res["stages"].items())
    lo, hi = res["ci95"][res["stage_names"][-1]]
    extra = f"  d {res['pushed_distance_cm']:.3f} cm" if "pushed_distance_cm" in res else ""
    lim = res.get("controller_limits")
    limit = f" (limit {max(lim['max_contact_wrench'][:3]):g} N)" if lim else ""
    free = (f"  free-space engagements {res['free_space_engagements']}"
            if "free_space_engagements" in res else "")
    router = f"  router {res['router']}" if res.get("router") else ""
    return (f"{res['task']} {res['backend']} {res['method']} ({res['policy']}): {st}  final "
            f"{100 * res['final']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]{extra}  max |f| "
            f"{res['max_contact_force_n']:.1f} N{limit}  faults {res['faults']}{free}{router}")


def summary_view(res: dict, keep: Sequence[str] = ()) -> dict:
    """``res`` without the bulky per-trial scheduler statistics (for ``--json`` output)."""
    out = dict(res)
    out["per_trial"] = [{k: v for k, v in tr.items() if k in ("seed", "stages", "success",
                                                              "max_contact_force_n",
                                                              "pushed_distance_cm",
                                                              "in_band_fraction",
                                                              "local_authority_fraction",
                                                              "controller_fault",
                                                              "free_space_engagements", *keep)}
                        for tr in res["per_trial"]]
    return out
