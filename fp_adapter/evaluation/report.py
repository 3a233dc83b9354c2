"""Evaluation report: the paper's tables, rebuilt from the JSON results of ``fp-adapter eval``.

Input: one JSON object per run in ``RESULTS_DIR/<name>.json`` (the keys of
:class:`fp_adapter.evaluation.results.EvalResult`, checked by it: :func:`validate_result`). Runs that
agree on task, backend, method, policy, privileged, local-policy labels, local-policy training backend,
object variant and disturbance are pooled (:func:`group_results`): their ``per_trial`` lists are
concatenated and every figure (stage means, confidence intervals, success counts, pushed distance,
forces) is recomputed from the pooled trials, never averaged from the runs' summaries. Different
local checkpoints trained with the same label method therefore pool (they are listed per run).

Scores are fractions in [0, 1]: accumulated stage-wise success per trial, 0.5 for a half-credit
partial ("flip", "plug in"), as in the paper. Tables print them in %.

Confidence intervals (:func:`ci95`) follow the paper's supplementary table (checked against its
numbers: 20 trials with 18 full and 2 half credits give 95.0 +- 7.2 %, 10 trials with 8
successes 80.0 +- 30.2 %): ``mean +- t_{n-1, 0.975} s / sqrt(n)`` with ``s`` the sample standard
deviation (ddof = 1), the interval clipped to [0, 1]. Tables print the unclipped half-width
after "+-" like the paper ("10.0 +- 22.6" is the interval [0, 32.6] %).

Sections (each skipped when no result applies): stage-wise success (Table II), final stage with
95 % CI, force regulation on push-and-flip (pushed distance), scheduler for vision-only
policies, IF-recovery ablation (label methods), contact robustness under disturbances,
generalisation to unseen objects ("k/n" full successes), cross-simulator transfer of the local
policy, notes (repeated seeds, summaries that disagree with their trials, runs no table shows)
and an index of all runs. Every table row names its runs (``R<i>``, numbered in input order) and
each table has a collapsible list of those runs' command lines.
"""

from __future__ import annotations

import html
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from fp_adapter.evaluation.results import FLIP, EvalResult, is_zero_force
from fp_adapter.methods import RUN_METHODS
from fp_adapter.runtime.router import GLOBAL_MOTION

__all__ = [
    "ci95",
    "ci95_halfwidth",
    "validate_result",
    "load_results",
    "Group",
    "group_results",
    "is_nominal",
    "row_label",
    "task_order",
    "task_title",
    "build_report",
    "write_report",
]

METHOD_TITLES = {"global": "Global (sequential)", "global+scheduler": "Global + scheduler",
                 "force-policy": "Force Policy"}
TASK_ORDER = ("push-and-flip", "plug", "scrape-easy", "scrape-hard")
TASK_TITLES = {"push-and-flip": "Push and Flip", "plug": "Plug in EV Charger",
               "scrape-easy": "Scrape (Easy)", "scrape-hard": "Scrape (Hard)"}
DEFAULT_VARIANT = "default"
# Label methods other than the paper's adaptive IF recovery are named in the row ("wrench labels").
REFERENCE_LABELS = (None, "adaptive")
_STORED_TOL = 6e-4  # summaries are rounded to 4 decimals; larger gaps are reported in the notes

# ---------------------------------------------------------------------------------------------
# Confidence interval
# ---------------------------------------------------------------------------------------------
def _scores(scores: Sequence[float]) -> np.ndarray:
    """Scores as a float array; raises ``ValueError`` when empty, non-finite or outside [0, 1]."""
    x = np.asarray(list(scores), dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError("ci95 needs at least one score")
    if not np.all(np.isfinite(x)) or x.min() < 0.0 or x.max() > 1.0:
        raise ValueError("scores must be finite fractions in [0, 1]")
    return x


def ci95_halfwidth(scores: Sequence[float]) -> float:
    """Half-width ``t_{n-1, 0.975} s / sqrt(n)`` of the 95 % CI (fraction, unclipped); ``s`` is the
    sample standard deviation (ddof = 1). NaN for one score (the spread is undefined)."""
    x = _scores(scores)
    n = x.size
    if n == 1:
        return math.nan
    return float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n))


