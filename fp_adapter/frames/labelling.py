"""Control-structure labelling of demonstrations, its evaluation against ground truth, and plots.

Patches and rates. Demonstrations carry the TCP twist ``[v, w]`` and the wrench ``[f, m]`` (robot
on environment, moment about the TCP) in world axes at 1 kHz (``/state``). Labels are written at
``rate_hz`` (50 Hz, the local policy's rate): label ``k`` is at ``t_k = t_0 + k / rate_hz`` and
summarises the **patch** of ``patch_samples`` state samples centred on it (the sample nearest to
``t_k`` and ``n // 2`` before it; clipped at the episode's ends). Patch lengths follow the paper's
authors: 10 samples (10 ms) for push-and-flip and the charger, 50 for scraping
(:data:`TASK_PATCH_SAMPLES`; 10 for other tasks; ``LabelParams.patch_samples`` overrides). A
patch's signals are its sample means (the methods that fit models to a patch also get the
samples). The frame uses forces and linear velocities (:mod:`fp_adapter.frames.interaction_frame`);
angular velocities enter the rotation mode (:mod:`fp_adapter.frames.task_modes`).

Phase and power source. The phase of a patch is the last ``"phase:<name>"`` stage event at or
before its centre (``"unknown"`` before the first / without any); the power source of each
distinct phase of an episode comes from the ``fp_classify_power_source`` hook (one call per phase,
with the task, the phase, ``meta["description"]`` (or ``""``), the first image of the
``global`` camera (or None) and the episode meta), see :mod:`fp_adapter.frames.power_source`.

Labels (``/labels/<method>``, :func:`fp_adapter.data.labels.write_labels`): ``R`` and
``rot6d`` relative to the TCP (attribute ``frame = "tcp"``), ``R_world``/``rot6d_world`` and
``origin`` (the TCP position, m) in the world, ``mask`` and ``wrench_ref`` (Table I, IF axes),
``mode``, ``power_source`` (the one the method used: the hook's answer for ``adaptive``,
structural for ``wrench``, dissipative for ``twist``, ``none`` for ``power``/``analytic``),
``phase``, ``construction`` (code of :data:`~fp_adapter.frames.interaction_frame.CONSTRUCTION_NAMES`),
``wrench_if`` and ``twist_if`` (the patch means in IF axes); attributes carry every parameter
(provenance). Re-labelling replaces the group atomically.

Evaluation (:func:`evaluate_dir`). Over **contact patches**: labels whose nearest ground-truth
frame (within half a label period) has ``kind != "none"``. The compared axis is the
**force-control axis** of the ground truth's kind (:data:`GT_CONTROL_AXIS`): ``z`` for surface and
push kinds (``surface_normal``, ``push_direction``, ``flip_face_normal``: z is the pushing
direction into the face), ``x`` for ``insertion_axis`` (the insertion axis; Table I controls the
directions around it, so a method must put its x there to control the right axes). The error is
the **sign-aware** angle between the recovered and the true unit axis (0-180 deg; see
:func:`fp_adapter.frames.interaction_frame.axis_angle_deg` for why); a **failure** is an error above
:data:`FAILURE_DEG` (20 deg, the paper's). **Mode agreement** compares a patch's mode with the mode
of its scripted phase (:data:`fp_adapter.frames.task_modes.PHASE_MODES`), over the contact patches whose
phase has one. Every figure is also given over the **loaded** contact patches (``|f| >=
free_force_n``): a task's ground truth can be geometric (the plug's stays ``insertion_axis`` after
the expert has let go), and where no force is left no method can observe a frame or a contact
mode. ``power_sources`` compares, per task phase, the power source used with the one the ground
truth implies: the power of each patch split between the ground truth's force-controlled axes
(structural residual, ``W*^T xi_c``) and its position-controlled ones (dissipative residual,
``W_c^T xi*``), the larger on most patches.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pluggy

from fp_adapter import __version__
from fp_adapter.atomic_io import save_figure_atomic
from fp_adapter.data.labels import write_labels
from fp_adapter.data.reader import Episode, list_episodes, load_episode
from fp_adapter.data.schema import GT_NONE, DemoFormatError
from fp_adapter.frames.frame_baselines import FrameParams, PatchSignals, recover_frames
from fp_adapter.frames.interaction_frame import (
    CONSTRUCTION_NAMES,
    axis_angle_deg,
    relative_to_tcp,
)
from fp_adapter.frames.power_source import classify_phases, sources_for
from fp_adapter.frames.task_modes import (
    MODES,
    ModeThresholds,
    classify_modes,
    control_structure,
    expected_mode,
)
from fp_adapter.methods import FRAME_METHODS
from fp_adapter.spatial import matrices_to_rot6d, quats_to_matrices

__all__ = [
    "TASK_PATCH_SAMPLES",
    "DEFAULT_PATCH_SAMPLES",
    "LABEL_RATE_HZ",
    "FAILURE_DEG",
    "GT_CONTROL_AXIS",
    "UNKNOWN_PHASE",
    "LabelParams",
    "EpisodeSignals",
    "label_times",
    "patch_signals",
    "phases_at",
    "episode_signals",
    "compute_labels",
    "label_episode",
    "label_dir",
    "evaluate_episode",
    "evaluate_dir",
    "plot_frames",
]

#: Patch length (1 kHz samples) per task, as the paper's authors chose them.
TASK_PATCH_SAMPLES: dict[str, int] = {"push-and-flip": 10, "plug": 10, "scrape-easy": 50,
                                      "scrape-hard": 50}
DEFAULT_PATCH_SAMPLES = 10
LABEL_RATE_HZ = 50.0
FAILURE_DEG = 20.0
#: Ground-truth kind -> index of its force-control axis (0 = x, 2 = z); kinds not listed use z.
GT_CONTROL_AXIS: dict[str, int] = {"insertion_axis": 0}
UNKNOWN_PHASE = "unknown"
_AXIS_NAMES = "xyz"


@dataclass(frozen=True)
class LabelParams:
    """Everything that shapes the labels (all of it is stored as provenance).

    ``patch_samples``: samples per patch (None: :data:`TASK_PATCH_SAMPLES` by task);
    ``rate_hz``: label rate (Hz); ``frame``: thresholds of the frame construction and the
    power-based grid; ``modes``: thresholds of the mode classification.
    """

    patch_samples: int | None = None
    rate_hz: float = LABEL_RATE_HZ
    frame: FrameParams = field(default_factory=FrameParams)
    modes: ModeThresholds = field(default_factory=ModeThresholds)

    def __post_init__(self) -> None:
        if self.patch_samples is not None and self.patch_samples < 1:
            raise ValueError(f"patch_samples must be >= 1, got {self.patch_samples}")
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")

    def patch_for(self, task: str) -> int:
        """Samples per patch for ``task``."""
        if self.patch_samples is not None:
            return self.patch_samples
        return TASK_PATCH_SAMPLES.get(task, DEFAULT_PATCH_SAMPLES)

    def provenance(self, task: str) -> dict[str, Any]:
        """Flat str/int/float attributes describing these parameters for ``task``."""
        out: dict[str, Any] = {"rate_hz": float(self.rate_hz),
                               "patch_samples": int(self.patch_for(task))}
        out.update({k: float(v) for k, v in asdict(self.frame.thresholds).items()})
        out["power_grid"] = int(self.frame.power_grid)
        out.update({k: float(v) for k, v in asdict(self.modes).items()})
        return out


@dataclass
class EpisodeSignals:
    """What the methods need from one episode: label times ``t`` (L,) s, the TCP position
    ``p_tcp`` (L,3) m, patch ``signals`` (power source filled in from the hook), ``phase`` (L,)
    str, ground-truth ``gt_kind`` (L,) str and ``gt_R`` (L,3,3) (NaN where none), and the hook's
    answers ``by_phase`` with the phases that fell back (``fallback``)."""

    t: np.ndarray
    p_tcp: np.ndarray
    signals: PatchSignals
    phase: np.ndarray
    gt_kind: np.ndarray
    gt_R: np.ndarray
    by_phase: dict[str, str]
    fallback: list[str]


# -- patches ------------------------------------------------------------------------------------
def label_times(t_state: np.ndarray, rate_hz: float = LABEL_RATE_HZ) -> np.ndarray:
    """Label times (s): ``t0 + k / rate_hz`` inside the state span ``[t0, t_end]``."""
    t_state = np.asarray(t_state, dtype=float)
    if len(t_state) < 2:
        raise ValueError("need at least 2 state samples to label")
    t0, t1 = float(t_state[0]), float(t_state[-1])
    n = int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(n) / rate_hz


def _window(t_state: np.ndarray, times: np.ndarray, n: int) -> np.ndarray:
    """(L, n) sample indices of the patches centred on ``times``."""
    i = np.searchsorted(t_state, times)
    i = np.clip(i, 1, len(t_state) - 1)
    i -= (times - t_state[i - 1]) < (t_state[i] - times)  # nearest sample
    lo = np.clip(i - n // 2, 0, max(len(t_state) - n, 0))
    return np.minimum(lo[:, None] + np.arange(n), len(t_state) - 1)


def patch_signals(t_state: np.ndarray, tcp_pose: np.ndarray, twist: np.ndarray,
                  wrench: np.ndarray, times: np.ndarray, n: int,
                  power_source="none") -> tuple[PatchSignals, np.ndarray]:
    """Patch signals (means and samples) of ``n`` samples centred on ``times``, and the TCP
    position (L,3) m at the patch centres. Inputs: the 1 kHz state (``t`` s, ``tcp_pose``
    ``[x, y, z, qw, qx, qy, qz]``, ``twist`` ``[v, w]``, ``wrench`` ``[f, m]``, world axes, TCP)."""
    idx = _window(np.asarray(t_state, float), np.asarray(times, float), n)
    centre = idx[:, n // 2] if n > 1 else idx[:, 0]
    tw, wr = np.asarray(twist, float)[idx], np.asarray(wrench, float)[idx]  # (L, n, 6)
    pose = np.asarray(tcp_pose, float)[centre]
    sig = PatchSignals(f=wr[:, :, :3].mean(axis=1), m=wr[:, :, 3:].mean(axis=1),
                       v=tw[:, :, :3].mean(axis=1), w=tw[:, :, 3:].mean(axis=1),
                       R_tcp=quats_to_matrices(pose[:, 3:]), power_source=power_source,
                       f_samples=wr[:, :, :3], v_samples=tw[:, :, :3])
    return sig, pose[:, :3]


def phases_at(events: Sequence[tuple[float, str]], times: np.ndarray) -> np.ndarray:
    """Phase (L,) str at each time: the last ``"phase:<name>"`` event at or before it."""
    ev = [(float(t), name[len("phase:"):]) for t, name in events if name.startswith("phase:")]
    out = np.full(len(times), UNKNOWN_PHASE, dtype=object)
    if ev:
        te = np.array([t for t, _ in ev])
        names = np.array([n for _, n in ev], dtype=object)
        k = np.searchsorted(te, np.asarray(times, float) + 1e-9, side="right") - 1
        out[k >= 0] = names[k[k >= 0]]
    return out.astype(str)


def _gt_at(ep: Episode, times: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth kind (L,) and R (L,3,3) nearest to each time (within half a label period)."""
    kind = np.full(len(times), GT_NONE, dtype=object)
    R = np.full((len(times), 3, 3), np.nan)
    g = ep.gt_frames
    if g is None or len(g.t) == 0:
        return kind.astype(str), R
    j = np.clip(np.searchsorted(g.t, times), 0, len(g.t) - 1)
    jm = np.clip(j - 1, 0, len(g.t) - 1)
    j = np.where(np.abs(g.t[jm] - times) < np.abs(g.t[j] - times), jm, j)
    ok = (np.abs(g.t[j] - times) <= 0.5 / rate_hz + 1e-9) & (g.kind[j] != GT_NONE)
    kind[ok] = g.kind[j[ok]]
    R[ok] = g.R[j[ok]]
    return kind.astype(str), R


