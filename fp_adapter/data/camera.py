"""One camera image with what it takes to use it geometrically: the type that backends render and
episode files decode, so that recorded and live images are the same object."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CameraImage"]


@dataclass
class CameraImage:
    """One image of camera ``camera`` taken at ``t`` (s from reset / episode start).

    ``rgb``: uint8 HxWx3; ``depth``: float32 HxW in metres (NaN where there is none) or None for
    a camera without depth; ``K``: 3x3 pinhole intrinsics in pixels; ``pose``: the camera's pose
    ``[x, y, z, qw, qx, qy, qz]`` in the world (m; OpenCV axes: x right, y down, z forward);
    ``renderer``: the name of the render path that produced it (reported in observation
    metadata and stored per episode).
    """

    camera: str
    t: float
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    pose: np.ndarray
    renderer: str