def ci95(scores: Sequence[float]) -> tuple[float, float]:
    """95 % confidence interval ``(lo, hi)`` of the mean of per-trial scores in [0, 1].

    ``mean +- t_{n-1, 0.975} s / sqrt(n)`` (Student t, ``s`` with ddof = 1), clipped to [0, 1], as
    in the paper. All scores equal gives ``(mean, mean)``. One score gives ``(0.0, 1.0)``: with
    no spread estimate the interval is undefined, and the whole score range says so instead of a
    zero-width interval that would claim certainty. Raises ``ValueError`` for no scores or
    scores outside [0, 1].
    """
    x = _scores(scores)
    if x.size == 1:
        return 0.0, 1.0
    m, h = float(x.mean()), ci95_halfwidth(x)
    return max(0.0, m - h), min(1.0, m + h)


# ---------------------------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------------------------
def validate_result(r: Any, where: str = "result") -> None:
    """Raise ``ValueError("<where>: <field>: <reason>")`` unless ``r`` is a well-formed result
    (:meth:`fp_adapter.evaluation.results.EvalResult.from_json`, the one schema of a result) written by
    ``fp-adapter eval`` (its ``command``, which every table lists, is required here)."""
    res = EvalResult.from_json(r, where)
    if res.command is None:
        raise ValueError(f"{where}: command: missing")


def load_results(directory: str | os.PathLike) -> list[dict]:
    """Validated results of ``directory/*.json`` (hidden files skipped), in file-name order.

    Each dict gains ``"_source"``: its file path (str). Raises ``FileNotFoundError`` for a missing
    directory and ``ValueError("<file>: <field>: <reason>")`` for unreadable JSON or a missing /
    mistyped field.
    """
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such results directory")
    out = []
    for p in sorted(q for q in d.glob("*.json") if not q.name.startswith(".") and q.is_file()):
        try:
            r = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: <file>: not readable JSON ({e})") from None
        validate_result(r, str(p))
        r["_source"] = str(p)
        out.append(r)
    return out


# ---------------------------------------------------------------------------------------------
# Pooling
# ---------------------------------------------------------------------------------------------
@dataclass
class Group:
    """Pooled runs of one configuration; every statistic comes from the pooled ``trials``."""

    task: str
    backend: str
    method: str
    policy: str
    privileged: bool
    labels: str | None
    train_backend: str | None
    phi: str | None
    gate_n: float | None
    variant: str
    disturbance: dict | None
    stage_names: tuple[str, ...]
    trials: list[dict] = field(default_factory=list)
    runs: list[int] = field(default_factory=list)  # run ids (1-based input order)
    force_band_n: tuple[float, float] | None = None
    global_motion: bool = False  # router "global-motion": pooled and titled apart

    @property
    def n(self) -> int:
        """Number of pooled trials."""
        return len(self.trials)

    def scores(self, stage: str | None = None) -> list[float]:
        """Per-trial scores of ``stage`` (default: the final stage), fractions."""
        return [float(tr["stages"][stage or self.stage_names[-1]]) for tr in self.trials]

    def mean(self, stage: str | None = None) -> float:
        """Mean score of ``stage`` (default final), fraction."""
        return float(np.mean(self.scores(stage)))

    @property
    def successes(self) -> int:
        """Trials that completed every stage."""
        return sum(bool(tr["success"]) for tr in self.trials)

    @property
    def max_force_n(self) -> float:
        """Largest contact-force norm over the pooled trials (N)."""
        return max(float(tr["max_contact_force_n"]) for tr in self.trials)

    def distance_cm(self) -> tuple[float, float, float] | None:
        """Pushed distance d over trials: (mean, sample std with ddof = 1 (0 for one trial), max),
        cm; None when the task has none."""
        d = [tr["pushed_distance_cm"] for tr in self.trials if "pushed_distance_cm" in tr]
        if not d:
            return None
        a = np.asarray(d, dtype=float)
        return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0, float(a.max())

    def in_band(self) -> float | None:
        """Mean in-band fraction over the trials that report one (fraction), else None."""
        v = [tr["in_band_fraction"] for tr in self.trials if tr.get("in_band_fraction") is not None]
        return float(np.mean(v)) if v else None


def _policy(r: Mapping[str, Any]) -> str:
    """The policy a row names: ``policy_label`` (the reference / installed name or the plug-in
    file's stem) where the result has it, else ``policy`` (older results); ``(zero force)``
    appended for the zero-force ablation (``policy_options``), which is its own configuration."""
    name = str(r.get("policy_label") or r["policy"])
    return f"{name} (zero force)" if is_zero_force(r.get("policy_options")) else name


