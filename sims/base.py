"""The simulation-backend interface shared by PyBullet and SAPIEN.

A backend stands in for the Flexiv arm: it steps physics at 1 kHz under joint-torque control, reads
the joints and a 6-axis F/T sensor at the flange, and renders cameras. Every reading leaves the
backend in the project's conventions (``fp_adapter.spatial``): quaternions ``[w, x, y, z]``, time in
seconds from :meth:`Backend.reset`, and the wrench as what the robot applies to the environment,
gravity-compensated, with its moment about the TCP, in world axes.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from fp_adapter.data.camera import CameraImage
from fp_adapter.spatial import cross3, pose7_from
from fp_adapter_sims.robot import HOME_Q, PROBE, TOOL_LINK, ToolSpec, build_robot_urdf, joint_limits

__all__ = ["Backend", "ObjectSpec", "CameraSpec", "RobotState", "BackendConfig",
           "ft_to_tcp_wrench", "GRAVITY", "ROBOT_LINKS"]

GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s^2, world frame
#: The robot's links, base to tool, as every backend names them (the URDF's link names).
ROBOT_LINKS: tuple[str, ...] = (*(f"panda_link{i}" for i in range(8)), TOOL_LINK)


@dataclass(frozen=True)
class ObjectSpec:
    """A rigid object of a scene, identical on every backend.

    ``kind``: ``box`` (``size`` = half-extents), ``cylinder`` (radius, half-length; axis z) or
    ``sphere`` (radius); metres. ``pose``: ``[x, y, z, qw, qx, qy, qz]`` in the world.
    ``mass`` in kg; 0 makes the object static. ``friction``: the object's Coulomb coefficient
    against the tool and against a *support* (``support=True``: a static object that others rest on,
    such as the table, whose own coefficient is 1). PyBullet multiplies the two coefficients of a
    pair, so these contacts get ``friction`` there; PhysX averages, so the SAPIEN backend gives the
    tool and each support one collision copy per object friction with a material that makes the
    average exact. Pairs of two non-support objects get ``mu_a * mu_b`` on PyBullet and
    ``(mu_a^2 + mu_b^2) / 2`` on SAPIEN (equal when the coefficients are).
    ``contact_stiffness`` (N/m) and
    ``contact_damping`` (N*s/m) make contact with it compliant (``None``: the engine's rigid default,
    which makes force loops chatter: SIM_NOTES.md); for a static object on SAPIEN the compliance is a
    spring-mounted body (D6 drive) along ``compliance_axis`` (world), the surface normal.
    ``collide=False`` makes a visual-only object (a decal such as a sticker; it must be static).
    """

    name: str
    kind: str
    size: tuple[float, ...]
    pose: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    mass: float = 0.0
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    friction: float = 0.5
    contact_stiffness: float | None = None
    contact_damping: float | None = None
    compliance_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    collide: bool = True
    support: bool = False

    def __post_init__(self) -> None:
        expected = {"box": 3, "cylinder": 2, "sphere": 1}
        if self.kind not in expected:
            raise ValueError(f"object {self.name!r}: kind {self.kind!r} not in {sorted(expected)}")
        if len(self.size) != expected[self.kind] or not all(s > 0 for s in self.size):
            raise ValueError(f"object {self.name!r}: size {self.size} invalid for a {self.kind}")
        if len(self.pose) != 7 or not all(math.isfinite(v) for v in self.pose):
            raise ValueError(f"object {self.name!r}: pose must be 7 finite values")
        if self.mass < 0 or self.friction < 0:
            raise ValueError(f"object {self.name!r}: mass and friction must be >= 0")
        if self.support and (self.mass > 0 or self.friction != 1.0):
            raise ValueError(f"object {self.name!r}: a support is static with friction 1.0")
        if not self.collide and self.mass > 0:
            raise ValueError(f"object {self.name!r}: a visual-only object must be static (mass 0)")
        if self.contact_stiffness is not None and self.contact_stiffness <= 0:
            raise ValueError(f"object {self.name!r}: contact_stiffness must be > 0 N/m")


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera. ``mount``: ``"world"`` (``pose`` is fixed in the world) or ``"wrist"``
    (rigid on the tool at ``ToolSpec.camera_xyz/rpy``; ``pose`` ignored). Camera axes follow OpenCV:
    x right, y down, z forward. ``fov_deg`` is the vertical field of view."""

    name: str
    width: int = 128
    height: int = 128
    fov_deg: float = 58.0
    near: float = 0.02
    far: float = 3.0
    mount: str = "world"
    pose: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    depth: bool = False

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K in pixels."""
        fy = 0.5 * self.height / math.tan(math.radians(self.fov_deg) * 0.5)
        return np.array([[fy, 0.0, 0.5 * self.width], [0.0, fy, 0.5 * self.height], [0, 0, 1.0]])


@dataclass
class RobotState:
    """What the arm reports at one 1 kHz tick. ``q`` (rad), ``dq`` (rad/s); ``wrench`` (N, N*m):
    robot on environment, gravity-compensated, moment about the TCP, world axes; ``flange_p`` (m)
    and ``flange_R``: the sensor frame in the world, from the engine; ``t`` in s."""

    t: float
    q: np.ndarray
    dq: np.ndarray
    wrench: np.ndarray
    flange_R: np.ndarray
    flange_p: np.ndarray


@dataclass
class BackendConfig:
    """Settings common to all backends. ``ft_noise`` is the std of white noise added to the F/T
    reading (N for force, N*m for moment), ``seed`` seeds it; ``visuals`` as in
    :func:`fp_adapter_sims.robot.build_robot_urdf`."""

    tool: ToolSpec = PROBE
    dt: float = 1e-3
    q0: tuple[float, ...] = tuple(HOME_Q)
    ft_noise: tuple[float, float] = (0.0, 0.0)
    seed: int = 0
    visuals: str = "collision"
    cameras: tuple[CameraSpec, ...] = ()
    extra: dict = field(default_factory=dict)


def ft_to_tcp_wrench(
    f_s: np.ndarray,
    m_s: np.ndarray,
    point_s: np.ndarray,
    com: np.ndarray,
    tcp: np.ndarray,
    mass: float,
    gravity: np.ndarray = GRAVITY,
) -> np.ndarray:
    """Convert a raw joint reaction into the project's wrench (all vectors in world axes).

    ``f_s``, ``m_s``: force (N) and moment (N*m) that the flange (parent) applies on the tool
    (child), the moment taken about ``point_s``. ``com``: the tool's centre of mass, ``tcp``: the
    TCP, both positions in metres. Quasi-static balance of the tool gives what the robot applies to
    the environment: ``f = f_s + m g`` and ``m_tcp = m_s + (point_s - tcp) x f_s + (com - tcp) x m g``
    (inertial forces of the tool are neglected, as the paper does for smooth motion).
    """
    mg = mass * gravity
    f = f_s + mg
    m = m_s + cross3(point_s - tcp, f_s) + cross3(com - tcp, mg)
    return np.concatenate([f, m])


@njit(cache=True)
def _torque_ok(tau: np.ndarray, tau_max: np.ndarray) -> bool:  # pragma: no cover - compiled
    for i in range(tau.shape[0]):
        if not (abs(tau[i]) <= tau_max[i] * (1.0 + 1e-9)):  # also false for NaN
            return False
    return True


class Backend(ABC):
    """One simulated arm in one scene. Subclasses: ``fp_adapter_sims.pybullet_backend.PyBulletBackend``
    and ``fp_adapter_sims.sapien_backend.SapienBackend``.

    Life cycle: construct with a :class:`BackendConfig`, :meth:`add_object` the scene, then
    :meth:`reset`; per 1 kHz tick :meth:`read` then :meth:`step` with joint torques.
    """

    name: str = "abstract"

    def __init__(self, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self.dt = float(self.config.dt)
        self.tool = self.config.tool
        self.urdf: Path = build_robot_urdf(self.tool, visuals=self._urdf_visuals())
        self.q_lower, self.q_upper, self.dq_max, self.tau_max = joint_limits(self.urdf)
        self.t = 0.0
        self._rng = np.random.default_rng(self.config.seed)
        self.objects: dict[str, ObjectSpec] = {}
        self.cameras: dict[str, CameraSpec] = {c.name: c for c in self.config.cameras}

    def _urdf_visuals(self) -> str:
        return self.config.visuals

    # -- scene ---------------------------------------------------------------------------------
    @abstractmethod
    def add_object(self, spec: ObjectSpec) -> None:
        """Add ``spec`` to the scene; its name must be new."""

    @abstractmethod
    def object_pose(self, name: str) -> np.ndarray:
        """``[x, y, z, qw, qx, qy, qz]`` of an object in the world."""

    @abstractmethod
    def set_object_pose(self, name: str, pose7: np.ndarray) -> None:
        """Teleport an object (zero velocity)."""

    def add_camera(self, spec: CameraSpec) -> None:
        """Register a camera; :meth:`render` then accepts its name."""
        self.cameras[spec.name] = spec

    # -- robot ---------------------------------------------------------------------------------
    @abstractmethod
    def reset(self, q0: np.ndarray | None = None) -> RobotState:
        """Put the arm at ``q0`` (default ``config.q0``) at rest, zero torques, ``t = 0``."""

    @abstractmethod
    def step(self, tau: np.ndarray) -> None:
        """Apply joint torques ``tau`` (N*m, 7) for one physics step of ``dt`` seconds.

        Torques must be finite and within the URDF effort limits: the controller clips, a backend
        raises rather than pass a bad value to the engine.
        """

    @abstractmethod
    def read(self) -> RobotState:
        """Joints and the converted F/T reading at the current time (after the last step)."""

    @abstractmethod
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth TCP position (m) and rotation in the world, from the engine."""

    def tcp_pose7(self) -> np.ndarray:
        """Ground-truth TCP pose as ``[x, y, z, qw, qx, qy, qz]``."""
        return pose7_from(*self.tcp_pose())

    @abstractmethod
    def tcp_twist(self) -> np.ndarray:
        """Ground-truth TCP twist ``[v, w]`` (m/s, rad/s), world axes, velocity of the TCP point."""

    @abstractmethod
    def contact_wrench(self) -> np.ndarray:
        """Sum of the contact forces the tool applies to everything else, as a wrench about the TCP
        in world axes (privileged; for checking the F/T sensor). SAPIEN reports normal impulses
        only, so friction is missing there."""

    def apply_external_force(self, force: np.ndarray, point: np.ndarray) -> None:
        """Push the tool with ``force`` (N, world) at ``point`` (m, world) during the next step
        (:meth:`apply_link_force` on the tool link)."""
        self.apply_link_force(TOOL_LINK, force, point)

    @abstractmethod
    def apply_link_force(self, link: str, force: np.ndarray, point: np.ndarray | None = None) -> None:
        """Apply ``force`` (N, world axes) to robot link ``link`` (one of :data:`ROBOT_LINKS`) at
        ``point`` (m, world; default the link's centre of mass) during the next physics step only:
        the engines clear applied forces after each step, so a caller re-applies it every tick.
        An unknown link or a force/point that is not 3 finite values raises :class:`ValueError`."""

    @abstractmethod
    def link_com(self, link: str) -> np.ndarray:
        """Centre of mass (m, world) of robot link ``link`` now (ground truth, from the engine)."""

    @abstractmethod
    def render(self, camera: str) -> CameraImage:
        """Render one registered camera now."""

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release engine resources (idempotent)."""

    # -- helpers shared by backends ------------------------------------------------------------
    def check_torque(self, tau: np.ndarray) -> np.ndarray:
        """Return ``tau`` as float64 (7,) or raise if it is non-finite or beyond the effort limits."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (7,) or not _torque_ok(tau, self.tau_max):
            if tau.shape != (7,):
                raise ValueError(f"{self.name}: torque must have shape (7,), got {tau.shape}")
            if not np.all(np.isfinite(tau)):
                raise ValueError(f"{self.name}: non-finite joint torque {tau.tolist()} refused")
            raise ValueError(f"{self.name}: torque {tau.round(3).tolist()} beyond effort limits "
                             f"{self.tau_max.tolist()} N*m")
        return tau

    def check_link(self, link: str) -> None:
        """Raise :class:`ValueError` naming the links unless ``link`` is one of :data:`ROBOT_LINKS`."""
        if link not in ROBOT_LINKS:
            raise ValueError(f"{self.name}: unknown robot link {link!r}; links are {list(ROBOT_LINKS)}")

    def check_link_force(self, link: str, force: np.ndarray,
                         point: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Validate the arguments of :meth:`apply_link_force`; returns force and point as float64
        (3,) arrays (point None stays None)."""
        self.check_link(link)
        out = []
        for label, v in (("force", force), ("point", point)):
            if v is None:
                out.append(None)
                continue
            a = np.asarray(v, dtype=float).reshape(-1)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{self.name}: {label} must be 3 finite values, got {v!r}")
            out.append(a)
        return out[0], out[1]

    def _noisy(self, wrench: np.ndarray) -> np.ndarray:
        sf, sm = self.config.ft_noise
        if sf == 0.0 and sm == 0.0:
            return wrench
        # wrench + n * [sf x3, sm x3] in Python floats: the same products and sums (1 kHz path)
        sf, sm = float(sf), float(sm)
        n0, n1, n2, n3, n4, n5 = self._rng.standard_normal(6).tolist()
        w0, w1, w2, w3, w4, w5 = np.asarray(wrench, dtype=float).tolist()
        return np.array((w0 + n0 * sf, w1 + n1 * sf, w2 + n2 * sf,
                         w3 + n3 * sm, w4 + n4 * sm, w5 + n5 * sm))

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
