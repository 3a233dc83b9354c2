"""The controller limits a task's contact phase commands (:class:`ContactLimits`).

A task (``fp_adapter_sims.tasks``, or a plug-in's) names the Cartesian impedance, the max contact wrench
and the force-axis speed cap its contact phase needs; the deployment (``fp_adapter.evaluation.rollout``)
commands them and checks them against the robot's
:class:`~fp_adapter.runtime.controller_types.ControllerLimits`. The type lives here, beside the
controller, so that the control loop never imports a simulator to read a task's limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from fp_adapter.runtime.controller_types import (
    DEFAULT_MAX_CONTACT_WRENCH,
    DEFAULT_STIFFNESS,
    MotionForceCommand,
)

__all__ = ["ContactLimits", "DEFAULT_FORCE_AXIS_SPEED"]


#: The force-axis speed cap a MotionForceCommand gets when none is given (m/s, rad/s).
DEFAULT_FORCE_AXIS_SPEED: tuple[float, float] = next(
    f.default for f in fields(MotionForceCommand) if f.name == "max_force_axis_speed")


def _floats(name: str, value, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"contact limits: {name} must be {n} numbers, got {value!r}") from None
    if len(out) != n or not all(math.isfinite(x) for x in out):
        raise ValueError(f"contact limits: {name} must be {n} finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class ContactLimits:
    """What a task's contact phase needs from the controller, as the deployment commands it.

    * ``stiffness``: Cartesian impedance in TCP axes, N/m x3 then N*m/rad x3 (>= 0).
    * ``max_contact_wrench``: N x3 then N*m x3 (> 0), per axis of the force-control frame: it
      clips the motion wrench on those axes and the controller faults beyond 1.5x (the Flexiv
      semantics of ``MotionForceCommand.max_contact_wrench``). Under global authority that frame
      is not the task's interaction frame, so a force the contact phase needs along one axis of
      the interaction frame must be allowed on every translational axis.
    * ``max_force_axis_speed``: (m/s, rad/s) velocity cap on force axes (> 0).

    Values are validated here (shape, finite, sign); :meth:`check_within` checks them against a
    robot's ``ControllerLimits``.
    """

    stiffness: tuple[float, ...] = DEFAULT_STIFFNESS
    max_contact_wrench: tuple[float, ...] = DEFAULT_MAX_CONTACT_WRENCH
    max_force_axis_speed: tuple[float, float] = DEFAULT_FORCE_AXIS_SPEED

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "stiffness", _floats("stiffness", self.stiffness, 6))
        set_(self, "max_contact_wrench", _floats("max_contact_wrench", self.max_contact_wrench, 6))
        set_(self, "max_force_axis_speed",
             _floats("max_force_axis_speed", self.max_force_axis_speed, 2))
        if min(self.stiffness) < 0:
            raise ValueError(f"contact limits: stiffness must be >= 0, got {list(self.stiffness)}")
        if min(self.max_contact_wrench) <= 0:
            raise ValueError(f"contact limits: max_contact_wrench must be > 0, got "
                             f"{list(self.max_contact_wrench)}")
        if min(self.max_force_axis_speed) <= 0:
            raise ValueError(f"contact limits: max_force_axis_speed must be > 0, got "
                             f"{list(self.max_force_axis_speed)}")

    @property
    def max_contact_force_n(self) -> float:
        """The largest force (N) any translational axis of the force frame may carry."""
        return max(self.max_contact_wrench[:3])

    def check_within(self, limits, where: str) -> None:
        """Raise ``ValueError`` (naming ``where``, the field, its value and the bound) unless
        every value is within ``limits`` (a ``fp_adapter.runtime.controller_types.ControllerLimits``:
        ``max_stiffness``, ``max_wrench``, ``max_speed``)."""
        for name, value, bound in (("stiffness", self.stiffness, limits.max_stiffness),
                                   ("max_contact_wrench", self.max_contact_wrench,
                                    limits.max_wrench),
                                   ("max_force_axis_speed", self.max_force_axis_speed,
                                    limits.max_speed)):
            if any(v > b for v, b in zip(value, bound, strict=True)):
                raise ValueError(f"{where}: {name} {list(value)} exceeds the controller's limit "
                                 f"{list(bound)}")

    def command_fields(self) -> dict:
        """The ``MotionForceCommand`` keyword arguments these limits set."""
        return {"stiffness": np.array(self.stiffness),
                "max_contact_wrench": np.array(self.max_contact_wrench),
                "max_force_axis_speed": self.max_force_axis_speed}

    def to_json(self) -> dict:
        """Plain lists, for result files."""
        return {"stiffness": list(self.stiffness),
                "max_contact_wrench": list(self.max_contact_wrench),
                "max_force_axis_speed": list(self.max_force_axis_speed)}
