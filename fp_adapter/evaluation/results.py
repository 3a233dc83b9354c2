"""The result of a run, typed: :class:`TrialResult` (one trial, ``per_trial`` entries) and
:class:`EvalResult` (the trials of one run and their summary), shared by the rollout, the
evaluation and the report, and serialised to the JSON keys ``fp-adapter eval`` writes.

Every field is a JSON key of the same name, except ``metrics``: the task's own figures (e.g.
``pushed_distance_cm``, ``max_tilt_deg``; averaged over trials in an :class:`EvalResult`), which
are flat keys beside the others (keys starting with ``_`` are in-memory annotations, such as the
report's ``_source``, and no part of a result). A field whose kind allows ``None`` is written as
``null``, except the fields marked *omitted when None*: those appear only where they apply (the
local policy's figures only for ``force-policy``, ``force_band_n`` only with ``--demos``, ...). Two
keys have three states: a trial's ``in_band_fraction`` is present (a number, or null for a trial
without contact) exactly when the run had a force band (``band_checked``), and its
``disturbance_window`` exactly when the run pushed the arm (``disturbed``).

Loading (:meth:`EvalResult.from_json`) checks every field and raises
``ValueError("<where>: <field>: <reason>")``. The fields without a default are required (every
result ever written has them); a result written before a later field existed loads with that
field's default (the dataclass default: None, 0 or empty).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from fp_adapter.methods import RUN_METHODS

__all__ = ["TrialResult", "EvalResult", "FLIP", "DISTURBANCE_KEYS", "json_keys", "is_zero_force",
           "json_default"]

FLIP = "push-and-flip"
DISTURBANCE_KEYS = ("force", "duration_s", "link", "trigger", "delay_s")


def is_zero_force(options: Mapping[str, Any] | None) -> bool:
    """Whether a run's policy options (``--option KEY=VALUE``, a result's ``policy_options``)
    ask for the zero-force ablation of a force-aware baseline (``zero_force=true``, as
    :func:`fp_adapter.learning.force_global_policy.parse_bool` reads it): a result of its own."""
    return str((options or {}).get("zero_force", "")).strip().lower() in ("true", "1", "yes")
NUM = "number"  # a finite int or float, not a bool


def _f(kind: Any, default: Any = dataclasses.MISSING, *, omit: bool = False,
       factory: Any = dataclasses.MISSING) -> Any:
    """A result field of JSON kind ``kind`` (a type, :data:`NUM`, or a tuple of those with None
    allowed); ``omit``: omitted from the JSON when None."""
    meta = {"kind": kind, "omit": omit}
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _kind_ok(v: Any, kind: Any) -> bool:
    if isinstance(kind, tuple):
        return any(v is None if k is None else _kind_ok(v, k) for k in kind)
    if kind == NUM:
        return _is_num(v)
    if kind is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if kind is float:
        return _is_num(v)
    return isinstance(v, kind)


def _kind_name(kind: Any) -> str:
    if isinstance(kind, tuple):
        return " or ".join("null" if k is None else _kind_name(k) for k in kind)
    return kind if isinstance(kind, str) else kind.__name__


def _check_score_map(m: Mapping[str, Any], names: Sequence[str], where: str, fld: str) -> None:
    """``m`` holds exactly the stage names, each a score in [0, 1]."""
    if sorted(m) != sorted(names):
        raise ValueError(f"{where}: {fld}: stages {sorted(m)} differ from stage_names "
                         f"{list(names)}")
    for k, v in m.items():
        if not (_is_num(v) and 0.0 <= v <= 1.0):
            raise ValueError(f"{where}: {fld}.{k}: must be a score in [0, 1], got {v!r}")


def _load_fields(cls: type, d: Any, where: str, prefix: str) -> dict[str, Any]:
    """The keyword arguments of ``cls`` from the JSON object ``d``: known fields checked against
    their kinds (required ones must be present), numbers under unknown keys as ``metrics``."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: {prefix.rstrip('.')}: must be an object" if prefix else
                         f"{where}: <file>: must hold a JSON object")
    kw: dict[str, Any] = {}
    names = set()
    for f in dataclasses.fields(cls):
        if "kind" not in f.metadata:
            continue
        names.add(f.name)
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.name not in d:
            if required:
                raise ValueError(f"{where}: {prefix}{f.name}: missing")
            continue
        v = d[f.name]
        if not _kind_ok(v, f.metadata["kind"]):
            raise ValueError(f"{where}: {prefix}{f.name}: must be "
                             f"{_kind_name(f.metadata['kind'])}, got {json.dumps(v)[:60]}")
        kw[f.name] = v
    metrics = {}
    for k, v in d.items():
        if k in names or k.startswith("_"):  # "_source", "_band": in-memory annotations
            continue
        if not _is_num(v):
            raise ValueError(f"{where}: {prefix}{k}: unknown field (a task metric must be a "
                             f"finite number), got {json.dumps(v)[:60]}")
        metrics[k] = v
    kw["metrics"] = metrics
    return kw