def _phi(r: Mapping[str, Any]) -> str | None:
    """The phi the local policy was fed: ``phi_source`` where recorded, else the checkpoint's
    ``local_phi`` (older results); ``derived`` by default for force-policy."""
    if r["method"] != "force-policy":
        return None
    return str(r.get("phi_source") or r.get("local_phi") or "derived")


def _group_key(r: Mapping[str, Any]) -> tuple:
    phi = _phi(r)
    return (r["task"], r["backend"], r["method"], _policy(r), r["privileged"], r["local_labels"],
            r["local_train_backend"], phi, r.get("contact_gate_n"), r["variant"],
            json.dumps(r["disturbance"], sort_keys=True), r.get("router") == GLOBAL_MOTION)


def group_results(results: Sequence[Mapping[str, Any]]) -> list[Group]:
    """Pool ``results`` (validated here) into :class:`Group` objects, in first-seen order.

    Run ``i`` of ``results`` gets id ``i + 1``. Raises ``ValueError`` when runs of one task
    disagree on its stage names (order included).
    """
    groups: dict[tuple, Group] = {}
    task_stages: dict[str, tuple[tuple[str, ...], int]] = {}
    for i, r in enumerate(results):
        where = str(r.get("_source", f"result {i + 1}")) if isinstance(r, Mapping) else str(i)
        validate_result(r, where)
        names, first = task_stages.setdefault(r["task"], (tuple(r["stage_names"]), i + 1))
        if names != tuple(r["stage_names"]):
            raise ValueError(f"{where}: stage_names: {r['stage_names']} differ from "
                             f"{list(names)} of run R{first} on the same task")
        key = _group_key(r)
        g = groups.get(key)
        if g is None:
            g = groups[key] = Group(
                task=r["task"], backend=r["backend"], method=r["method"], policy=_policy(r),
                privileged=r["privileged"], labels=r["local_labels"],
                train_backend=r["local_train_backend"],
                phi=_phi(r),
                gate_n=r.get("contact_gate_n"),
                variant=r["variant"],
                disturbance=r["disturbance"], stage_names=names,
                global_motion=r.get("router") == GLOBAL_MOTION)
        g.trials.extend(r["per_trial"])
        g.runs.append(i + 1)
        if g.force_band_n is None and r.get("force_band_n") is not None:
            g.force_band_n = (float(r["force_band_n"][0]), float(r["force_band_n"][1]))
    return list(groups.values())


# ---------------------------------------------------------------------------------------------
# Formatting
# ---------------------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return f"{100.0 * x:.1f}%"


def _pm(scores: Sequence[float]) -> str:
    """``"95.0 ± 7.2"`` in % (paper style), ``"100.0 ± –"`` for one trial."""
    h = ci95_halfwidth(scores)
    hw = "–" if math.isnan(h) else f"{100.0 * h:.1f}"
    return f"{100.0 * float(np.mean(scores)):.1f} ± {hw}"


