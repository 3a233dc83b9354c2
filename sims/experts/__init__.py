"""Scripted experts standing in for force-feedback teleoperation, one module per task."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fp_adapter_sims.experts.base import Expert, MinJerk
from fp_adapter_sims.experts.plug import PlugExpert
from fp_adapter_sims.experts.push_and_flip import PushAndFlipExpert
from fp_adapter_sims.experts.scrape import ScrapeExpert

EXPERTS: dict[str, type[Expert]] = {"push-and-flip": PushAndFlipExpert, "plug": PlugExpert,
                                    "scrape-easy": ScrapeExpert, "scrape-hard": ScrapeExpert}


def make_expert(task_name: str, options: Mapping[str, Any] | None = None) -> Expert:
    """The scripted expert of a task, built with ``options`` (name -> value; strings are
    converted with the type the expert declares in its ``OPTIONS``)."""
    try:
        cls = EXPERTS[task_name]
    except KeyError:
        raise ValueError(f"no scripted expert for task {task_name!r}; have {sorted(EXPERTS)}") from None
    known = getattr(cls, "OPTIONS", {})
    kwargs = {}
    for key, value in (options or {}).items():
        if key not in known:
            raise ValueError(f"the {task_name} expert ({cls.__name__}) has no option {key!r}; "
                             f"its options: {', '.join(sorted(known)) or 'none'}")
        try:
            kwargs[key] = known[key](value)
        except (TypeError, ValueError):
            raise ValueError(f"the {task_name} expert's option {key}={value!r} is not a "
                             f"{known[key].__name__}") from None
    return cls(**kwargs)


def run_expert(env, seed: int, recorder=None, on_step=None,
               options: Mapping[str, Any] | None = None) -> tuple[dict, dict]:
    """One episode of ``env``'s task with its scripted expert (built with ``options``):
    ``env.reset(seed)`` (with ``recorder``), the expert seeded with ``seed + 10**6`` (the
    collection's operator seed), steps until the env terminates or truncates; ``on_step(obs)``
    after every step. Returns the last ``(obs, info)``; the caller closes ``env``."""
    import numpy as np

    obs, info = env.reset(seed=seed, recorder=recorder)
    expert = make_expert(env.task.name, options)
    expert.reset(env, np.random.default_rng(seed + 10**6))
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
        if on_step is not None:
            on_step(obs)
        if terminated or truncated:
            return obs, info


__all__ = ["EXPERTS", "Expert", "MinJerk", "make_expert", "run_expert"]
