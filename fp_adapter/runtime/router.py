"""The router: which policy has authority, the global vision policy or the local force policy
(section IV-B of the paper).

There is no routing network: the local policy's predicted selection mask is the routing signal. Each
of the six axes of the interaction frame is force-controlled when its mask probability has stayed at
or above ``threshold_on`` for ``engage_s`` seconds, and returns to motion control when it has stayed
below ``threshold_off`` for ``release_s`` seconds (time-debounced hysteresis; the authors' code uses
one ~0.5 s debounce, here engage and release have their own times). The local policy has authority
while any axis is force-controlled. A missing or stale local output counts as "below threshold", so
a silent local policy hands authority back to the global one after ``release_s``.

Three routers (:data:`ROUTERS`, built by :func:`router_config`):

* ``"paper"`` (``contact_gate_n=None``, what ``RouterConfig()`` gives): the mask alone. The router
  never looks at the measured wrench: an unintended contact that the local policy does not flag in
  its mask leaves authority with the global policy, as the paper intends; and a mask that fires in
  free space engages force axes there.
* ``"contact-gated"`` (the deployment's default, :data:`DEFAULT_ROUTER`; a departure from the
  paper): the mask counts as all zero while the measured contact-force norm is below
  ``contact_gate_n`` (:data:`DEFAULT_CONTACT_GATE_N`, 1 N: the controller's contact threshold).
  A mask that fires in free space engages nothing, and an engagement whose contact is lost is
  released after ``release_s``. Why: out of contact a force axis drives the tool at the force-axis
  speed cap until it meets something, and a false-positive mask on scrape drove it into the rigid
  table (400-970 N impacts, controller faults). Touch-down still works: until contact the global
  policy keeps authority and its position targets carry the tool onto the surface; the local
  policy takes over once contact has lasted ``engage_s``.
* ``"global-motion"`` (a further departure, for the ablation): contact-gated authority as above,
  but under local authority only the interaction frame, the selection mask and the reference
  wrench come from the local policy; the global policy's chunks keep driving the pose target of
  the motion-controlled axes (``RouterConfig.motion = "global"``). Classical hybrid control with
  a planner's motion: it tests whether the local policy's own motion is what holds a task back
  (on scrape-easy its stroke slows down in contact: docs/evaluation.md).

Releasing authority clears every force axis (the authors' code left this as a TODO); the scheduler
makes the pose target continuous across both kinds of switch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RouterConfig", "RouterDecision", "Router", "GLOBAL", "LOCAL", "ROUTERS",
           "PAPER", "CONTACT_GATED", "GLOBAL_MOTION", "MOTION_SOURCES", "DEFAULT_ROUTER",
           "DEFAULT_CONTACT_GATE_N", "router_config"]

GLOBAL = "global"
LOCAL = "local"
_NO_AXES = (False,) * 6
PAPER = "paper"
CONTACT_GATED = "contact-gated"
GLOBAL_MOTION = "global-motion"
ROUTERS = (CONTACT_GATED, PAPER, GLOBAL_MOTION)
#: Which policy's pose chunks drive the motion-controlled axes under local authority.
MOTION_SOURCES = ("local", "global")
DEFAULT_ROUTER = CONTACT_GATED
DEFAULT_CONTACT_GATE_N = 1.0  # N: ControllerSettings.contact_threshold, "in contact" for the law


@dataclass(frozen=True)
class RouterConfig:
    """``threshold_on`` / ``threshold_off``: mask probabilities (0..1) to engage / release an axis;
    ``engage_s`` / ``release_s``: how long (s) the probability must stay beyond them;
    ``contact_gate_n``: None (the paper's router) or the contact-force norm (N) below which the
    mask counts as all zero; ``motion``: whose pose chunks drive the motion-controlled axes under
    local authority, ``"local"`` (the paper) or ``"global"`` (module docstring)."""

    threshold_on: float = 0.5
    threshold_off: float = 0.5
    engage_s: float = 0.2
    release_s: float = 0.5
    contact_gate_n: float | None = None
    motion: str = "local"

    def __post_init__(self) -> None:
        if not (0.0 < self.threshold_off <= self.threshold_on < 1.0):
            raise ValueError("need 0 < threshold_off <= threshold_on < 1, got "
                             f"{self.threshold_off}, {self.threshold_on}")
        if not (self.engage_s >= 0.0 and self.release_s >= 0.0
                and math.isfinite(self.engage_s) and math.isfinite(self.release_s)):
            raise ValueError("engage_s and release_s must be finite and >= 0 s")
        if self.contact_gate_n is not None and not (math.isfinite(self.contact_gate_n)
                                                    and self.contact_gate_n > 0):
            raise ValueError(f"contact_gate_n must be None or > 0 N, got {self.contact_gate_n}")
        if self.motion not in MOTION_SOURCES:
            raise ValueError(f"motion must be one of {MOTION_SOURCES}, got {self.motion!r}")

    @property
    def name(self) -> str:
        """``"paper"`` (mask only), ``"contact-gated"`` or ``"global-motion"`` (module
        docstring)."""
        if self.motion == "global":
            return GLOBAL_MOTION
        return PAPER if self.contact_gate_n is None else CONTACT_GATED


def router_config(name: str = DEFAULT_ROUTER, contact_gate_n: float | None = None,
                  **kw) -> RouterConfig:
    """The :class:`RouterConfig` of router ``name`` (:data:`ROUTERS`): ``"contact-gated"`` (and
    ``"global-motion"``) with ``contact_gate_n`` N (None: :data:`DEFAULT_CONTACT_GATE_N`), or
    ``"paper"``, which takes no gate. ``kw``: the other :class:`RouterConfig` fields. Raises
    ``ValueError`` for an unknown name or a gate given to the paper's router."""
    if name not in ROUTERS:
        raise ValueError(f"unknown router {name!r}; routers are {', '.join(ROUTERS)}")
    if name == PAPER:
        if contact_gate_n is not None:
            raise ValueError(f"the paper's router has no contact gate (got contact_gate_n="
                             f"{contact_gate_n}); use router {CONTACT_GATED!r}")
        return RouterConfig(contact_gate_n=None, **kw)
    gate = DEFAULT_CONTACT_GATE_N if contact_gate_n is None else contact_gate_n
    motion = "global" if name == GLOBAL_MOTION else "local"
    return RouterConfig(contact_gate_n=gate, motion=motion, **kw)


@dataclass(frozen=True)
class RouterDecision:
    """``authority``: ``"global"`` or ``"local"``; ``force_axes``: the force-controlled axes of the
    interaction frame (all False under global authority); ``switched``: ``"engage"``,
    ``"release"`` or None at this update; ``t`` (s) of the update."""

    t: float
    authority: str
    force_axes: tuple[bool, ...]
    switched: str | None


class Router:
    """Debounced mask router (module docstring); call :meth:`update` at every execution step."""

    def __init__(self, config: RouterConfig = RouterConfig()) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """All axes motion-controlled, authority global."""
        self._engaged = np.zeros(6, dtype=bool)
        self._since = np.full(6, np.nan)  # s: since when each axis has been beyond its threshold
        self.authority = GLOBAL
        self.switches = 0

    @property
    def force_axes(self) -> tuple[bool, ...]:
        return tuple(bool(x) for x in self._engaged) if self.authority == LOCAL else _NO_AXES

    def update(self, t: float, mask_prob: np.ndarray | None,
               contact_n: float | None = None) -> RouterDecision:
        """Feed the mask probabilities (6,) of the latest valid local output at time ``t`` (s), or
        ``None`` when there is none (treated as all zero), and the measured contact-force norm
        ``contact_n`` (N; used only with ``contact_gate_n``)."""
        c = self.config
        gated = (c.contact_gate_n is not None and contact_n is not None
                 and contact_n < c.contact_gate_n)
        p = np.zeros(6) if mask_prob is None or gated else np.asarray(mask_prob, dtype=float)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            p = np.zeros(6)
        for i in range(6):
            beyond = p[i] < c.threshold_off if self._engaged[i] else p[i] >= c.threshold_on
            if not beyond:
                self._since[i] = np.nan
                continue
            if math.isnan(self._since[i]):
                self._since[i] = t
            hold = c.release_s if self._engaged[i] else c.engage_s
            if t - self._since[i] >= hold - 1e-9:
                self._engaged[i] = not self._engaged[i]
                self._since[i] = np.nan
        new = LOCAL if self._engaged.any() else GLOBAL
        switched = None
        if new != self.authority:
            switched = "engage" if new == LOCAL else "release"
            self.authority = new
            self.switches += 1
        return RouterDecision(t, self.authority, self.force_axes, switched)
