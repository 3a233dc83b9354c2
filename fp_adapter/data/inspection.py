"""``fp-adapter inspect``: a JSON-ready summary of a directory of episodes (:func:`inspect_dir`:
stream rates, durations, parameters, stages, invalid files, temp files, schema versions) and the
layouts recorded twice (:func:`duplicate_seeds`)."""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Sequence
from typing import Any

import numpy as np

from fp_adapter.data.reader import Episode, list_episodes, list_temp_files, load_episode
from fp_adapter.data.schema import DemoFormatError

__all__ = ["inspect_dir", "duplicate_seeds"]


def _flatten(obj: Any, prefix: str, out: dict[str, list]) -> None:
    """Collect leaf values of nested parameters under dotted / indexed keys."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else k, out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}[{i}]", out)
    else:
        out.setdefault(prefix, []).append(obj)


def _summary(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def _stream_times(ep: Episode) -> dict[str, np.ndarray]:
    streams = {"state": ep.state.t}
    streams.update({f"cameras/{n}": c.t for n, c in ep.cameras.items()})
    if ep.gt_frames is not None:
        streams["gt_frames"] = ep.gt_frames.t
    streams.update({f"labels/{m}": lab.t for m, lab in ep.labels.items()})
    if ep.commands is not None:
        streams["commands"] = ep.commands.t
    return streams


def _stream_stats(times: list[np.ndarray]) -> dict[str, Any]:
    """Rate (median over episodes of (n - 1) / duration), durations, sample counts, worst gap."""
    rates = [(len(t) - 1) / float(t[-1] - t[0]) for t in times if len(t) >= 2 and t[-1] > t[0]]
    spans = [float(t[-1] - t[0]) if len(t) >= 2 else 0.0 for t in times]
    gaps = [float(np.diff(t).max()) for t in times if len(t) >= 2]
    return {
        "rate_hz": statistics.median(rates) if rates else None,
        "rate_hz_range": [min(rates), max(rates)] if rates else None,
        "duration_s": _summary(spans),
        "samples": _summary([len(t) for t in times]),
        "max_gap_s": max(gaps) if gaps else None,
        "count": len(times),
    }


def _parameter_ranges(params: list[dict]) -> dict[str, Any]:
    flat: dict[str, list] = {}
    for p in params:
        _flatten(p, "", flat)
    out: dict[str, Any] = {}
    for k, vals in sorted(flat.items()):
        nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(nums) == len(vals):
            out[k] = {"min": min(nums), "max": max(nums)}
        else:
            out[k] = {"values": sorted({json.dumps(v) if not isinstance(v, str) else v
                                        for v in vals})}
    return out


def inspect_dir(directory: str | os.PathLike) -> dict[str, Any]:
    """JSON-ready summary of the episodes in ``directory``.

    Keys: ``dir``, ``files`` (episode files found), ``episodes`` (valid ones), ``success_rate``
    (None without valid episodes), ``tasks`` and ``backends`` (counts), ``streams`` (per stream:
    ``rate_hz`` = median over episodes of (n - 1) / duration, ``rate_hz_range``, ``duration_s``
    and ``samples`` min/median/max, ``max_gap_s``, ``count`` of episodes having it),
    ``parameters`` (numeric: min/max; others: distinct values), ``stages`` (mean value per stage),
    ``invalid`` ([{file, error}]; an invalid file never stops the scan), ``temp_files``,
    ``schema_versions`` (counts), ``duplicate_seeds`` ([{task, seed, files}]: valid episodes
    of one task recorded with the same layout seed, i.e. the same demonstration twice, which
    could land in both the training and the validation split) and ``without_command_stream``
    ([{file, note}]: episodes of a schema before the command stream). The ``commands`` stream's
    rate is the rate of command changes, not a sampling rate.
    """
    files = list_episodes(directory)
    eps: list[Episode] = []
    invalid = []
    for p in files:
        try:
            eps.append(load_episode(p))
        except (DemoFormatError, OSError) as exc:
            invalid.append({"file": p.name, "error": str(exc)})
    times: dict[str, list[np.ndarray]] = {}
    stage_vals: dict[str, list[float]] = {}
    tasks: dict[str, int] = {}
    backends: dict[str, int] = {}
    for ep in eps:
        for name, t in _stream_times(ep).items():
            times.setdefault(name, []).append(t)
        for k, v in ep.stages.items():
            stage_vals.setdefault(k, []).append(v)
        tasks[ep.task] = tasks.get(ep.task, 0) + 1
        backends[ep.backend] = backends.get(ep.backend, 0) + 1
    return {
        "dir": str(directory),
        "files": len(files),
        "episodes": len(eps),
        "success_rate": sum(ep.success for ep in eps) / len(eps) if eps else None,
        "tasks": tasks,
        "backends": backends,
        "streams": {k: _stream_stats(v) for k, v in times.items()},
        "parameters": _parameter_ranges([ep.meta["parameters"] for ep in eps]),
        "stages": {k: sum(v) / len(v) for k, v in sorted(stage_vals.items())},
        "invalid": invalid,
        "temp_files": [p.name for p in list_temp_files(directory)],
        "schema_versions": {str(v): sum(ep.schema_version == v for ep in eps)
                            for v in sorted({ep.schema_version for ep in eps})},
        "duplicate_seeds": duplicate_seeds(eps),
        "without_command_stream": [{"file": ep.path.name, "note": note}
                                   for ep in eps for note in ep.notes],
    }


def duplicate_seeds(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    """``[{task, seed, files}]`` for every (task, seed) that more than one of ``episodes`` has,
    sorted by task and seed (file names in listing order)."""
    by_key: dict[tuple[str, int], list[str]] = {}
    for ep in episodes:
        by_key.setdefault((ep.task, int(ep.seed)), []).append(ep.path.name)
    return [{"task": task, "seed": seed, "files": files}
            for (task, seed), files in sorted(by_key.items()) if len(files) > 1]
