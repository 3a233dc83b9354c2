"""What every task of the paper provides: layout sampling, scene building, stages, GT frames.

A task is backend-neutral: it builds its scene from :class:`fp_adapter_sims.base.ObjectSpec` objects and
reads privileged state through the :class:`fp_adapter_sims.base.Backend` interface only, so the same
task runs on PyBullet and SAPIEN. Stage flags are computed from privileged state; the ground-truth
interaction frame (origin at the TCP, z along the dominant wrench intent, x along the motion intent,
as the paper defines it) is given wherever the geometry makes it known.

Object variants (a generalisation table's "unseen objects"): :attr:`Task.variants` names sets of
parameter overrides; :meth:`Task.set_variant` picks one and :meth:`Task.draw` (what
``TaskEnv.reset`` calls) applies it on top of :meth:`Task.sample`, so the seed still draws every
parameter the variant leaves alone, and records the name as ``params["variant"]``.

Controller limits (:attr:`Task.contact_limits`, a :class:`ContactLimits`): the Cartesian
impedance, the max contact wrench and the force-axis speed cap the task's contact phase needs. The
deployment (``fp_adapter.evaluation.rollout``) commands them instead of one global default and records
them in its result; each task's docstring on the attribute says where its values come from.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from fp_adapter.runtime.contact_limits import ContactLimits
from fp_adapter_sims.base import Backend
from fp_adapter_sims.robot import ToolSpec

__all__ = ["Task", "GTFrame", "StageTracker", "ContactLimits", "TABLE_TOP", "table_spec"]

TABLE_TOP = 0.0  # m: tasks stand on a table whose top face is the plane z = 0


@dataclass(frozen=True)
class GTFrame:
    """A ground-truth interaction frame: rotation ``R`` (columns x, y, z in world axes), origin
    (m, world; the TCP), and ``kind`` (e.g. ``"surface_normal"``, ``"insertion_axis"``,
    ``"push_direction"``), or ``kind == "none"`` with identity ``R`` when no contact frame is known
    (free motion)."""

    origin: np.ndarray
    R: np.ndarray
    kind: str


@dataclass
class StageTracker:
    """Accumulated stage-wise success, as the paper scores it: a stage counts only once every
    earlier stage has been reached; stages in ``half_credit`` score 0.5 for a partial result."""

    names: tuple[str, ...]
    half_credit: tuple[str, ...] = ()
    reached: dict[str, float] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)

    def mark(self, name: str, t: float, score: float = 1.0) -> bool:
        """Record ``score`` (1, or 0.5 for a partial result of a half-credit stage) for ``name``
        at time ``t`` (s) if all earlier stages are complete; returns True when it raised it."""
        if name not in self.names:
            raise KeyError(f"unknown stage {name!r}; stages are {self.names}")
        if score not in (0.5, 1.0) or (score == 0.5 and name not in self.half_credit):
            raise ValueError(f"stage {name!r}: score {score} not allowed")
        i = self.names.index(name)
        if any(self.reached.get(n, 0.0) < 1.0 for n in self.names[:i]):
            return False
        if self.reached.get(name, 0.0) >= score:
            return False
        self.reached[name] = score
        self.times[name] = t
        return True

    def scores(self) -> dict[str, float]:
        """Stage name -> 0, 0.5 or 1."""
        return {n: self.reached.get(n, 0.0) for n in self.names}

    def success(self) -> bool:
        """All stages fully reached."""
        return all(self.reached.get(n, 0.0) >= 1.0 for n in self.names)


def table_spec(size=(0.7, 0.6), center_xy=(0.6, 0.0), rgba=(0.45, 0.35, 0.25, 1.0)):
    """The static table slab (top face at z = 0), friction 1 so an object's own coefficient is the
    pair's coefficient on both engines (PyBullet multiplies; see ``ObjectSpec``)."""
    from fp_adapter_sims.base import ObjectSpec

    return ObjectSpec("table", "box", (size[0] / 2, size[1] / 2, 0.02),
                      pose=(center_xy[0], center_xy[1], TABLE_TOP - 0.02, 1, 0, 0, 0),
                      rgba=rgba, friction=1.0, support=True)


