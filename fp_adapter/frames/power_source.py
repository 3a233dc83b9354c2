"""Dominant power source of a demonstration patch: the built-in ``fp_classify_power_source``.

The paper (IV-A) cannot read the power source from the signals (supp. II-A: pushing a block
against friction and compressing a spring give the same twist and wrench), so it asks a VLM with
the task description and the first image. fp_adapter makes this a ``firstresult`` pluggy hook
(:func:`fp_adapter.plugins.hookspecs.fp_classify_power_source`); this module is its **default**
implementation, registered last (``trylast``) so that any plug-in (a VLM client, a rule) answers
first. It reads the prior the task declares per phase, ``meta["power_source_prior"]``
(``{phase: "structural" | "dissipative"}``, written by ``fp_adapter_sims.collect`` from the task's
``power_source_prior``; a ``"*"`` key is the default for phases it does not name), and defers
(returns None) when the prior does not cover the phase.

:func:`classify_phases` is what the labeller calls: one hook call per distinct phase of an episode,
each answer validated.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pluggy

from fp_adapter.plugins.hookspecs import hookimpl

__all__ = ["fp_classify_power_source", "classify_phases", "sources_for", "FALLBACK_SOURCE",
           "VALID_SOURCES"]

VALID_SOURCES = ("structural", "dissipative")
#: Used where no implementation answers: wrench first, as TFF and ForceMimic assume.
FALLBACK_SOURCE = "structural"


@hookimpl(trylast=True)
def fp_classify_power_source(task: str, phase: str, description: str, first_image,
                             meta: dict) -> str | None:
    """The task's declared prior for ``phase`` (or its ``"*"`` entry); None if it has none."""
    prior = meta.get("power_source_prior") or {}
    if not isinstance(prior, Mapping):
        return None
    value = prior.get(phase, prior.get("*"))
    return value if value in VALID_SOURCES else None


def classify_phases(phases: Iterable[str], *, task: str, description: str, first_image,
                    meta: Mapping[str, Any], pm: pluggy.PluginManager | None = None,
                    ) -> tuple[dict[str, str], list[str]]:
    """Power source per distinct phase through the hook: ``({phase: source}, [phases for which
    no implementation answered and FALLBACK_SOURCE was used])``.

    ``pm``: the plug-in manager (default: :func:`fp_adapter.plugins.manager.get_plugin_manager`).
    Raises ``ValueError`` when an implementation answers something other than "structural" or
    "dissipative".
    """
    if pm is None:
        from fp_adapter.plugins.manager import get_plugin_manager

        pm = get_plugin_manager()
    out: dict[str, str] = {}
    fallback: list[str] = []
    for phase in dict.fromkeys(str(p) for p in phases):
        res = pm.hook.fp_classify_power_source(task=task, phase=phase, description=description,
                                               first_image=first_image, meta=dict(meta))
        if res is None:
            res = FALLBACK_SOURCE
            fallback.append(phase)
        elif res not in VALID_SOURCES:
            raise ValueError(f"fp_classify_power_source returned {res!r} for task {task!r}, phase "
                             f"{phase!r}; expected one of {list(VALID_SOURCES)} or None")
        out[phase] = res
    return out, fallback


def sources_for(phases: np.ndarray, by_phase: Mapping[str, str]) -> np.ndarray:
    """(N,) power sources of patches whose phases are ``phases`` (N,) str."""
    return np.array([by_phase[str(p)] for p in phases], dtype="<U11")
