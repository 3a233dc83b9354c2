"""What the hybrid force-position controller (:mod:`fp_adapter.runtime.hybrid_controller`) is
told and bound by: the one atomic :class:`MotionForceCommand` it executes (the Flexiv RDK
motion-force mode's settings together), the robot's :class:`ControllerLimits` every command is
checked against, the gains and filters of :class:`ControllerSettings`, the errors it raises
(:class:`CommandRejected`, :class:`ControllerFault`) and the :class:`FaultInfo` of a latched fault.

Units: m, rad, s, N, N*m; poses ``[x, y, z, qw, qx, qy, qz]`` in the world; wrenches robot on
environment, about the TCP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fp_adapter.spatial import quat_normalize

__all__ = [
    "MotionForceCommand",
    "ControllerSettings",
    "ControllerLimits",
    "CommandRejected",
    "ControllerFault",
    "FaultInfo",
    "DEFAULT_STIFFNESS",
    "DEFAULT_MAX_CONTACT_WRENCH",
]

DEFAULT_STIFFNESS = (5000.0, 5000.0, 5000.0, 300.0, 300.0, 300.0)  # N/m, N*m/rad (TCP axes)
DEFAULT_MAX_CONTACT_WRENCH = (50.0, 50.0, 50.0, 30.0, 30.0, 30.0)  # N, N*m


class CommandRejected(ValueError):
    """A command failed validation; the message names the field and the value."""


class ControllerFault(RuntimeError):
    """The controller is latched in a fault; see ``controller.fault`` and ``clear_fault()``."""


def _vec(name: str, value, n: int, read_only: bool = True) -> np.ndarray:
    """``value`` as a validated float64 (n,) copy, read-only unless ``read_only`` is False;
    raises :class:`CommandRejected` naming ``name``."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (n,):
        a = value.copy()  # what np.array(value, dtype=float) makes of it, without the conversion
    else:
        try:
            a = np.array(value, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise CommandRejected(f"{name}: not numeric ({value!r})") from exc
        if a.shape != (n,):
            raise CommandRejected(f"{name}: expected {n} values, got shape {np.shape(value)}")
    if not all(map(math.isfinite, a.tolist())):  # np.isfinite(a).all(), several times faster
        raise CommandRejected(f"{name}: non-finite value in {a.tolist()}")
    if read_only:
        a.setflags(write=False)
    return a


def _norm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of a 1-D float64 array without its dispatch: the same dot and sqrt."""
    return math.sqrt(v.dot(v))


def _pose7(value) -> np.ndarray:
    """A command's validated pose target: finite, a quaternion of norm 1 (within 1e-3),
    normalised to ``w >= 0``; a read-only copy."""
    pose = _vec("pose", value, 7, read_only=False)
    quat = pose[3:]
    try:
        q = quat_normalize(quat)
    except ValueError as exc:
        raise CommandRejected(f"pose: orientation {quat.tolist()} is not a quaternion") from exc
    if abs(_norm(quat) - 1.0) > 1e-3:
        raise CommandRejected(f"pose: quaternion norm {_norm(quat):.4f} is not 1")
    pose[3:] = q
    pose.setflags(write=False)
    return pose


@dataclass(frozen=True)
class MotionForceCommand:
    """One atomic motion-force command (all vectors are copied, validated and made read-only).

    * ``pose``: TCP target ``[x, y, z, qw, qx, qy, qz]`` in the world (m).
    * ``wrench``: reference wrench ``[f, m]`` (N, N*m) the robot applies to the environment,
      expressed in the force-control frame axes; only entries on ``force_axes`` are used.
    * ``force_frame``: rotation of the force-control frame in the world, quaternion ``[w, x, y, z]``;
      its origin is the TCP.
    * ``force_axes``: 6 bools, which axes of the force frame are force-controlled.
    * ``twist`` / ``accel``: optional feed-forward of the target (world axes, m/s and rad/s, and
      m/s^2 and rad/s^2).
    * ``stiffness``: Cartesian impedance in TCP axes (N/m x3, N*m/rad x3); ``damping_ratio``: 6.
    * ``max_contact_wrench``: (N x3, N*m x3), per axis of the force frame: limits the motion wrench
      and sets the fault threshold.
    * ``max_force_axis_speed``: (m/s, rad/s) velocity cap on force axes (contact-loss protection).
    """

    pose: np.ndarray
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    force_frame: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    force_axes: tuple[bool, ...] = (False,) * 6
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))
    accel: np.ndarray = field(default_factory=lambda: np.zeros(6))
    stiffness: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_STIFFNESS))
    damping_ratio: np.ndarray = field(default_factory=lambda: np.full(6, 0.8))
    max_contact_wrench: np.ndarray = field(
        default_factory=lambda: np.array(DEFAULT_MAX_CONTACT_WRENCH))
    max_force_axis_speed: tuple[float, float] = (0.05, 0.5)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "pose", _pose7(self.pose))
        ff = _vec("force_frame", self.force_frame, 4)
        if abs(_norm(ff) - 1.0) > 1e-3:
            raise CommandRejected(f"force_frame: quaternion norm {_norm(ff):.4f} is not 1")
        ff = quat_normalize(ff)
        ff.setflags(write=False)
        set_(self, "force_frame", ff)
        axes = tuple(self.force_axes)
        if len(axes) != 6 or not all(isinstance(a, (bool, np.bool_)) for a in axes):
            raise CommandRejected(f"force_axes: expected 6 bools, got {self.force_axes!r}")
        set_(self, "force_axes", tuple(bool(a) for a in axes))
        for name in ("wrench", "twist", "accel", "stiffness", "damping_ratio",
                     "max_contact_wrench"):
            set_(self, name, _vec(name, getattr(self, name), 6))
        if (self.stiffness < 0).any():
            raise CommandRejected(f"stiffness: negative value in {self.stiffness.tolist()}")
        if (self.damping_ratio < 0).any():
            raise CommandRejected(f"damping_ratio: negative value in {self.damping_ratio.tolist()}")
        if (self.max_contact_wrench <= 0).any():
            raise CommandRejected(
                f"max_contact_wrench: must be > 0, got {self.max_contact_wrench.tolist()}")
        over = np.abs(self.wrench) > self.max_contact_wrench
        if (over & np.array(self.force_axes)).any():
            raise CommandRejected(f"wrench: {self.wrench.tolist()} exceeds max_contact_wrench "
                                  f"{self.max_contact_wrench.tolist()} on a force axis")
        spd = _vec("max_force_axis_speed", self.max_force_axis_speed, 2)
        if (spd <= 0).any():
            raise CommandRejected(f"max_force_axis_speed: must be > 0, got {spd.tolist()}")
        set_(self, "max_force_axis_speed", (float(spd[0]), float(spd[1])))

    def with_motion(self, pose, twist, accel) -> MotionForceCommand:
        """The command ``MotionForceCommand(pose=pose, twist=twist, accel=accel, ...)`` with every
        other field as this command was built with, without validating those again: they are
        this command's own read-only arrays, shared (a streaming scheduler changes the pose
        target and its feed-forward at every tick, the force settings far less often).
        ``pose`` (TCP target ``[x, y, z, qw, qx, qy, qz]`` in the world, m), ``twist`` and
        ``accel`` (its feed-forward, world axes, ``[v; w]`` in m/s, rad/s and m/s^2, rad/s^2)
        are checked as the constructor checks them."""
        cmd = object.__new__(type(self))
        cmd.__dict__.update(self.__dict__)
        set_ = object.__setattr__
        set_(cmd, "pose", _pose7(pose))
        set_(cmd, "twist", _vec("twist", twist, 6))
        set_(cmd, "accel", _vec("accel", accel, 6))
        return cmd

    @classmethod
    def hold(cls, p: np.ndarray, R: np.ndarray, **kw) -> MotionForceCommand:
        """Pure motion command to hold the pose ``(p, R)``."""
        from fp_adapter.spatial import matrix_to_quat

        return cls(pose=np.concatenate([p, matrix_to_quat(R)]), **kw)


@dataclass(frozen=True)
class ControllerLimits:
    """Robot-specific bounds: commands are checked against them in ``set_command``, and the motion
    the controller produces stays within ``max_speed`` / ``max_accel`` whatever the command asks.

    * ``workspace_min`` / ``workspace_max``: box of allowed TCP targets (m, world).
    * ``max_stiffness``: (N/m x3, N*m/rad x3); ``max_wrench``: (N x3, N*m x3).
    * ``max_speed``: (m/s, rad/s) norm limits of the TCP's linear and angular speed: of a command's
      feed-forward twist and force-axis speed cap, and of the bounded reference.
    * ``max_accel``: (m/s^2, rad/s^2) norm limits of the bounded reference's linear and angular
      acceleration (a command's ``accel`` beyond them is followed at these limits).
    """

    workspace_min: tuple[float, float, float] = (-0.9, -0.9, -0.1)  # m, world
    workspace_max: tuple[float, float, float] = (0.9, 0.9, 1.2)
    max_stiffness: tuple[float, ...] = (2e4, 2e4, 2e4, 1500.0, 1500.0, 1500.0)
    max_wrench: tuple[float, ...] = (120.0, 120.0, 120.0, 40.0, 40.0, 40.0)  # N, N*m
    max_speed: tuple[float, float] = (1.0, 3.0)  # m/s, rad/s
    max_accel: tuple[float, float] = (5.0, 15.0)  # m/s^2, rad/s^2

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_accel"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(float(x)) and float(x) > 0 for x in v):
                raise ValueError(f"ControllerLimits.{name}: expected 2 finite values > 0 "
                                 f"(linear, angular), got {v!r}")


@dataclass(frozen=True)
class ControllerSettings:
    """Gains and filters. Force gains are dimensionless (N per N of error) and 1/s.

    Bounded reference (module docstring): ``reference_bandwidth`` (rad/s) is its natural frequency
    in the linear region (small corrections of the target), ``brake_fraction`` the share of
    ``limits.max_accel`` its braking curve plans with. Joint speeds, as fractions of each joint's
    URDF velocity limit: above ``joint_speed_onset`` the governor scales the reference's speed
    limits down, linearly to zero at the limit; above ``joint_barrier_onset`` the barrier torque
    removes the excess at the rate ``joint_speed_gain`` (1/s; ``gain * dt`` must stay well below 1
    for a stable 1 kHz loop).
    """

    dt: float = 1e-3
    force_kp: float = 0.4
    force_ki: float = 8.0
    force_damping: tuple[float, float] = (300.0, 10.0)  # N*s/m, N*m*s/rad on force axes
    speed_cap_gain: tuple[float, float] = (3000.0, 50.0)  # N per m/s, N*m per rad/s beyond cap
    integral_limit: tuple[float, float] = (20.0, 5.0)  # N, N*m: anti-windup clamp of k_i*int
    ft_cutoff_hz: float = 60.0
    contact_threshold: tuple[float, float] = (1.0, 0.1)  # N, N*m
    wrench_slew: tuple[float, float] = (150.0, 30.0)  # N/s, N*m/s
    null_stiffness: float = 20.0  # N*m/rad
    null_damping: float = 2.0  # N*m*s/rad
    q_null: tuple[float, ...] | None = None  # posture; None: the first finite q seen
    fault_ratio: float = 1.5
    fault_stiffness_scale: float = 0.25
    reference_bandwidth: float = 60.0  # rad/s
    brake_fraction: float = 0.8
    joint_speed_onset: float = 0.8  # of the URDF velocity limit: governor
    joint_barrier_onset: float = 0.9  # of the URDF velocity limit: barrier torque
    joint_speed_gain: float = 200.0  # 1/s
    limits: ControllerLimits = field(default_factory=ControllerLimits)

    def __post_init__(self) -> None:
        checks = {"dt": (self.dt, 0.0, 0.1), "reference_bandwidth":
                  (self.reference_bandwidth, 0.0, 0.25 / self.dt if self.dt > 0 else 0.0),
                  "brake_fraction": (self.brake_fraction, 0.0, 1.0),
                  "joint_speed_onset": (self.joint_speed_onset, 0.0, 0.99),
                  "joint_barrier_onset": (self.joint_barrier_onset, 0.0, 1.0),
                  "joint_speed_gain": (self.joint_speed_gain, 0.0, 0.5 / self.dt if self.dt > 0
                                       else 0.0)}
        for name, (v, lo, hi) in checks.items():
            if not (math.isfinite(float(v)) and lo < float(v) <= hi):
                raise ValueError(f"ControllerSettings.{name}: {v!r} outside ({lo}, {hi}]")


@dataclass(frozen=True)
class FaultInfo:
    """Why and when (s) the controller latched a fault; ``wrench`` is the filtered reading."""

    t: float
    reason: str
    wrench: tuple[float, ...]
