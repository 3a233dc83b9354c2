"""Evaluation figures: contact-force profiles against the demonstrations' band, success bars.

Force traces of evaluation trials live in ``RESULTS_DIR/traces/<name>/trial_<seed>.npz``
(arrays ``t`` (N,) s at 50 Hz, ``wrench`` (N, 6) robot on environment about the TCP in world
axes ``[f, m]`` (N, N*m), ``authority`` (N,) int8, 1 = local force policy in charge, 0 = global).
Demonstrations are episode files (:mod:`fp_adapter.data.schema`): the 1 kHz ``/state`` stream,
``state.t`` (s from episode start) and ``state.wrench`` in the same convention.

The force band compares like with like: each demonstration's contact-force norm ``|f|`` is put
on a time axis starting at its first contact (``|f| > contact_n``), sampled on a ``dt`` grid by
linear interpolation (the same instants a 50 Hz trace holds; no averaging), and quantiles are
taken across demonstrations at each grid time while at least ``min_demos`` of them still run.
The scalar band ``[lo, hi]`` is the ``q[0]`` / ``q[-1]`` quantile (default 10th / 90th
percentile) of ``|f|`` over all in-contact samples of all demonstrations (raw 1 kHz samples).

Figures use matplotlib's Agg canvas (no display) and are written atomically
(:func:`fp_adapter.atomic_io.save_figure_atomic`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.atomic_io import save_figure_atomic
from fp_adapter.data.reader import list_episodes, load_episode
from fp_adapter.evaluation.report import (
    ci95,
    group_results,
    is_nominal,
    row_label,
    task_order,
    task_title,
)
from fp_adapter.methods import RUN_METHODS

__all__ = [
    "force_band",
    "demo_force_band",
    "in_band_fraction",
    "load_trace",
    "result_traces",
    "plot_force_profiles",
    "plot_stage_bars",
]

SUCCESS_COLOURS = {True: "tab:green", False: "tab:red", None: "tab:blue"}


# ---------------------------------------------------------------------------------------------
# Force band of the demonstrations
# ---------------------------------------------------------------------------------------------
def _force_norm(wrench: np.ndarray) -> np.ndarray:
    """``|f|`` (N) per row of a (N, 6) wrench ``[f, m]`` or a (N, 3) force."""
    w = np.asarray(wrench, dtype=float)
    if w.ndim != 2 or w.shape[1] not in (3, 6):
        raise ValueError(f"wrench must be (N, 6) [f, m] or (N, 3), got shape {w.shape}")
    return np.linalg.norm(w[:, :3], axis=1)


def _first_contact(f: np.ndarray, contact_n: float) -> int | None:
    """Index of the first sample with ``|f| > contact_n`` (N), None without contact."""
    on = f > contact_n
    return int(np.argmax(on)) if on.any() else None


def _check_times(t: np.ndarray, n: int) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] != n or n == 0:
        raise ValueError(f"t must be (N,) with N = {n} > 0 rows, got shape {t.shape}")
    if n > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("t must be strictly increasing (s)")
    return t


def force_band(series: Sequence[tuple[np.ndarray, np.ndarray]], contact_n: float = 1.0,
               dt: float = 0.02, q: Sequence[float] = (0.1, 0.5, 0.9),
               min_demos: int = 3) -> dict[str, Any]:
    """Band of contact-force norms across demonstrations (module docstring).

    ``series``: per demonstration ``(t, f_norm)``, times in s (strictly increasing) and ``|f|``
    in N. Returns ``t_rel`` (s since first contact, grid of step ``dt``), ``lo``, ``med``, ``hi``
    (N; the ``q`` quantiles across demos at each time, only where ``n_running >= min_demos``),
    ``n_running`` (demos still running per grid time), ``n_demos`` (demos with contact),
    ``n_without_contact``, ``band`` (``(lo, hi)`` N over all in-contact samples), ``contact_n``,
    ``dt``, ``q``. Raises ``ValueError`` when no demonstration has contact or ``q`` is not three
    increasing fractions.
    """
    qs = [float(v) for v in q]
    if len(qs) != 3 or not 0.0 <= qs[0] < qs[1] < qs[2] <= 1.0:
        raise ValueError(f"q must be three increasing fractions (lo, median, hi), got {q!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt!r}")
    curves, samples, skipped = [], [], 0
    for t, f in series:
        f = np.asarray(f, dtype=float)
        t = _check_times(t, f.shape[0])
        i0 = _first_contact(f, contact_n)
        if i0 is None:
            skipped += 1
            continue
        tr = t[i0:] - t[i0]
        grid = np.arange(int(math.floor(tr[-1] / dt + 1e-9)) + 1) * dt
        curves.append(np.interp(grid, tr, f[i0:]))
        samples.append(f[f > contact_n])
    if not curves:
        raise ValueError(f"no demonstration has contact (|f| > {contact_n} N)")
    m = np.full((len(curves), max(len(c) for c in curves)), np.nan)
    for k, c in enumerate(curves):
        m[k, :len(c)] = c
    running = np.sum(np.isfinite(m), axis=0)
    keep = running >= min_demos
    qv = np.nanquantile(m[:, keep], qs, axis=0) if keep.any() else np.empty((3, 0))
    allf = np.concatenate(samples)
    return {"t_rel": np.arange(m.shape[1])[keep] * dt, "lo": qv[0], "med": qv[1], "hi": qv[2],
            "n_running": running[keep], "n_demos": len(curves), "n_without_contact": skipped,
            "band": (float(np.quantile(allf, qs[0])), float(np.quantile(allf, qs[2]))),
            "contact_n": float(contact_n), "dt": float(dt), "q": tuple(qs)}


def demo_force_band(demo_dir: str | os.PathLike, contact_n: float = 1.0, dt: float = 0.02,
                    q: Sequence[float] = (0.1, 0.5, 0.9), min_demos: int = 3) -> dict[str, Any]:
    """:func:`force_band` of the episodes in ``demo_dir`` (``state.t`` s, ``|state.wrench[:, :3]|``
    N); adds ``demo_dir``. Raises ``ValueError`` for a directory without episodes."""
    paths = list_episodes(demo_dir, required=True)
    series = []
    for p in paths:
        ep = load_episode(p)
        series.append((ep.state.t, _force_norm(ep.state.wrench)))
    out = force_band(series, contact_n, dt, q, min_demos)
    out["demo_dir"] = str(demo_dir)
    return out


def in_band_fraction(t: np.ndarray, wrench: np.ndarray, band: Sequence[float],
                     contact_n: float = 1.0) -> float:
    """Fraction of contact time (``|f| > contact_n`` N) with ``band[0] <= |f| <= band[1]`` (N).

    ``t`` (N,) s strictly increasing, ``wrench`` (N, 6) ``[f, m]`` or (N, 3). Each sample counts
    for the time to the next one (the last for the step before it), so a uniform trace gives the
    sample fraction. NaN when there is no contact (write it as JSON null).
    """
    f = _force_norm(wrench)
    t = _check_times(t, f.shape[0])
    lo, hi = float(band[0]), float(band[1])
    if not lo <= hi:
        raise ValueError(f"band must be [lo, hi] with lo <= hi (N), got {band!r}")
    step = np.diff(t)
    w = np.append(step, step[-1]) if step.size else np.ones(1)
    on = f > contact_n
    total = float(np.sum(w[on]))
    if total == 0.0:
        return math.nan
    return float(np.sum(w[on & (f >= lo) & (f <= hi)]) / total)


# ---------------------------------------------------------------------------------------------
# Traces
# ---------------------------------------------------------------------------------------------
def load_trace(path: str | os.PathLike, success: bool | None = None) -> dict[str, Any]:
    """A trial's trace file as ``{t, wrench, authority, success, label}``; checks shapes."""
    p = Path(path)
    with np.load(p) as z:
        for key in ("t", "wrench", "authority"):
            if key not in z:
                raise ValueError(f"{p}: {key}: missing array")
        tr = {"t": np.asarray(z["t"], dtype=float), "wrench": np.asarray(z["wrench"], dtype=float),
              "authority": np.asarray(z["authority"])}
    n = tr["t"].shape[0]
    if tr["wrench"].shape != (n, 6) or tr["authority"].shape != (n,):
        raise ValueError(f"{p}: wrench / authority: shapes {tr['wrench'].shape} / "
                         f"{tr['authority'].shape} do not match t ({n},)")
    tr.update(success=success, label=p.stem)
    return tr