class Task(ABC):
    """One of the paper's tasks. Subclasses set the class attributes and implement the methods."""

    name: str = "abstract"
    tool: ToolSpec
    stages: tuple[str, ...] = ()
    half_credit: tuple[str, ...] = ()
    duration_s: float = 20.0
    #: Dominant power source per phase, the default prior of interaction-frame recovery
    #: (``"structural"`` or ``"dissipative"``; see the paper, section III-B).
    power_source_prior: dict[str, str] = {}
    #: The task's force band while it works, N (for plots and demo checks).
    force_band_n: tuple[float, float] = (0.0, 0.0)
    #: Object variants: name -> parameter overrides (keys of :meth:`sample`'s dict, JSON-ready
    #: values) applied on top of what :meth:`sample` draws. ``"default"`` (no override) always
    #: exists, listed or not.
    variants: dict[str, dict] = {"default": {}}
    #: Impedance, max contact wrench and force-axis speed cap of the contact phase (the
    #: controller's defaults unless a task needs others; see :class:`ContactLimits`).
    contact_limits: ContactLimits = ContactLimits()

    def __init__(self) -> None:
        self.params: dict = {}
        self.tracker = StageTracker(self.stages, self.half_credit)
        self.variant = "default"

    # -- variants ----------------------------------------------------------------------------------
    @classmethod
    def variant_names(cls) -> tuple[str, ...]:
        """``"default"`` first, then the other variants in alphabetical order."""
        return ("default", *sorted(n for n in cls.variants if n != "default"))

    def set_variant(self, name: str) -> None:
        """Use variant ``name`` for the layouts drawn from now on (:meth:`draw`; a scene already
        built keeps its parameters). Unknown names raise :class:`ValueError` listing the
        variants."""
        if name not in self.variant_names():
            raise ValueError(f"task {self.name!r}: unknown variant {name!r}; variants are "
                             f"{list(self.variant_names())}")
        self.variant = name

    def apply_variant(self, params: dict) -> dict:
        """A copy of ``params`` with the current variant's overrides applied, made consistent by
        :meth:`complete_variant`, and the variant's name under ``"variant"``. An override of a key
        that ``params`` lacks raises :class:`KeyError` (a misspelt variant)."""
        overrides = copy.deepcopy(self.variants.get(self.variant, {}))
        unknown = sorted(set(overrides) - set(params))
        if unknown:
            raise KeyError(f"task {self.name!r}: variant {self.variant!r} overrides {unknown}, "
                           f"which sample() does not draw")
        return self.complete_variant({**copy.deepcopy(params), **overrides, "variant": self.variant})

    def complete_variant(self, params: dict) -> dict:
        """Make parameters that depend on each other agree after the overrides (a hook; the
        default returns ``params`` unchanged)."""
        return params

    def draw(self, rng: np.random.Generator) -> dict:
        """The layout of an episode: :meth:`sample` from ``rng``, then :meth:`apply_variant`."""
        return self.apply_variant(self.sample(rng))

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> dict:
        """Draw layout and physical parameters (JSON-ready: floats, ints, strings, lists)."""

    @abstractmethod
    def build(self, backend: Backend, params: dict) -> None:
        """Add the scene's objects for ``params`` to a freshly constructed backend."""

    @abstractmethod
    def start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (m) and rotation in the world at the start of an episode."""

    def on_tick(self, backend: Backend, t: float) -> None:  # noqa: B027 - optional hook
        """Per 1 kHz tick, before the controller: environment forces, glue release, ..."""

    @abstractmethod
    def update_stages(self, backend: Backend, t: float) -> None:
        """Evaluate the stage flags from privileged state (called at the control rate)."""

    @abstractmethod
    def gt_frame(self, backend: Backend) -> GTFrame:
        """The ground-truth interaction frame now (``kind == "none"`` in free motion)."""

    @abstractmethod
    def privileged(self, backend: Backend) -> dict:
        """Object poses and task state for the scripted expert and metrics."""

    def phase(self, backend: Backend) -> str:
        """Name of the current task phase (keys of ``power_source_prior``)."""
        return "free"

    def metrics(self, backend: Backend) -> dict:
        """Task-specific figures at the end of an episode (e.g. pushed distance)."""
        return {}

    def reset_tracker(self) -> None:
        """Forget stage progress (start of an episode)."""
        self.tracker = StageTracker(self.stages, self.half_credit)
