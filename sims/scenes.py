"""Small scenes shared by examples, benchmarks and tests (the paper's tasks live in
``fp_adapter_sims.tasks``)."""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat
from fp_adapter_sims.base import Backend, ObjectSpec

__all__ = ["SURFACE_HALF", "press_surface", "make_backend"]

SURFACE_HALF = (0.18, 0.12, 0.02)  # m, half-extents of the pressed slab


def press_surface(center=(0.55, 0.0, 0.10), tilt_deg: float = 0.0, stiffness: float = 3e4,
                  damping: float | None = None, friction: float = 0.3,
                  name: str = "surface") -> tuple[ObjectSpec, np.ndarray, np.ndarray]:
    """A static slab whose top face passes through ``center`` (m), tilted ``tilt_deg`` about the
    world y axis, with compliant contact of ``stiffness`` N/m (a documented task parameter: the
    force loop chatters on the engines' rigid default).

    Returns the spec, the outward unit normal of the top face and the unit slide direction (in the
    face, uphill along +x), both in world axes.
    """
    R = axis_angle_to_matrix([0.0, 1.0, 0.0], -math.radians(tilt_deg))
    normal = R[:, 2]
    slide = R[:, 0]
    body_center = np.asarray(center, dtype=float) - normal * SURFACE_HALF[2]
    if damping is None:
        damping = 2.0 * 0.7 * math.sqrt(stiffness * 5.0)  # ~critical for a few kg of arm
    spec = ObjectSpec(name=name, kind="box", size=SURFACE_HALF,
                      pose=tuple(np.concatenate([body_center, matrix_to_quat(R)])),
                      rgba=(0.55, 0.6, 0.7, 1.0), friction=friction, contact_stiffness=stiffness,
                      contact_damping=damping, compliance_axis=tuple(normal))
    return spec, normal, slide


def make_backend(name: str, **config_kw) -> Backend:
    """Construct a backend by name (``pybullet`` or ``sapien``) with a ``BackendConfig``."""
    from fp_adapter_sims.base import BackendConfig

    cfg = BackendConfig(**config_kw)
    if name == "pybullet":
        from fp_adapter_sims.pybullet_backend import PyBulletBackend

        return PyBulletBackend(cfg)
    if name == "sapien":
        from fp_adapter_sims.sapien_backend import SapienBackend

        return SapienBackend(cfg)
    raise ValueError(f"unknown backend {name!r}: expected 'pybullet' or 'sapien'")
