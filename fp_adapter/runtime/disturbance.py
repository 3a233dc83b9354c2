"""A scripted external push on the arm (:class:`Disturbance`): the input of the
contact-robustness experiment (``fp-adapter eval --push``).

The type lives here, beside the robot interface, so that a run spec can describe and validate a
push without importing a simulator; a robot that can push its own arm (the simulated one,
``fp_adapter_sims.env.TaskEnv``) applies it and checks the link name against its links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Disturbance", "CONTACT_TRIGGER_N", "TRIGGERS"]

CONTACT_TRIGGER_N = 2.0  # N: a "contact" trigger fires when the F/T force norm first exceeds it
#: The trigger kinds besides ``"phase:<name>"``.
TRIGGERS: tuple[str, ...] = ("contact", "time")


@dataclass(frozen=True)
class Disturbance:
    """A scripted external push on the arm: ``force`` (N, world axes) on robot link ``link``
    (default the forearm, ``panda_link5`` of the simulated Panda; the robot that applies the push
    checks the name against its links), at the link's centre of mass, for ``duration_s`` seconds
    starting ``delay_s`` seconds after ``trigger``:

    * ``"contact"``: the first tick at which the measured contact force (norm of the F/T force)
      exceeds :data:`CONTACT_TRIGGER_N`;
    * ``"phase:<name>"``: the first control step (50 Hz) at which the task's phase is ``<name>``;
    * ``"time"``: the episode start (``t = 0``), so the window is ``[delay_s, delay_s + duration_s)``.

    Invalid values (force not 3 finite numbers, ``duration_s <= 0``, ``delay_s < 0``, a link that
    is not a non-empty name, an unknown trigger) raise :class:`ValueError`.
    """

    force: tuple[float, float, float]
    duration_s: float
    link: str = "panda_link5"
    trigger: str = "contact"
    delay_s: float = 0.5

    def __post_init__(self) -> None:
        try:
            f = np.asarray(self.force, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            f = np.full(1, np.nan)  # not numeric: rejected below
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"Disturbance: force must be 3 finite numbers (N), got {self.force!r}")
        object.__setattr__(self, "force", tuple(float(v) for v in f))
        if not (math.isfinite(float(self.duration_s)) and self.duration_s > 0):
            raise ValueError(f"Disturbance: duration_s must be > 0 s, got {self.duration_s!r}")
        if not (math.isfinite(float(self.delay_s)) and self.delay_s >= 0):
            raise ValueError(f"Disturbance: delay_s must be >= 0 s, got {self.delay_s!r}")
        if not isinstance(self.link, str) or not self.link.strip():
            raise ValueError(f"Disturbance: link must be a robot link's name, got {self.link!r}")
        if self.trigger not in TRIGGERS and not (
                isinstance(self.trigger, str) and self.trigger.startswith("phase:")
                and len(self.trigger) > len("phase:")):
            raise ValueError(f"Disturbance: trigger {self.trigger!r} is not 'contact', 'time' or "
                             "'phase:<name>'")

    @property
    def phase(self) -> str | None:
        """The phase name of a ``"phase:<name>"`` trigger, else None."""
        return self.trigger[len("phase:"):] if self.trigger.startswith("phase:") else None
