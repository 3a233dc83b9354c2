"""Camera rendering through PyBullet's TinyRenderer (CPU), for PyBullet and as SAPIEN's CPU path.

SAPIEN renders with Vulkan; on a machine without a render device it cannot produce images at all.
:class:`MirrorRenderer` then keeps a visual-only copy of the scene in a private PyBullet client,
poses it from the SAPIEN state (joint angles and object poses) right before each image, and renders
that. The frame's ``renderer`` field says which path produced it.
"""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.data.camera import CameraImage
from fp_adapter.spatial import matrix_to_quat, pose7_split, quat_to_xyzw
from fp_adapter_sims.base import CameraSpec, ObjectSpec
from fp_adapter_sims.robot import ARM_JOINTS, ToolSpec, build_robot_urdf

__all__ = ["camera_pose", "render_pybullet", "MirrorRenderer", "add_pybullet_visual"]

# OpenCV camera axes (x right, y down, z forward) -> OpenGL (x right, y up, looking along -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


def camera_pose(spec: CameraSpec, tool: ToolSpec, flange_p: np.ndarray,
                flange_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World position (m) and rotation (OpenCV axes) of ``spec`` given the flange pose."""
    if spec.mount == "world":
        return pose7_split(spec.pose)
    if spec.mount == "wrist":
        c_p, c_R = tool.camera_in_flange()
        return flange_p + flange_R @ c_p, flange_R @ c_R
    raise ValueError(f"camera {spec.name!r}: mount {spec.mount!r} is not 'world' or 'wrist'")


def _gl_matrices(spec: CameraSpec, p: np.ndarray, R: np.ndarray) -> tuple[list, list]:
    R_gl = R @ _CV_TO_GL  # camera-to-world rotation in OpenGL axes
    view = np.eye(4)
    view[:3, :3] = R_gl.T
    view[:3, 3] = -R_gl.T @ p
    n, f = spec.near, spec.far
    t = n * math.tan(math.radians(spec.fov_deg) * 0.5)
    r = t * spec.width / spec.height
    proj = np.array([[n / r, 0, 0, 0], [0, n / t, 0, 0],
                     [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)], [0, 0, -1, 0]])
    # PyBullet takes column-major 4x4 matrices as flat lists.
    return view.T.reshape(-1).tolist(), proj.T.reshape(-1).tolist()


def render_pybullet(client: int, spec: CameraSpec, p: np.ndarray, R: np.ndarray,
                    t: float, renderer_name: str = "pybullet-tiny") -> CameraImage:
    """Render ``spec`` from world pose ``(p, R)`` (OpenCV axes) in a PyBullet client."""
    import pybullet as pb

    view, proj = _gl_matrices(spec, p, R)
    _, _, rgba, zbuf, _ = pb.getCameraImage(
        spec.width, spec.height, viewMatrix=view, projectionMatrix=proj, shadow=0,
        renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(spec.height, spec.width, 4)[:, :, :3].copy()
    depth = None
    if spec.depth:
        z = np.asarray(zbuf, dtype=np.float64).reshape(spec.height, spec.width)
        n, f = spec.near, spec.far
        depth = (f * n / (f - (f - n) * z)).astype(np.float32)
    return CameraImage(spec.name, t, rgb, depth, spec.intrinsics(),
                       np.concatenate([p, matrix_to_quat(R)]), renderer_name)


def add_pybullet_visual(client: int, spec: ObjectSpec, collision: bool) -> int:
    """Create ``spec`` as a PyBullet body; with ``collision=False`` it is visual-only (mirror)."""
    import pybullet as pb

    kw: dict = {"physicsClientId": client}
    if spec.kind == "box":
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=spec.size, rgbaColor=spec.rgba, **kw)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=spec.size, **kw) if collision else -1
    elif spec.kind == "cylinder":
        r, hl = spec.size
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=2 * hl, rgbaColor=spec.rgba,
                                   **kw)
        col = (pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=2 * hl, **kw)
               if collision else -1)
    else:
        vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=spec.size[0], rgbaColor=spec.rgba, **kw)
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=spec.size[0], **kw) if collision else -1
    pos, quat = spec.pose[:3], quat_to_xyzw(spec.pose[3:])
    return pb.createMultiBody(baseMass=spec.mass if collision else 0.0,
                              baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                              basePosition=pos, baseOrientation=quat, **kw)


class MirrorRenderer:
    """A visual-only PyBullet copy of a scene, posed on demand and rendered with TinyRenderer.

    Used by backends whose own renderer is unavailable (SAPIEN on a CPU-only machine).
    """

    name = "pybullet-tiny-mirror"

    def __init__(self, tool: ToolSpec, visuals: str = "collision") -> None:
        import pybullet as pb

        self._pb = pb
        self.client = pb.connect(pb.DIRECT)
        self.tool = tool
        self.robot = pb.loadURDF(str(build_robot_urdf(tool, visuals=visuals)), useFixedBase=True,
                                 physicsClientId=self.client)
        self._joint_index = {pb.getJointInfo(self.robot, j, physicsClientId=self.client)[1]
                             .decode(): j for j in range(pb.getNumJoints(self.robot,
                                                                         physicsClientId=self.client))}
        self._arm = [self._joint_index[n] for n in ARM_JOINTS]
        self.bodies: dict[str, int] = {}

    def add_object(self, spec: ObjectSpec) -> None:
        """Mirror an object (its visual only)."""
        self.bodies[spec.name] = add_pybullet_visual(self.client, spec, collision=False)

    def render(self, spec: CameraSpec, q: np.ndarray, object_poses: dict[str, np.ndarray],
               cam_p: np.ndarray, cam_R: np.ndarray, t: float) -> CameraImage:
        """Pose the mirror (arm joints ``q``, objects ``name -> pose7``) and render ``spec``."""
        pb = self._pb
        for j, qj in zip(self._arm, q, strict=True):
            pb.resetJointState(self.robot, j, float(qj), physicsClientId=self.client)
        for name, pose in object_poses.items():
            pb.resetBasePositionAndOrientation(self.bodies[name], pose[:3].tolist(),
                                               quat_to_xyzw(pose[3:]), physicsClientId=self.client)
        return render_pybullet(self.client, spec, cam_p, cam_R, t, self.name)

    def close(self) -> None:
        """Disconnect the private client (idempotent)."""
        if self.client is not None and self._pb.isConnected(self.client):
            self._pb.disconnect(self.client)
        self.client = None
