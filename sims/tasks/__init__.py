"""The paper's tasks, runnable on every backend (``TASKS`` maps names to classes).

Task names: every entry point (``collect``, ``make_task``, ``wrap``/``eval`` through
:func:`fp_adapter.evaluation.rollout.resolve_task`) turns the name it is given into the canonical one
with
:func:`resolve_task_name`, so an alias (``flip``) works everywhere or nowhere.
"""

from collections.abc import Collection

from fp_adapter_sims.tasks.base import GTFrame, StageTracker, Task
from fp_adapter_sims.tasks.plug import Plug
from fp_adapter_sims.tasks.push_and_flip import PushAndFlip
from fp_adapter_sims.tasks.scrape import ScrapeEasy, ScrapeHard

TASKS: dict[str, type[Task]] = {"push-and-flip": PushAndFlip, "plug": Plug,
                                "scrape-easy": ScrapeEasy, "scrape-hard": ScrapeHard}
#: Short names accepted for a task wherever a task name is (alias -> canonical name).
TASK_ALIASES: dict[str, str] = {"flip": "push-and-flip"}


def resolve_task_name(name: str, tasks: Collection[str] | None = None) -> str:
    """The canonical name of task ``name`` (an alias of :data:`TASK_ALIASES` or a name itself).

    ``tasks``: the names that exist (default: the built-in :data:`TASKS`; the plug-in registry
    passes its own, which may hold plug-in tasks). Raises ``ValueError`` naming the unknown name
    and listing every accepted one.
    """
    known = TASKS if tasks is None else tasks
    if not isinstance(name, str):
        raise ValueError(f"task name must be a str, got {type(name).__name__}")
    canonical = TASK_ALIASES.get(name, name)
    if canonical not in known:
        aliases = [f"{a} (= {c})" for a, c in sorted(TASK_ALIASES.items()) if c in known]
        raise ValueError(f"unknown task {name!r}; tasks are {', '.join(sorted(known))}"
                         + (f"; aliases {', '.join(aliases)}" if aliases else ""))
    return canonical


def make_task(name: str) -> Task:
    """Instantiate a task by name or alias (:func:`resolve_task_name`)."""
    return TASKS[resolve_task_name(name)]()


__all__ = ["TASKS", "TASK_ALIASES", "GTFrame", "StageTracker", "Task", "make_task",
           "resolve_task_name"]