def _first_image(ep: Episode) -> np.ndarray | None:
    cam = ep.cameras.get("global")
    if cam is None or len(cam) == 0:
        return None
    return cam[0].rgb


def episode_signals(ep: Episode, params: LabelParams = LabelParams(),
                    pm: pluggy.PluginManager | None = None) -> EpisodeSignals:
    """Patches, phases, power sources (through the hook) and ground truth of one episode."""
    s = ep.state
    times = label_times(s.t, params.rate_hz)
    phase = phases_at(ep.stage_events, times)
    by_phase, fallback = classify_phases(
        np.unique(phase), task=ep.task, description=str(ep.meta.get("description", "")),
        first_image=_first_image(ep), meta=ep.meta, pm=pm)
    sig, p_tcp = patch_signals(s.t, s.tcp_pose, s.tcp_twist, s.wrench, times,
                               params.patch_for(ep.task), sources_for(phase, by_phase))
    kind, R = _gt_at(ep, times, params.rate_hz)
    return EpisodeSignals(times, p_tcp, sig, phase, kind, R, by_phase, fallback)


# -- labels -------------------------------------------------------------------------------------
def _in_frame(R: np.ndarray, a: np.ndarray) -> np.ndarray:
    """World vectors (L,3) in the axes of frames R (L,3,3): ``R^T a``."""
    return np.einsum("nji,nj->ni", R, a)