def result_traces(results_dir: str | os.PathLike, result: Mapping[str, Any]) -> list[dict]:
    """Traces of ``result``'s trials that exist under ``results_dir/traces/<name>/``, each with
    its trial's success; ``<name>`` is the stem of ``result["_source"]``."""
    name = Path(str(result["_source"])).stem
    d = Path(results_dir) / "traces" / name
    out = []
    for tr in result["per_trial"]:
        p = d / f"trial_{tr['seed']}.npz"
        if p.is_file():
            out.append(load_trace(p, bool(tr["success"])))
    return out


def _as_trace(tr: Mapping[str, Any] | str | os.PathLike) -> dict[str, Any]:
    if isinstance(tr, (str, os.PathLike)):
        return load_trace(tr)
    t = np.asarray(tr["t"], dtype=float)
    auth = tr.get("authority")
    return {"t": t, "wrench": np.asarray(tr["wrench"], dtype=float),
            "authority": np.zeros(t.shape[0], np.int8) if auth is None else np.asarray(auth),
            "success": None if tr.get("success") is None else bool(tr["success"]),
            "label": tr.get("label", "")}


def _intervals(t: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """``(start, width)`` of the runs where ``on`` holds, each run to the next sample's time."""
    if not on.any():
        return []
    edges = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    t_end = np.append(t, t[-1] + step)
    return [(float(t[a]), float(t_end[b] - t[a])) for a, b in zip(starts, ends, strict=True)]


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def _new_figure(figsize: tuple[float, float], **subplots_kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(**subplots_kw)


def _draw_band(ax, band: Mapping[str, Any]) -> None:
    q = band.get("q", (0.1, 0.5, 0.9))
    if len(band["t_rel"]):
        ax.fill_between(band["t_rel"], band["lo"], band["hi"], color="0.6", alpha=0.35,
                        label=f"demos {100 * q[0]:.0f}–{100 * q[2]:.0f}% (n={band['n_demos']})")
        ax.plot(band["t_rel"], band["med"], color="k", ls="--", lw=1.2, label="demos median")
    if band.get("band") is not None:
        for v in band["band"]:
            ax.axhline(v, color="0.3", ls=":", lw=0.9)


def plot_force_profiles(traces: Sequence[Mapping[str, Any] | str | os.PathLike],
                        band: Mapping[str, Any] | None, out_png: str | os.PathLike,
                        title: str, contact_n: float = 1.0) -> Path:
    """Contact-force norm ``|f|`` (N) vs time since first contact (s) for each trial, over the
    demonstrations' band, and the intervals where the local force policy had authority.

    ``traces``: dicts ``{t, wrench, authority?, success?, label?}`` or trace file paths. Lines are
    green / red for success / failure, blue when unknown; traces without contact are counted in
    the title. ``band``: :func:`force_band` output (shaded quantiles, dashed median, dotted
    scalar band) or None. Written atomically; returns ``out_png``.
    """
    items = [_as_trace(tr) for tr in traces]
    if not items and band is None:
        raise ValueError("nothing to plot: no traces and no band")
    fig, (ax, ax_a) = _new_figure((10, 6), nrows=2, sharex=True,
                                  gridspec_kw={"height_ratios": [4, 1]})
    if band is not None:
        _draw_band(ax, band)
    shown, no_contact = 0, 0
    for tr in items:
        f = _force_norm(tr["wrench"])
        i0 = _first_contact(f, contact_n)
        if i0 is None:
            no_contact += 1
            continue
        t_rel = tr["t"] - tr["t"][i0]
        ax.plot(t_rel[i0:], f[i0:], lw=0.7, alpha=0.8, color=SUCCESS_COLOURS[tr["success"]])
        spans = _intervals(t_rel[i0:], np.asarray(tr["authority"])[i0:] == 1)
        ax_a.broken_barh(spans, (shown + 0.1, 0.8), color="tab:orange")
        shown += 1
    for ok in (True, False):
        if any(tr["success"] is ok for tr in items):
            ax.plot([], [], color=SUCCESS_COLOURS[ok], label="success" if ok else "failure")
    ax.set_ylabel("|f| on environment [N]")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8)
    ax_a.set_ylabel("local\nauthority")
    ax_a.set_ylim(0, max(shown, 1))
    ax_a.set_yticks([])
    ax_a.set_xlabel(f"time since first contact (|f| > {contact_n:g} N) [s]")
    extra = f"; {no_contact} trial(s) without contact not shown" if no_contact else ""
    fig.suptitle(f"{title} ({shown} trial(s){extra})", fontsize=10)
    return save_figure_atomic(fig, out_png)


def plot_stage_bars(results: list[dict], out_png: str | os.PathLike,
                    title: str = "Final-stage success (95% CI)") -> Path:
    """Grouped bars of final-stage success (%) per task, one bar per method row (method, policy,
    labels, backend), under nominal conditions (:func:`fp_adapter.evaluation.report.is_nominal`); error
    bars are the clipped 95 % CI (:func:`fp_adapter.evaluation.report.ci95`; a single trial spans 0–100
    %). Written atomically; returns ``out_png``. Raises ``ValueError`` when no result is nominal."""
    groups = [g for g in group_results(results) if is_nominal(g)]
    if not groups:
        raise ValueError("no results under nominal conditions (default object, no disturbance)")
    groups.sort(key=lambda g: (RUN_METHODS.index(g.method), g.policy, g.labels or "", g.backend))
    tasks = task_order({g.task for g in groups})
    labels = list(dict.fromkeys(row_label(g) for g in groups))
    width = 0.8 / len(labels)
    fig, ax = _new_figure((max(7.0, 0.5 * len(tasks) * len(labels) + 2.0), 5.0))
    for k, lab in enumerate(labels):
        xs, ys, err = [], [], [[], []]
        for j, task in enumerate(tasks):
            g = next((g for g in groups if g.task == task and row_label(g) == lab), None)
            if g is None:
                continue
            m = g.mean()
            lo, hi = ci95(g.scores())
            xs.append(j - 0.4 + (k + 0.5) * width)
            ys.append(100 * m)
            err[0].append(100 * (m - lo))
            err[1].append(100 * (hi - m))
        ax.bar(xs, ys, width * 0.95, yerr=err, capsize=3, label=lab, color=f"C{k % 10}")
    ax.set_xticks(range(len(tasks)), [task_title(t) for t in tasks])
    ax.set_ylim(0, 105)
    ax.set_ylabel("final-stage success [%]")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    ax.set_title(title, fontsize=10)
    return save_figure_atomic(fig, out_png)
