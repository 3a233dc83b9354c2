"""``fp-adapter eval``: stage-wise evaluation of a method on a task, trials in parallel processes.

A :class:`~fp_adapter.evaluation.run_spec.RunSpec` (``EvalSpec`` here) names the task (and object
``variant``), the backend, the global policy (a plug-in file or an installed policy name; the
reference plug-ins by name, see :data:`REFERENCE_POLICIES`), the method
(:data:`fp_adapter.methods.RUN_METHODS`) and, for ``force-policy``, the local-policy checkpoint, with
every other option of the run (:mod:`fp_adapter.evaluation.run_spec`). Trial ``k`` uses layout seed
``seed + k``: use seeds the demonstrations did not (the collection commands in the README use
500-3100; evaluations start at 20000).

Execution (:func:`run_eval`): ``workers`` processes (``spawn``), each building the policy, the
local policy and the simulator once (:func:`fp_adapter.evaluation.run_spec.build_run`), validating them
on the first seed within ``deadline_s`` and running its share of the seeds; ``executor="ray"`` runs
the same workers as Ray actors (``pip install 'fp-adapter[ray]'``; ``ray.init()`` joins the
cluster named by ``RAY_ADDRESS`` or starts a local one). Results do not depend on the number of
workers when the latencies are injected (``latency_s`` / ``local_latency_s``); with measured
latencies (the default) they depend on the machine's speed, as a real deployment would.

Output (:func:`write_results`) under ``out_dir``: ``<name>.json`` (the result object: the keys of
:func:`fp_adapter.evaluation.rollout.summarize` plus ``stage_names``, ``ci95``, ``command``, the spec,
the local checkpoint's label method and training backend, pushed-distance statistics on flip, the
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.data.seeds import overlap_warning
from fp_adapter.evaluation.results import EvalResult, TrialResult, is_zero_force, json_default
from fp_adapter.evaluation.rollout import resolve_task, summarize
from fp_adapter.evaluation.run_spec import (
    EXECUTORS,
    REFERENCE_POLICIES,
    REPO,
    VIDEO_CAMERA,
    RunSpec,
    policy_label,
    resolve_policy_file,
)
from fp_adapter.runtime.robot_interface import evaluator_of
from fp_adapter.runtime.router import DEFAULT_CONTACT_GATE_N, DEFAULT_ROUTER, GLOBAL_MOTION, PAPER

__all__ = [
    "EvalSpec",
    "RunSpec",
    "REFERENCE_POLICIES",
    "EXECUTORS",
    "run_eval",
    "write_results",
    "drop_arrays",
    "result_name",
    "resolve_policy_file",
    "policy_label",
]

#: The one run description: ``EvalSpec`` is :class:`fp_adapter.evaluation.run_spec.RunSpec`
#: under the name this module has always used.
EvalSpec = RunSpec


def result_name(spec: RunSpec, policy: str, labels: str | None, local_phi: str | None = None,
                train_backend: str | None = None) -> str:
    """The file stem of a result: ``task__backend__method__policy[__labels][__phi][__trained-on]
    [__variant][__push][__zero-force]`` (``zero-force``: ``--option zero_force=true``, the
    ablation of the force-aware baselines); ``policy`` is :func:`policy_label`, ``local_phi`` the
    phi the local policy was really fed (``derived`` or the global policy's own; see
    :func:`fp_adapter.evaluation.wrap.phi_source`)."""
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
        elif router == GLOBAL_MOTION:
            parts.append("global-motion")
        if router != PAPER and gate is not None and gate != DEFAULT_CONTACT_GATE_N:
            parts.append(f"gate{gate:g}N")
    if getattr(spec, "controller_limits", None):
        parts.append("limits-override")
    if is_zero_force(getattr(spec, "options", None)):
        parts.append("zero-force")  # the ablation of the force-aware baselines (issue 16)
    return "__".join(_slug(p) for p in parts)


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-+." else "-" for c in str(s))


# -- the worker: one policy + local policy + simulator, many seeds -----------------------------
class _Worker:
    """Everything one process needs to run trials of ``spec``: the run of
    :func:`fp_adapter.evaluation.run_spec.build_run`, validated on the spec's first seed."""

    def __init__(self, spec: RunSpec) -> None:
        import torch

        from fp_adapter.evaluation.run_spec import build_run, phi_source, seed_sources

        torch.set_num_threads(spec.threads)
        self.spec = spec
        self.run_ = build_run(spec)
        try:
            self.validation = self.run_.validate()
        except BaseException:
            self.run_.close()
            raise
        r = self.run_
        self.cand, self.robot, self.config = r.candidate, r.robot, r.config
        self.feed, self.local, self.local_info = r.feed, r.local, r.local_info
        self.label = r.label
        self.phi_source = phi_source(r.policy, self.label)
        self.seed_sources = seed_sources(r.policy, self.label, spec.local, r.local_config)

    @property
    def policy(self) -> Any:
        return self.run_.policy

    def run(self, seed: int) -> TrialResult:
        """One trial with layout seed ``seed``. The policy is rebuilt with ``seed`` in its
        context and the global RNGs are seeded with it, so that a trial's outcome does not depend
        on which worker ran it or on the trials before it."""
        import torch

        from fp_adapter.evaluation.rollout import run_trial

        self.run_.rebuild_policy(seed)
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        frames: list[np.ndarray] | None = [] if self.spec.video else None
        res = run_trial(self.policy, self.robot, seed, self.config, self.feed, self.local,
                        on_step=None if frames is None else _VideoTap(frames))
        if frames is not None:
            res.video_frames = np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)
        return res

    def close(self) -> None:
        self.run_.close()