def _dump_fields(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The JSON object of a result: its fields in order, ``metrics`` flat after the field
    ``obj._METRICS_AFTER``, omitted fields left out."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        if "kind" not in f.metadata or f.name in skip:
            continue
        v = getattr(obj, f.name)
        if not (f.metadata["omit"] and v is None):
            out[f.name] = v
        if f.name == obj._METRICS_AFTER:
            out.update(obj.metrics)
    return out


@dataclass(kw_only=True)
class TrialResult:
    """One trial, as :func:`fp_adapter.evaluation.rollout.run_trial` returns it (keys:
    :mod:`fp_adapter.evaluation.rollout`'s docstring). ``stages``: accumulated stage-wise scores in
    [0, 1]; times in s, forces in N.

    Three fields live in memory only and are never written: ``trace`` (the 50 Hz arrays ``t``,
    ``wrench``, ``tcp_pose``, ``authority``; written to an npz file, named by ``trace_file``),
    ``video_frames`` (written to an mp4, ``video_file``) and ``local_call_ms`` (the local
    policy's call durations, ms, pooled into the run's ``local_latency_ms``)."""

    _METRICS_AFTER = "controller_limits"

    seed: int = _f(int)
    stages: dict = _f(dict)
    success: bool | None = _f(bool)  # None: an unscored trial (no evaluator; never written)
    sim_s: float | None = _f((NUM, None), None, omit=True)
    wall_s: float | None = _f((NUM, None), None, omit=True)
    max_contact_force_n: float = _f(NUM)
    free_space_engagements: int | None = _f((int, None), None, omit=True)
    engaged_without_contact_s: float | None = _f((NUM, None), None, omit=True)
    controller_limits: dict | None = _f((dict, None), None, omit=True)
    controller_fault: str | None = _f((str, None), None)
    stop_reason: str | None = _f((str, None), None)
    command_rejections: int = _f(int, 0)
    fault_messages: list = _f(list, factory=list)
    scheduler: dict = _f(dict, factory=dict)
    global_inference_failures: int | None = _f((int, None), None, omit=True)
    local_inference_errors: int | None = _f((int, None), None, omit=True)
    inference_calls: int | None = _f((int, None), None, omit=True)
    inference_s_mean: float | None = _f((NUM, None), None)
    disturbance_window: list | None = _f((list, None), None)
    local_authority_fraction: float | None = _f((NUM, None), None, omit=True)
    local: dict | None = _f((dict, None), None, omit=True)
    local_latency_ms: dict | None = _f((dict, None), None, omit=True)
    local_fallback: str | None = _f((str, None), None, omit=True)
    stages_measured: dict | None = _f((dict, None), None, omit=True)
    in_band_fraction: float | None = _f((NUM, None), None)
    trace_file: str | None = _f((str, None), None, omit=True)
    video_file: str | None = _f((str, None), None, omit=True)
    control_loop: dict | None = _f((dict, None), None, omit=True)  # threaded runner only
    metrics: dict[str, float] = field(default_factory=dict)
    disturbed: bool = False  # the run pushed the arm: disturbance_window is written
    band_checked: bool = False  # the run had a force band: in_band_fraction is written
    trace: dict | None = field(default=None, repr=False)
    video_frames: Any = field(default=None, repr=False)
    local_call_ms: Any = field(default=None, repr=False)

    @classmethod
    def from_json(cls, d: Any, where: str = "result", prefix: str = "") -> TrialResult:
        """The trial of the JSON object ``d`` (checked; errors name ``where`` and the field)."""
        kw = _load_fields(cls, d, where, prefix)
        return cls(**kw, disturbed="disturbance_window" in d, band_checked="in_band_fraction" in d)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this trial (module docstring)."""
        skip = tuple(k for k, on in (("disturbance_window", self.disturbed),
                                     ("in_band_fraction", self.band_checked)) if not on)
        return _dump_fields(self, skip)


@dataclass(kw_only=True)
class EvalResult:
    """The trials of one run and their summary (keys: :mod:`fp_adapter.evaluation.rollout` and
    :mod:`fp_adapter.evaluation.eval_runs`). Scores are fractions in [0, 1]; ``ci95`` maps each stage to
    ``[lo, hi]``; ``per_trial`` holds :class:`TrialResult` objects."""

    _METRICS_AFTER = "engaged_without_contact_s"

    task: str = _f(str)
    backend: str = _f(str)
    method: str = _f(str)
    variant: str = _f(str)
    policy: str = _f(str)
    privileged: bool = _f(bool)
    trials: int = _f(int)
    seed: int = _f(int)
    stages: dict = _f(dict)
    final: float = _f(NUM)
    success_rate: float = _f(NUM)
    engaged_without_contact_s: float | None = _f((NUM, None), None, omit=True)
    max_contact_force_n: float = _f(NUM)
    faults: int = _f(int)
    scheduler_faults: dict = _f(dict, factory=dict)
    global_inference_failures: int | None = _f((int, None), None, omit=True)
    local_inference_errors: int | None = _f((int, None), None, omit=True)
    policy_stops: int | None = _f((int, None), None, omit=True)
    free_space_engagements: int | None = _f((int, None), None, omit=True)
    controller_limits: dict | None = _f((dict, None), None, omit=True)
    router: str | None = _f((str, None), None)
    contact_gate_n: float | None = _f((NUM, None), None)
    inference_s_mean: float | None = _f((NUM, None), None)
    latency: Any = _f((NUM, str, None), None, omit=True)  # s, or "measured"
    sim_s: float | None = _f((NUM, None), None, omit=True)
    wall_s: float = _f(NUM)
    per_trial: list = _f(list)
    note: str | None = _f((str, None), None, omit=True)
    local_authority_fraction: float | None = _f((NUM, None), None, omit=True)
    local_wrench_clips: int | None = _f((int, None), None, omit=True)
    local_fallback_trials: int | None = _f((int, None), None, omit=True)
    local_latency_ms: dict | None = _f((dict, None), None, omit=True)
    stage_names: list = _f(list)
    ci95: dict = _f(dict)
    pushed_distance_cm_std: float | None = _f((NUM, None), None, omit=True)
    pushed_distance_cm_max: float | None = _f((NUM, None), None, omit=True)
    local: str | None = _f((str, None))
    local_labels: str | None = _f((str, None))
    local_train_backend: str | None = _f((str, None))
    local_phi: str | None = _f((str, None), None)
    policy_label: str | None = _f((str, None), None, omit=True)
    phi_source: str | None = _f((str, None), None, omit=True)
    seed_warning: str | None = _f((str, None), None)
    plugin: str | None = _f((str, None), None, omit=True)
    policy_options: dict | None = _f((dict, None), None, omit=True)  # KEY=VALUE of --option
    validation: dict | None = _f((dict, None), None, omit=True)
    disturbance: dict | None = _f((dict, None))
    workers: int | None = _f((int, None), None, omit=True)
    executor: str | None = _f((str, None), None, omit=True)
    force_band_n: list | None = _f((list, None), None, omit=True)
    in_band_fraction: float | None = _f((NUM, None), None)
    name: str | None = _f((str, None), None, omit=True)
    command: str | None = _f((str, None), None, omit=True)  # set when written
    force_plot: str | None = _f((str, None), None, omit=True)
    metrics: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Any, where: str = "result") -> EvalResult:
        """The result of the JSON object ``d``, every field checked: raises
        ``ValueError("<where>: <field>: <reason>")``."""
        kw = _load_fields(cls, d, where, "")
        if kw["method"] not in RUN_METHODS:
            raise ValueError(f"{where}: method: {kw['method']!r} is not one of "
                             f"{list(RUN_METHODS)}")
        names = kw["stage_names"]
        if not names or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            raise ValueError(f"{where}: stage_names: must be a non-empty list of distinct strings")
        _check_score_map(kw["stages"], names, where, "stages")
        if sorted(kw["ci95"]) != sorted(names):
            raise ValueError(f"{where}: ci95: stages {sorted(kw['ci95'])} differ from stage_names")
        for k, v in kw["ci95"].items():
            if not (isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)):
                raise ValueError(f"{where}: ci95.{k}: must be [lo, hi]")
        if kw["trials"] < 1 or len(kw["per_trial"]) != kw["trials"]:
            raise ValueError(f"{where}: per_trial: {len(kw['per_trial'])} entries but trials = "
                             f"{kw['trials']}")
        flip = kw["task"] == FLIP
        if flip:
            for key in ("pushed_distance_cm", "pushed_distance_cm_std", "pushed_distance_cm_max"):
                if key not in d:
                    raise ValueError(f"{where}: {key}: missing")
        if kw["disturbance"] is not None:
            _check_disturbance(kw["disturbance"], where)
        band = kw.get("force_band_n")
        if band is not None and not (len(band) == 2 and all(_is_num(v) for v in band)):
            raise ValueError(f"{where}: force_band_n: must be [lo, hi] in N or null")
        trials = []
        for i, tr in enumerate(kw["per_trial"]):
            p = f"per_trial[{i}]."
            t = TrialResult.from_json(tr, where, p)
            _check_score_map(t.stages, names, where, f"{p}stages")
            if flip and "pushed_distance_cm" not in t.metrics:
                raise ValueError(f"{where}: {p}pushed_distance_cm: missing")
            trials.append(t)
        kw["per_trial"] = trials
        return cls(**kw)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this result (module docstring); ``in_band_fraction`` only with a
        force band."""
        out = _dump_fields(self, () if self.force_band_n is not None else ("in_band_fraction",))
        out["per_trial"] = [t.to_json() if isinstance(t, TrialResult) else t
                            for t in self.per_trial]
        return out


def _check_disturbance(dist: Mapping[str, Any], where: str) -> None:
    for key in DISTURBANCE_KEYS:
        if key not in dist:
            raise ValueError(f"{where}: disturbance.{key}: missing")
    f = dist["force"]
    if not (isinstance(f, list) and len(f) == 3 and all(_is_num(v) for v in f)):
        raise ValueError(f"{where}: disturbance.force: must be [fx, fy, fz] in N, got {f!r}")
    for key in ("duration_s", "delay_s"):
        if not _is_num(dist[key]):
            raise ValueError(f"{where}: disturbance.{key}: must be a number (s)")


def json_keys(res: Mapping[str, Any]) -> set[str]:
    """The keys the typed result writes for the result object ``res`` (after a round trip
    through :class:`EvalResult`); equal to ``set(res)`` for a result of this version."""
    return set(EvalResult.from_json(dict(res)).to_json())


def json_default(o: Any) -> Any:
    """``json.dumps``'s ``default`` for a result in memory: a :class:`TrialResult` as its JSON
    object, numpy scalars and arrays as numbers and lists."""
    import numpy as np

    if isinstance(o, TrialResult):
        return o.to_json()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