def compute_labels(ep: Episode, method: str, params: LabelParams = LabelParams(),
                   pm: pluggy.PluginManager | None = None,
                   es: EpisodeSignals | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """The label arrays and provenance attributes of ``method`` for episode ``ep`` (module
    docstring); nothing is written. ``es``: precomputed :func:`episode_signals`."""
    es = episode_signals(ep, params, pm) if es is None else es
    sig = es.signals
    est = recover_frames(method, sig, params.frame)
    f_if, w_if = _in_frame(est.R, sig.f), _in_frame(est.R, sig.w)
    modes = classify_modes(f_if, w_if, params.modes)
    mask, wref = control_structure(modes, f_if)
    R_rel = relative_to_tcp(est.R, sig.R_tcp)
    arrays = {
        "t": es.t, "R": R_rel, "rot6d": matrices_to_rot6d(R_rel), "mask": mask, "wrench_ref": wref,
        "mode": modes, "power_source": est.power_source, "R_world": est.R,
        "rot6d_world": matrices_to_rot6d(est.R), "origin": es.p_tcp, "phase": es.phase,
        "construction": est.construction,
        "wrench_if": np.concatenate([f_if, _in_frame(est.R, sig.m)], axis=1),
        "twist_if": np.concatenate([_in_frame(est.R, sig.v), w_if], axis=1),
    }
    attrs: dict[str, Any] = {
        "frame": "tcp", "recovery": method, "code_version": __version__,
        "R_world_frame": "world", "origin_frame": "world, m (the TCP)",
        "construction_names": ",".join(CONSTRUCTION_NAMES),
        "power_source_by_phase": json.dumps(es.by_phase, sort_keys=True),
        "power_source_fallback_phases": json.dumps(es.fallback),
        "power_source_hook": ",".join(_hook_plugins(pm)),
        **params.provenance(ep.task),
    }
    return arrays, attrs


def _hook_plugins(pm: pluggy.PluginManager | None) -> list[str]:
    if pm is None:
        from fp_adapter.plugins.manager import get_plugin_manager

        pm = get_plugin_manager()
    return [impl.plugin_name for impl in pm.hook.fp_classify_power_source.get_hookimpls()][::-1]


def _summary(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> dict[str, Any]:
    modes, counts = np.unique(arrays["mode"], return_counts=True)
    return {"file": Path(path).name, "labels": len(arrays["t"]),
            "modes": {str(m): int(c) for m, c in zip(modes, counts, strict=True)}}


def label_episode(path: str | os.PathLike, method: str = "adaptive",
                  params: LabelParams = LabelParams(),
                  pm: pluggy.PluginManager | None = None) -> dict[str, Any]:
    """Compute and write ``/labels/<method>`` of one episode (atomic replace, also of broken old
    labels); a summary dict."""
    ep = load_episode(path, skip_labels={method})
    with _naming(path):
        arrays, attrs = compute_labels(ep, method, params, pm)
    write_labels(path, method, arrays, attrs)
    return _summary(path, arrays)


@contextlib.contextmanager
def _naming(path: str | os.PathLike) -> Iterator[None]:
    """Prefix the file to a ``ValueError`` raised while working on it (a plug-in's bad answer,
    a malformed prior); :class:`DemoFormatError` already names it."""
    try:
        yield
    except DemoFormatError:
        raise
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def label_dir(directory: str | os.PathLike, method: str = "adaptive",
              params: LabelParams = LabelParams(),
              pm: pluggy.PluginManager | None = None) -> dict[str, Any]:
    """Label every episode of ``directory`` with ``method`` (all computed before any is written;
    each write is atomic); returns ``{dir, method, episodes, labels, modes, files}`` (mode counts
    summed over episodes). Existing ``method`` labels are replaced, broken ones included (they
    are not read); broken labels of another method stop the run, naming file and field."""
    if method not in FRAME_METHODS:
        raise ValueError(f"unknown method {method!r}; methods are {list(FRAME_METHODS)}")
    # Compute every episode's labels first: a broken episode or plug-in then writes nothing.
    computed = []
    for p in list_episodes(directory, required=True):
        ep = load_episode(p, skip_labels={method})
        with _naming(p):
            computed.append((p, *compute_labels(ep, method, params, pm)))
    files = []
    for p, arrays, attrs in computed:
        write_labels(p, method, arrays, attrs)
        files.append(_summary(p, arrays))
    modes: dict[str, int] = dict.fromkeys(MODES, 0)
    for f in files:
        for k, v in f["modes"].items():
            modes[k] += v
    return {"dir": str(directory), "method": method, "episodes": len(files),
            "labels": sum(f["labels"] for f in files), "modes": modes, "files": files}


# -- evaluation -----------------------------------------------------------------------------------
def _control_axis_error(R: np.ndarray, gt_R: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """Sign-aware angle (deg) between the recovered and the true force-control axis per row."""
    axis = np.array([GT_CONTROL_AXIS.get(str(k), 2) for k in kind], dtype=int)
    rows = np.arange(len(R))
    return axis_angle_deg(R[rows, :, axis], gt_R[rows, :, axis])


def _gt_power_split(f: np.ndarray, v: np.ndarray, gt_R: np.ndarray,
                    kind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per contact patch, the power (W) on the ground truth's force-controlled translational axes
    (the structural residual ``W*^T xi_c``: z, or y and z for ``insertion_axis``) and on its
    position-controlled ones (the dissipative residual ``W_c^T xi*``), as absolute values."""
    fi, vi = _in_frame(gt_R, f), _in_frame(gt_R, v)
    per_axis = fi * vi  # (L, 3) W
    force_axes = np.zeros((len(f), 3), dtype=bool)
    force_axes[:, 2] = True
    force_axes[:, 1] = np.array([str(k) == "insertion_axis" for k in kind], dtype=bool)
    structural = np.abs(np.where(force_axes, per_axis, 0.0).sum(axis=1))
    dissipative = np.abs(np.where(force_axes, 0.0, per_axis).sum(axis=1))
    return structural, dissipative


def evaluate_episode(ep: Episode, methods: Iterable[str] = tuple(FRAME_METHODS),
                     params: LabelParams = LabelParams(),
                     pm: pluggy.PluginManager | None = None) -> dict[str, Any]:
    """The contact patches of ``ep``: ``{"patches": {t, phase, kind, expected (mode of the
    scripted phase, "" if none), force_n (|f| of the patch), power_source (the hook's answer),
    structural_w, dissipative_w (:func:`_gt_power_split`)}, "methods": {name: {error_deg,
    mode}}}``, all arrays over the same contact patches."""
    es = episode_signals(ep, params, pm)
    c = es.gt_kind != GT_NONE
    sig = es.signals
    st, di = _gt_power_split(sig.f[c], sig.v[c], es.gt_R[c], es.gt_kind[c])
    patches = {"t": es.t[c], "phase": es.phase[c], "kind": es.gt_kind[c],
               "expected": np.array([expected_mode(ep.task, p) or "" for p in es.phase[c]],
                                    dtype=str),
               "force_n": np.linalg.norm(sig.f[c], axis=1), "power_source": sig.power_source[c],
               "structural_w": st, "dissipative_w": di}
    out: dict[str, Any] = {}
    for m in methods:
        arrays, _ = compute_labels(ep, m, params, pm, es)
        out[m] = {"error_deg": _control_axis_error(arrays["R_world"][c], es.gt_R[c],
                                                   es.gt_kind[c]),
                  "mode": arrays["mode"][c]}
    return {"patches": patches, "methods": out}


def _stats(err: np.ndarray, mode: np.ndarray, expected: np.ndarray) -> dict[str, Any]:
    has = expected != ""
    agree = float(np.mean(mode[has] == expected[has])) if has.any() else None
    if len(err) == 0:
        return {"patches": 0, "median_deg": None, "mean_deg": None, "p90_deg": None,
                "failure_rate": None, "mode_agreement": agree, "mode_patches": int(has.sum())}
    return {"patches": int(len(err)), "median_deg": round(float(np.median(err)), 3),
            "mean_deg": round(float(np.mean(err)), 3),
            "p90_deg": round(float(np.percentile(err, 90)), 3),
            "failure_rate": round(float(np.mean(err > FAILURE_DEG)), 4),
            "mode_agreement": None if agree is None else round(agree, 4),
            "mode_patches": int(has.sum())}


def _method_summary(err: np.ndarray, mode: np.ndarray, pt: Mapping[str, np.ndarray],
                    free_force_n: float) -> dict[str, Any]:
    """Overall, ``loaded`` (|f| >= free_force_n), per task and per ``task/phase`` statistics."""
    out = _stats(err, mode, pt["expected"])
    loaded = pt["force_n"] >= free_force_n
    out["loaded"] = _stats(err[loaded], mode[loaded], pt["expected"][loaded])
    out["tasks"], out["phases"] = {}, {}
    for task in sorted(set(pt["task"].tolist())):
        sel = pt["task"] == task
        out["tasks"][task] = _stats(err[sel], mode[sel], pt["expected"][sel])
    for key in sorted(set(pt["task_phase"].tolist())):
        sel = pt["task_phase"] == key
        out["phases"][key] = _stats(err[sel], mode[sel], pt["expected"][sel])
    return out


def _power_sources(pt: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """Per ``task/phase``: the power source the hook gave (``used``), and the one the ground
    truth implies (``gt_implied``: the residual that dominates the power on most of the phase's
    patches, :func:`_gt_power_split`), with the fraction of structural-dominated patches and both
    mean powers (mW)."""
    out = {}
    for key in sorted(set(pt["task_phase"].tolist())):
        sel = pt["task_phase"] == key
        st, di = pt["structural_w"][sel], pt["dissipative_w"][sel]
        frac = float(np.mean(st > di))
        used = sorted(set(pt["power_source"][sel].tolist()))
        out[key] = {"used": used[0] if len(used) == 1 else used,
                    "gt_implied": "structural" if frac >= 0.5 else "dissipative",
                    "structural_dominant_fraction": round(frac, 4),
                    "structural_mw": round(1e3 * float(st.mean()), 3),
                    "dissipative_mw": round(1e3 * float(di.mean()), 3)}
    return out


def evaluate_dir(directory: str | os.PathLike, methods: Sequence[str] = tuple(FRAME_METHODS),
                 params: LabelParams = LabelParams(),
                 pm: pluggy.PluginManager | None = None) -> dict[str, Any]:
    """Compare ``methods`` with the ground-truth frames of every episode of ``directory``.

    Returns ``{dir, episodes, tasks, skipped, failure_deg, control_axis, contact_patches, params,
    power_sources, methods}``; ``methods.<name>`` has ``median_deg``, ``mean_deg``, ``p90_deg``,
    ``failure_rate``, ``mode_agreement``, ``patches``, ``mode_patches``, the same under
    ``loaded`` (contact patches with ``|f| >= free_force_n``: a frame is observable from the
    signals), per task (``tasks.<task>``) and per phase (``phases["<task>/<phase>"]``).
    ``power_sources["<task>/<phase>"]`` compares the power source used with the one the ground
    truth implies. Episodes without ground-truth frames are listed under ``skipped``. Nothing is
    written.
    """
    methods = list(methods)
    if not methods:
        raise ValueError("no methods to evaluate")
    for m in methods:
        if m not in FRAME_METHODS:
            raise ValueError(f"unknown method {m!r}; methods are {list(FRAME_METHODS)}")
    patch_parts: list[dict[str, np.ndarray]] = []
    method_parts: dict[str, list[dict[str, np.ndarray]]] = {m: [] for m in methods}
    tasks: dict[str, int] = {}
    skipped: list[str] = []
    for path in list_episodes(directory, required=True):
        ep = load_episode(path)
        if ep.gt_frames is None or not ep.gt_frames.valid.any():
            skipped.append(path.name)
            continue
        tasks[ep.task] = tasks.get(ep.task, 0) + 1
        with _naming(path):
            res = evaluate_episode(ep, methods, params, pm)
        pt = res["patches"]
        pt["task"] = np.full(len(pt["t"]), ep.task, dtype=object)
        pt["task_phase"] = np.array([f"{ep.task}/{p}" for p in pt["phase"]], dtype=object)
        patch_parts.append(pt)
        for m in methods:
            method_parts[m].append(res["methods"][m])
    if not patch_parts:
        raise ValueError(f"{directory}: no episode has ground-truth frames to evaluate against")
    pt = {k: np.concatenate([p[k] for p in patch_parts]) for k in patch_parts[0]}
    pt = {k: (v.astype(str) if v.dtype.kind in "OU" else v) for k, v in pt.items()}
    summaries = {}
    for m in methods:
        err = np.concatenate([r["error_deg"] for r in method_parts[m]])
        mode = np.concatenate([r["mode"] for r in method_parts[m]]).astype(str)
        summaries[m] = _method_summary(err, mode, pt, params.modes.free_force_n)
    return {"dir": str(directory), "episodes": sum(tasks.values()), "tasks": tasks,
            "skipped": skipped, "failure_deg": FAILURE_DEG,
            "control_axis": {"default": "z", **{k: _AXIS_NAMES[v] for k, v in
                                                GT_CONTROL_AXIS.items()}},
            "contact_patches": int(len(pt["t"])),
            "params": {t: params.provenance(t) for t in tasks},
            "power_sources": _power_sources(pt), "methods": summaries}


# -- plot -------------------------------------------------------------------------------------------
_MODE_COLOURS = {"free": "0.85", "surface": "tab:blue", "insertion": "tab:orange",
                 "rotation": "tab:green"}


def _mode_band(ax, t: np.ndarray, modes: Sequence[str], y: float, dt: float) -> None:
    for mode, colour in _MODE_COLOURS.items():
        sel = np.asarray(modes) == mode
        if sel.any():
            ax.broken_barh([(float(ti) - dt / 2, dt) for ti in t[sel]], (y, 0.8), color=colour,
                           label=mode, linewidth=0)


def plot_frames(path: str | os.PathLike, out_png: str | os.PathLike, method: str = "adaptive",
                params: LabelParams = LabelParams(),
                pm: pluggy.PluginManager | None = None) -> Path:
    """Figure of one episode: the recovered (solid) and ground-truth (dashed) IF z and x axes
    (world components) over time, the force-control-axis error (deg, failure line at 20 deg), and
    bands of the recovered modes and of the scripted phases' modes (on ground-truth contact).
    Uses the stored ``/labels/<method>`` when present, else computes them (nothing is written).
    PNG, written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = load_episode(path)
    with _naming(path):
        es = episode_signals(ep, params, pm)
    if method in ep.labels and "R_world" in ep.labels[method].arrays:
        lab = ep.labels[method].arrays
        t, R, modes = lab["t"], lab["R_world"], np.char.decode(np.asarray(lab["mode"], "S"))
        source = f"stored labels/{method}"
    else:
        if method not in FRAME_METHODS:
            raise ValueError(f"unknown method {method!r}; methods are {list(FRAME_METHODS)}")
        arrays, _ = compute_labels(ep, method, params, pm, es)
        t, R, modes, source = arrays["t"], arrays["R_world"], arrays["mode"], "computed"
    kind, gt_R = _gt_at(ep, t, params.rate_hz)
    contact = kind != GT_NONE
    err = np.full(len(t), np.nan)
    if contact.any():
        err[contact] = _control_axis_error(R[contact], gt_R[contact], kind[contact])
    phase = phases_at(ep.stage_events, t)
    expected = [expected_mode(ep.task, p) or "" if c else ""
                for p, c in zip(phase, contact, strict=True)]

    fig = Figure(figsize=(11, 9), layout="constrained")
    FigureCanvasAgg(fig)
    ax_z, ax_x, ax_e, ax_m = fig.subplots(4, 1, sharex=True,
                                          gridspec_kw={"height_ratios": [3, 3, 2, 1.2]})
    for ax, col, name in ((ax_z, 2, "z (wrench intent)"), (ax_x, 0, "x (motion intent)")):
        for i, c in enumerate("xyz"):
            ax.plot(t, R[:, i, col], color=f"C{i}", lw=1.0, label=f"recovered {c}")
            ax.plot(t, gt_R[:, i, col], color=f"C{i}", lw=1.4, ls="--", label=f"ground truth {c}")
        ax.set_ylabel(f"IF {name}\nworld components")
        ax.set_ylim(-1.1, 1.1)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=6)
    ax_e.plot(t, err, "k", lw=1.0)
    ax_e.axhline(FAILURE_DEG, color="tab:red", ls=":", lw=1.0, label=f"failure > {FAILURE_DEG:g} deg")
    ax_e.set_ylabel("force-control axis\nerror [deg]")
    ax_e.grid(alpha=0.3)
    ax_e.legend(loc="upper right", fontsize=7)
    dt = 1.0 / params.rate_hz
    _mode_band(ax_m, t, modes, 1.1, dt)
    _mode_band(ax_m, t, expected, 0.1, dt)
    handles = {h.get_label(): h for h in ax_m.get_children() if h.get_label() in _MODE_COLOURS}
    ax_m.legend(handles.values(), handles.keys(), loc="upper right", fontsize=7, ncol=4)
    ax_m.set_yticks([0.5, 1.5], ["scripted phase\n(GT contact)", f"{method} mode"])
    ax_m.set_ylim(0, 2)
    ax_m.set_xlabel("t [s] from episode start")
    ax_m.set_xlim(float(t[0]), float(t[-1]))
    med = np.nanmedian(err) if contact.any() else float("nan")
    fig.suptitle(f"{ep.path.name}: {ep.task}, interaction frame by {method} ({source}); "
                 f"median force-axis error {med:.1f} deg over {int(contact.sum())} contact "
                 f"patches", fontsize=10)
    return save_figure_atomic(fig, out_png)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(result: Mapping[str, Any]) -> str:
    """One-line JSON of a result of this module (numpy scalars converted)."""
    return json.dumps(result, default=_json_default)