def _opt(x: float | None, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _method_title(g: Group) -> str:
    t = METHOD_TITLES[g.method]
    if g.phi not in (None, "derived"):
        t = f"{t} (φ of {g.phi})"
    if g.gate_n:
        t = f"{t} (contact gate {g.gate_n:g} N)"
    if g.global_motion:
        t = f"{t} (global motion)"
    return t if g.labels in REFERENCE_LABELS else f"{t} ({g.labels} labels)"


def _policy_title(g: Group) -> str:
    return g.policy + (" †" if g.privileged else "")


def row_label(g: Group) -> str:
    """Short label of a group's method row: ``"Force Policy / vision-global (pybullet)"``."""
    return f"{_method_title(g)} / {_policy_title(g)} ({g.backend})"


def task_order(tasks: set[str]) -> list[str]:
    """The paper's task order, then unknown tasks alphabetically."""
    return [t for t in TASK_ORDER if t in tasks] + sorted(tasks - set(TASK_ORDER))


def task_title(task: str) -> str:
    """Display name of a task id (the id itself when unknown)."""
    return TASK_TITLES.get(task, task)


def _label_rank(labels: str | None) -> tuple[int, str]:
    return (0 if labels in REFERENCE_LABELS else 1, labels or "")


def _row_key(g: Group) -> tuple:
    """Sort/identity key of a table row: method order, policy, labels, backend."""
    return (RUN_METHODS.index(g.method), g.policy, g.privileged, _label_rank(g.labels),
            g.phi or "derived", g.gate_n or 0.0, g.train_backend or "", g.backend,
            g.global_motion)


def _describe_disturbance(d: Mapping[str, Any]) -> str:
    f = [float(v) for v in d["force"]]
    vec = ", ".join(f"{v:g}" for v in f)
    return (f"{math.hypot(*f):.1f} N [{vec}] on {d['link']}, {float(d['duration_s']):g} s, "
            f"{d['trigger']} +{float(d['delay_s']):g} s")


@dataclass
class Table:
    """One report table: title, one-line caption, header, rows (cells), run ids per row."""

    title: str
    caption: str
    header: list[str]
    rows: list[list[str]]
    row_runs: list[list[int]]


def _run_refs(ids: Sequence[int]) -> str:
    return ", ".join(f"R{i}" for i in sorted(set(ids)))


def _render(t: Table, runs: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table with a Runs column and a collapsible list of the runs' commands."""
    head = [*t.header, "Runs"]
    lines = [f"## {t.title}", "", t.caption, "",
             "| " + " | ".join(_cell(h) for h in head) + " |",
             "|" + ":--|" * len(head)]
    for row, ids in zip(t.rows, t.row_runs, strict=True):
        lines.append("| " + " | ".join(_cell(c) for c in [*row, _run_refs(ids)]) + " |")
    used = sorted({i for ids in t.row_runs for i in ids})
    lines += ["", f"<details><summary>Commands ({_run_refs(used)})</summary>", ""]
    for i in used:
        r = runs[i - 1]
        src = html.escape(Path(str(r.get("_source", f"result {i}"))).name)
        local = f", local {html.escape(str(r['local']))}" if r["local"] else ""
        lines.append(f"- R{i} ({src}, {r['trials']} trials from seed {r['seed']}{local}): "
                     f"<code>{html.escape(r['command'])}</code>")
    lines += ["", "</details>", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def is_nominal(g: Group) -> bool:
    """Nominal conditions: default object, no disturbance, local policy trained on this backend."""
    return (g.variant == DEFAULT_VARIANT and g.disturbance is None
            and g.train_backend in (None, g.backend))


def _rows_by(groups: Sequence[Group], key: Callable[[Group], tuple]) -> list[list[Group]]:
    """Groups bucketed by ``key`` (one table row each), rows sorted by :func:`_row_key`."""
    rows: dict[tuple, list[Group]] = {}
    for g in groups:
        rows.setdefault(key(g), []).append(g)
    return [rows[k] for k in sorted(rows, key=lambda k: _row_key(rows[k][0]))]


def _method_row(g: Group) -> tuple:
    return (g.method, g.policy, g.privileged, g.labels, g.phi or "derived", g.gate_n or 0.0,
            g.backend, g.global_motion)


def _by_task(row: Sequence[Group]) -> dict[str, Group]:
    return {g.task: g for g in row}


def _table_stagewise(groups: Sequence[Group]) -> list[Table]:
    main = [g for g in groups if is_nominal(g)]
    if not main:
        return []
    tasks = task_order({g.task for g in main})
    names = {t: next(g.stage_names for g in main if g.task == t) for t in tasks}
    header = ["Method", "Policy", "Backend"] + [f"{task_title(t)}: {s}" for t in tasks
                                               for s in names[t]]
    rows, ids = [], []
    for row in _rows_by(main, _method_row):
        by = _by_task(row)
        cells = [_method_title(row[0]), _policy_title(row[0]), row[0].backend]
        for t in tasks:
            cells += [_pct(by[t].mean(s)) if t in by else "–" for s in names[t]]
        rows.append(cells)
        ids.append([i for g in row for i in g.runs])
    return [Table("Stage-wise success (Table II)",
                  "Accumulated stage-wise success per trial (half credit 0.5 for a partial flip /"
                  " plug-in), averaged over the pooled trials; default objects, no disturbance.",
                  header, rows, ids)]


def _table_final_ci(groups: Sequence[Group]) -> list[Table]:
    main = [g for g in groups if is_nominal(g)]
    if not main:
        return []
    tasks = task_order({g.task for g in main})
    header = ["Method", "Policy", "Backend"] + [task_title(t) for t in tasks]
    rows, ids = [], []
    for row in _rows_by(main, _method_row):
        by = _by_task(row)
        cells = [_method_title(row[0]), _policy_title(row[0]), row[0].backend]
        cells += [f"{_pm(by[t].scores())} (n={by[t].n})" if t in by else "–" for t in tasks]
        rows.append(cells)
        ids.append([i for g in row for i in g.runs])
    return [Table("Final-stage success with 95% CI",
                  "Final-stage success in %, ± t_{n-1,0.975}·s/√n (s with ddof 1); the interval"
                  " itself is clipped to [0, 100]% as in the paper; – for a single trial.",
                  header, rows, ids)]


def _table_force_regulation(groups: Sequence[Group]) -> list[Table]:
    flip = sorted((g for g in groups if is_nominal(g) and g.task == FLIP), key=_row_key)
    if not flip:
        return []
    rows, ids = [], []
    for g in flip:
        d = g.distance_cm()
        mean, std, mx = d if d is not None else (None, None, None)
        rows.append([_method_title(g), _policy_title(g), g.backend, str(g.n), _opt(mean, ".2f"),
                     _opt(std, ".2f"), _opt(mx, ".2f"), f"{g.max_force_n:.1f}",
                     _opt(None if g.in_band() is None else 100 * g.in_band(), ".1f"),
                     "–" if g.force_band_n is None else "{:.1f}–{:.1f}".format(*g.force_band_n)])
        ids.append(g.runs)
    return [Table("Force regulation on Push and Flip",
                  "Pushed distance d of the heavy object (cm, lower is better; mean, std with "
                  "ddof 1, max over trials), largest contact-force norm (N) and % of contact time"
                  " inside the demos' force band.",
                  ["Method", "Policy", "Backend", "n", "avg d (cm)", "std d (cm)", "max d (cm)",
                   "max |f| (N)", "in band (%)", "band (N)"], rows, ids)]


def _table_scheduler(groups: Sequence[Group]) -> list[Table]:
    vis = sorted((g for g in groups if is_nominal(g) and g.task == FLIP
                  and g.method in ("global", "global+scheduler")),
                 key=lambda g: (g.policy, g.privileged, g.backend, RUN_METHODS.index(g.method)))
    if not vis:
        return []
    names = vis[0].stage_names
    rows, ids = [], []
    for g in vis:
        d = g.distance_cm()
        rows.append([_policy_title(g), g.backend, "✓" if g.method == "global+scheduler" else "",
                     *[_pct(g.mean(s)) for s in names], _opt(d[0] if d else None, ".2f")])
        ids.append(g.runs)
    return [Table("Scheduler for vision-only policies (Push and Flip)",
                  "The global policy alone, sequential execution vs the asynchronous scheduler "
                  "(DTW waypoint dropout, acceleration-continuous planning); avg d in cm.",
                  ["Policy", "Backend", "w/ Scheduler?", *names, "avg d (cm)"], rows, ids)]


def _per_task_final_table(sel: Sequence[Group], first: Callable[[Group], list[str]],
                          head: list[str]) -> tuple[list[str], list[list[str]], list[list[int]]]:
    """Rows of ``first(g)`` cells plus final ± CI per task, one row per identical ``first``."""
    tasks = task_order({g.task for g in sel})
    buckets: dict[tuple, list[Group]] = {}
    for g in sorted(sel, key=_row_key):
        buckets.setdefault(tuple(first(g)), []).append(g)
    rows, ids = [], []
    for cells, row in buckets.items():
        by = _by_task(row)
        rows.append([*cells, *[f"{_pm(by[t].scores())} (n={by[t].n})" if t in by else "–"
                               for t in tasks]])
        ids.append([i for g in row for i in g.runs])
    return head + [task_title(t) for t in tasks], rows, ids


def _table_if_ablation(groups: Sequence[Group]) -> list[Table]:
    fp = [g for g in groups if is_nominal(g) and g.method == "force-policy"]
    if len({g.labels for g in fp}) < 2:
        return []
    header, rows, ids = _per_task_final_table(
        fp, lambda g: [_policy_title(g), g.backend, g.labels or "(unknown)"],
        ["Policy", "Backend", "Labels"])
    return [Table("IF-recovery ablation (label methods)",
                  "Force Policy with local policies trained on different interaction-frame labels"
                  " (adaptive IF recovery vs wrench-direction labels); final-stage success % ± "
                  "95% CI.", header, rows, ids)]


def _table_robustness(groups: Sequence[Group]) -> list[Table]:
    dist = sorted((g for g in groups if g.disturbance is not None), key=_row_key)
    if not dist:
        return []
    by_key = {_group_key_of(g): g for g in groups if g.disturbance is None}
    rows, ids = [], []
    for g in dist:
        ref = by_key.get(_group_key_of(g, undisturbed=True))
        ib, rib = g.in_band(), ref.in_band() if ref else None
        rows.append([task_title(g.task), _method_title(g), _policy_title(g), g.backend, g.variant,
                     _describe_disturbance(g.disturbance), f"{_pm(g.scores())} (n={g.n})",
                     f"{_pm(ref.scores())} (n={ref.n})" if ref else "–",
                     f"{g.max_force_n:.1f}", f"{ref.max_force_n:.1f}" if ref else "–",
                     _opt(None if ib is None else 100 * ib, ".1f"),
                     _opt(None if rib is None else 100 * rib, ".1f")])
        ids.append(g.runs + (ref.runs if ref else []))
    return [Table("Contact robustness under disturbances",
                  "Runs with an external force applied during contact next to the same "
                  "configuration without one: final-stage success % ± 95% CI, largest contact-"
                  "force norm (N), % of contact time inside the demos' force band.",
                  ["Task", "Method", "Policy", "Backend", "Variant", "Disturbance",
                   "final (disturbed)", "final (none)", "max |f| (disturbed)", "max |f| (none)",
                   "in band % (disturbed)", "in band % (none)"], rows, ids)]


def _group_key_of(g: Group, undisturbed: bool = False) -> tuple:
    dist = None if undisturbed else g.disturbance
    return (g.task, g.backend, g.method, g.policy, g.privileged, g.labels, g.train_backend,
            g.variant, json.dumps(dist, sort_keys=True), g.global_motion)


def _table_generalisation(groups: Sequence[Group]) -> list[Table]:
    tables = []
    for task in task_order({g.task for g in groups}):
        sel = [g for g in groups if g.task == task and g.disturbance is None
               and g.train_backend in (None, g.backend)]
        variants = sorted({g.variant for g in sel} - {DEFAULT_VARIANT})
        if not variants:
            continue
        cols = ([DEFAULT_VARIANT] if any(g.variant == DEFAULT_VARIANT for g in sel) else [])
        cols += variants
        rows, ids = [], []
        for row in _rows_by(sel, _method_row):
            by = {g.variant: g for g in row}
            rows.append([_method_title(row[0]), _policy_title(row[0]), row[0].backend,
                         *[f"{by[v].successes}/{by[v].n}" if v in by else "–" for v in cols]])
            ids.append([i for g in row for i in g.runs])
        tables.append(Table(f"Generalisation to unseen objects ({task_title(task)})",
                            "Full successes (every stage complete) out of trials per object "
                            "variant, as k/n in the paper's style.",
                            ["Method", "Policy", "Backend", *cols], rows, ids))
    return tables


def _table_cross_sim(groups: Sequence[Group]) -> list[Table]:
    sel = [g for g in groups if g.train_backend is not None and g.variant == DEFAULT_VARIANT
           and g.disturbance is None]
    if not any(g.train_backend != g.backend for g in sel):
        return []
    header, rows, ids = _per_task_final_table(
        sel, lambda g: [f"{g.train_backend} → {g.backend}", _method_title(g), _policy_title(g)],
        ["Local trained → evaluated", "Method", "Policy"])
    return [Table("Cross-simulator transfer of the local policy",
                  "Final-stage success % ± 95% CI with the local force policy trained on demos of"
                  " one simulator and evaluated in another (same-simulator rows for reference).",
                  header, rows, ids)]


TABLE_BUILDERS: tuple[Callable[[Sequence[Group]], list[Table]], ...] = (
    _table_stagewise, _table_final_ci, _table_force_regulation, _table_scheduler,
    _table_if_ablation, _table_robustness, _table_generalisation, _table_cross_sim)


# ---------------------------------------------------------------------------------------------
# Notes and index
# ---------------------------------------------------------------------------------------------
def _repeated_seeds(g: Group) -> list[int]:
    seen: dict[int, int] = {}
    for tr in g.trials:
        seen[tr["seed"]] = seen.get(tr["seed"], 0) + 1
    return sorted(s for s, c in seen.items() if c > 1)


def _summary_mismatch(r: Mapping[str, Any]) -> list[str]:
    """Stored stage means that disagree with the run's own per_trial scores."""
    out = []
    for s in r["stage_names"]:
        m = float(np.mean([tr["stages"][s] for tr in r["per_trial"]]))
        if abs(m - float(r["stages"][s])) > _STORED_TOL:
            out.append(f"{s} stored {r['stages'][s]:g} vs per_trial {m:.4f}")
    return out


def _notes(groups: Sequence[Group], runs: Sequence[Mapping[str, Any]], shown: set[int]) -> str:
    notes = []
    if any(g.privileged for g in groups):
        notes.append("† privileged policy: reads simulator state (not a vision policy).")
    for g in groups:
        rep = _repeated_seeds(g)
        if rep and len(g.runs) > 1:
            notes.append(f"{_run_refs(g.runs)} pool repeated seeds {rep[:10]}"
                         f"{' ...' if len(rep) > 10 else ''}: deterministic reruns count twice "
                         "and narrow the CI.")
    for i, r in enumerate(runs, start=1):
        fell_back = sum("local_fallback" in tr for tr in r["per_trial"])
        if fell_back:
            notes.append(f"R{i}: {fell_back} trial(s) whose local policy never produced a valid "
                         f"output, scored as failures of {r['method']}.")
        if r.get("local_inference_errors"):
            notes.append(f"R{i}: {r['local_inference_errors']} local inference error(s).")
        if r.get("policy_stops"):
            notes.append(f"R{i}: {r['policy_stops']} trial(s) stopped by a failing policy.")
        if r.get("seed_warning"):
            notes.append(f"R{i}: {r['seed_warning']}.")
        bad = _summary_mismatch(r)
        if bad:
            notes.append(f"R{i}: summary disagrees with its trials ({'; '.join(bad)}); tables use"
                         " the trials.")
    hidden = [i for i in range(1, len(runs) + 1) if i not in shown]
    if hidden:
        notes.append(f"Runs in no table (no applicable section): {_run_refs(hidden)}.")
    return "" if not notes else "## Notes\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"


def _index(runs: Sequence[Mapping[str, Any]]) -> str:
    lines = ["## Run index", "", "| Run | File | Task | Backend | Method | Policy | Labels | "
             "Variant | Disturbed | n | Seed | Wall (s) |", "|" + ":--|" * 12]
    for i, r in enumerate(runs, start=1):
        cells = [f"R{i}", Path(str(r.get("_source", "-"))).name, r["task"], r["backend"],
                 r["method"], _policy(r), r["local_labels"] or "–", r["variant"],
                 "yes" if r["disturbance"] else "no", str(r["trials"]), str(r["seed"]),
                 f"{float(r['wall_s']):.0f}"]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def build_report(results: list[dict]) -> str:
    """Markdown report of ``results`` (dicts as :func:`load_results` returns; validated here).

    Sections and their filters: module docstring. Raises ``ValueError`` for an invalid result
    or for no results at all.
    """
    if not results:
        raise ValueError("no results to report")
    groups = group_results(results)
    tables = [t for build in TABLE_BUILDERS for t in build(groups)]
    shown = {i for t in tables for ids in t.row_runs for i in ids}
    n_trials = sum(g.n for g in groups)
    parts = ["# Force Policy evaluation report", "",
             f"{len(results)} runs, {len(groups)} configurations, {n_trials} trials. Scores are "
             "accumulated stage-wise success (half credit 0.5); duplicate configurations are "
             "pooled trial by trial.", ""]
    parts += [_render(t, results) for t in tables]
    notes = _notes(groups, results, shown)
    if notes:
        parts.append(notes)
    parts.append(_index(results))
    return "\n".join(parts)


def write_report(results_dir: str | os.PathLike, out_path: str | os.PathLike) -> Path:
    """Load ``results_dir`` (:func:`load_results`), build the report and write it atomically to
    ``out_path`` (markdown); returns the path. Raises ``ValueError`` when there are no results."""
    results = load_results(results_dir)
    if not results:
        raise ValueError(f"{results_dir}: no result files (*.json)")
    from fp_adapter.atomic_io import atomic_write

    return atomic_write(out_path, build_report(results).encode("utf-8"))