class _VideoTap:
    """Collects the video camera's frames (15 Hz) with a status line, from ``run_trial``'s
    per-step callback."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames = frames
        self._t = -math.inf

    def __call__(self, robot: Any, reading: Any, out: Any) -> None:
        fr = robot.env.latest_image(VIDEO_CAMERA)  # a SimRobot: the camera is the simulator's
        if fr is None or fr.t <= self._t:
            return
        self._t = fr.t
        from fp_adapter.evaluation.video import annotate

        f = float(np.linalg.norm(reading.wrench[:3]))
        stages = " ".join(f"{k}:{v:g}" for k, v in evaluator_of(robot).scores().items())
        self.frames.append(annotate(fr.rgb, f"t {fr.t:5.2f} s  |f| {f:5.1f} N  {out.authority}",
                                    stages))


_STATE: dict[str, Any] = {}


def _init_worker(spec: RunSpec) -> None:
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
            "validation": w.validation, "stage_names": list(evaluator_of(w.robot).stage_names),
            "policy_label": w.label, "phi_source": w.phi_source, "seed_sources": w.seed_sources,
            **w.local_info}


def _worker_info(_: int) -> dict:
    return _info_of(_worker())


# -- executors ----------------------------------------------------------------------------------
def _run_local(spec: RunSpec, seeds: list[int], on_trial: Callable[[TrialResult], None]
               ) -> tuple[dict, list[TrialResult]]:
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


def _run_ray(spec: RunSpec, seeds: list[int], on_trial: Callable[[TrialResult], None]
             ) -> tuple[dict, list[TrialResult]]:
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
            results[r.seed] = r
            on_trial(r)
            if queue:
                pending[a.run.remote(queue.pop(0))] = a
        return info, [results[s] for s in seeds]
    finally:
        for a in actors:
            ray.kill(a)


class _RayWorker:
    """A :class:`_Worker` as a Ray actor."""

    def __init__(self, spec: RunSpec) -> None:
        self.w = _Worker(spec)

    def info(self) -> dict:
        return _info_of(self.w)

    def run(self, seed: int) -> TrialResult:
        return self.w.run(seed)


# -- the evaluation ---------------------------------------------------------------------------
def run_eval(spec: RunSpec, on_trial: Callable[[TrialResult], None] | None = None) -> dict:
    """Run the trials of ``spec`` and return the result object (module docstring) with the
    per-trial ``trace`` arrays (and ``video_frames``) still inside ``per_trial``;
    :func:`write_results` writes and strips them."""
    from fp_adapter.evaluation.report import ci95

    seeds = [spec.seed + k for k in range(spec.trials)]
    run = _run_local if spec.executor == "local" else _run_ray
    info, trials = run(spec, seeds, on_trial or (lambda r: None))
    cfg = spec.rollout_config(resolve_task(spec.task))
    names = tuple(info["stage_names"])
    res = summarize(trials, cfg, info["policy"], info["privileged"], names)
    res["stage_names"] = list(names)
    res["ci95"] = {n: [round(v, 4) for v in ci95([tr.stages[n] for tr in trials])]
                   for n in names}
    if "pushed_distance_cm" in trials[0].metrics:
        d = np.array([tr.metrics["pushed_distance_cm"] for tr in trials], float)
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
    if spec.options:  # the policy factory's options (a checkpoint, the zero-force ablation)
        res["policy_options"] = dict(spec.options)
    if spec.demos is not None:
        _add_band(res, spec.demos)
    return res


def _effective_disturbance(d: dict | None) -> dict | None:
    """The push as applied: every field of :class:`~fp_adapter.runtime.disturbance.Disturbance`,
    defaults filled in."""
    if not d:
        return None
    from fp_adapter.runtime.disturbance import Disturbance

    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(Disturbance(**d)).items()}


def _add_band(res: dict, demos: str) -> None:
    from fp_adapter.evaluation.plots import demo_force_band, in_band_fraction

    band = demo_force_band(demos)
    res["force_band_n"] = [round(float(x), 3) for x in band["band"]]
    fr = []
    for tr in res["per_trial"]:
        tc = tr.trace
        if tc is not None:
            f = in_band_fraction(tc["t"], tc["wrench"], band["band"])
            tr.in_band_fraction = round(f, 4) if math.isfinite(f) else None  # None: no contact
            tr.band_checked = True
            if tr.in_band_fraction is not None:
                fr.append(tr.in_band_fraction)
    res["in_band_fraction"] = round(float(np.mean(fr)), 4) if fr else None
    res["_band"] = band


def drop_arrays(res: dict) -> dict:
    """``res`` (from :func:`run_eval`) without its in-memory arrays (the per-trial ``trace`` and
    ``video_frames``, the demos' band), for a result that is printed but not written; returns
    ``res``."""
    res.pop("_band", None)
    for tr in res["per_trial"]:
        tr.trace = tr.video_frames = None
    return res


def write_results(res: dict, out_dir: str | os.PathLike, command: str | None = None,
                  plot: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Write ``res`` (from :func:`run_eval`) under ``out_dir`` (module docstring); returns the
    written paths. ``res`` loses its arrays (traces, frames) and keeps the paths instead. An
    existing result of the same name is replaced only with ``overwrite``; otherwise this one is
    written as ``<name>__run2`` (``__run3``, ...) and ``written["renamed_from"]`` says so."""
    from fp_adapter.evaluation.video import write_video

    out = Path(out_dir)
    labels = res.get("local_labels")
    spec_like = _NameSpec(res["task"], res["backend"], res["method"], res["variant"],
                          res.get("disturbance"), res.get("contact_gate_n"), res.get("router"),
                          (res.get("controller_limits") or {}).get("source") == "override",
                          res.get("policy_options"))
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
        tc, frames = tr.trace, tr.video_frames
        tr.trace = tr.video_frames = None
        if tc is not None:
            p = out / "traces" / name / f"trial_{tr.seed}.npz"
            _save_npz_atomic(p, tc)
            tr.trace_file = str(p.relative_to(out))
            traces.append({**tc, "success": tr.success, "seed": tr.seed})
            written["traces"].append(str(p))
        if frames is not None and len(frames):
            p = out / "videos" / name / f"trial_{tr.seed}.mp4"
            write_video(p, frames, fps=15.0)
            tr.video_file = str(p.relative_to(out))
            written["videos"].append(str(p))
    if plot and traces:
        from fp_adapter.evaluation.plots import plot_force_profiles

        p = out / "plots" / f"{name}_force.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        title = f"{res['task']} / {res['backend']} / {res['method']} ({res['policy']})"
        plot_force_profiles(traces, band, p, title)
        res["force_plot"] = str(p.relative_to(out))
        written["plot"] = str(p)
    p = out / f"{name}.json"
    # Written through the typed result: a result that breaks its schema is never written.
    plain = json.loads(json.dumps(res, default=json_default))
    _write_json_atomic(p, EvalResult.from_json(plain, str(p)).to_json())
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
    options: dict | None = None


def _write_json_atomic(path: Path, obj: Any) -> None:
    from fp_adapter.atomic_io import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, (json.dumps(obj, indent=1, default=json_default) + "\n").encode())


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from fp_adapter.atomic_io import atomic_write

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
    shown = ("seed", "stages", "success", "max_contact_force_n", "pushed_distance_cm",
             "in_band_fraction", "local_authority_fraction", "controller_fault",
             "free_space_engagements", *keep)
    out["per_trial"] = [{k: v for k, v in tr.to_json().items() if k in shown}
                        for tr in res["per_trial"]]
    return out
