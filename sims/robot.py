"""The simulated arm: a 7-DoF Franka Panda with a 6-axis F/T sensor at the flange and a tool.

The arm's kinematics, inertias and limits are those of ``pybullet_data/franka_panda/panda.urdf``
(Apache-2.0, shipped with pybullet). That file carries placeholder link inertias (0.1 kg*m^2 on every
link); we keep them because the simulators and the controller's pinocchio model read the *same*
generated URDF, so the model is exact, which is what a torque-level controller needs here. The hand
is replaced by a fixed joint ``ft_sensor_joint`` at the flange (0.107 m along link 7's z), whose
child link ``fp_tool`` is the sensor's measuring side plus the tool. Everything distal to that joint
is what the sensor weighs.

Frames (all right-handed):

* ``flange``: origin at the flange face, axes of ``panda_link7``; the F/T sensor frame.
* ``tcp``: ``ToolSpec.tcp_xyz`` / ``tcp_rpy`` from the flange; the point wrenches are reported about.
* ``wrist_camera``: ``ToolSpec.camera_xyz`` / ``camera_rpy`` from the flange; looks along its +z
  (OpenCV convention: x right, y down, z forward).
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fp_adapter.atomic_io import atomic_write
from fp_adapter.spatial import rotvec_to_matrix

__all__ = ["ToolSpec", "Shape", "PROBE", "PUSHER", "PLUG", "SCRAPER", "TOOLS", "ARM_JOINTS",
           "FT_JOINT", "TOOL_LINK", "HOME_Q", "build_robot_urdf", "rpy_to_matrix"]

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FT_JOINT = "ft_sensor_joint"
TOOL_LINK = "fp_tool"
FLANGE_OFFSET = 0.107  # m, flange along panda_link7 z (panda_joint8 of the source URDF)
#: A posture with the tool pointing down (tool x = world x), TCP about 0.55 m in front of the base.
HOME_Q = np.array([0.0, 0.15, 0.0, -2.2, 0.0, 2.35, 0.0])


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, then y, then z; rad) -> rotation matrix."""
    r, p, y = rpy
    return (rotvec_to_matrix(np.array([0, 0, y])) @ rotvec_to_matrix(np.array([0, p, 0]))
            @ rotvec_to_matrix(np.array([r, 0, 0])))


@dataclass(frozen=True)
class Shape:
    """A primitive of the tool, in the flange frame. ``size``: box half-extents, (radius, length)
    for a cylinder along its z, or (radius,) for a sphere; metres."""

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.3, 0.3, 0.35, 1.0)


@dataclass(frozen=True)
class ToolSpec:
    """The tool distal to the F/T sensor. Mass in kg, positions in metres in the flange frame."""

    name: str
    mass: float
    com: tuple[float, float, float]
    inertia_diag: tuple[float, float, float]
    shapes: tuple[Shape, ...]
    tcp_xyz: tuple[float, float, float]
    tcp_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_xyz: tuple[float, float, float] = (0.07, 0.0, 0.03)
    camera_rpy: tuple[float, float, float] = (0.0, -0.35, 0.0)
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    def tcp_in_flange(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (m) and rotation relative to the flange frame."""
        return np.array(self.tcp_xyz, dtype=float), rpy_to_matrix(self.tcp_rpy)

    def camera_in_flange(self) -> tuple[np.ndarray, np.ndarray]:
        """Wrist-camera position (m) and rotation (OpenCV axes) relative to the flange frame."""
        return np.array(self.camera_xyz, dtype=float), rpy_to_matrix(self.camera_rpy)


_HOUSING = Shape("cylinder", (0.035, 0.03), (0.0, 0.0, 0.015), rgba=(0.15, 0.15, 0.15, 1.0))

#: A 0.6 kg probe: sensor housing, a rod and a spherical tip; the TCP is the bottom of the tip.
PROBE = ToolSpec(
    name="probe",
    mass=0.6,
    com=(0.0, 0.0, 0.045),
    inertia_diag=(1.2e-3, 1.2e-3, 3.0e-4),
    shapes=(
        _HOUSING,
        Shape("cylinder", (0.012, 0.09), (0.0, 0.0, 0.075)),
        Shape("sphere", (0.015,), (0.0, 0.0, 0.12), rgba=(0.8, 0.3, 0.1, 1.0)),
    ),
    tcp_xyz=(0.0, 0.0, 0.135),
)


#: Closed gripper fingers as one flat pusher, 4 cm wide (tool y), 1.2 cm thick (tool x); the TCP is
#: the centre of its bottom edge. Pushes with its +x face.
PUSHER = ToolSpec(
    name="pusher",
    mass=0.5,
    com=(0.0, 0.0, 0.05),
    inertia_diag=(1.0e-3, 1.0e-3, 2.5e-4),
    shapes=(_HOUSING, Shape("box", (0.006, 0.02, 0.045), (0.0, 0.0, 0.075),
                            rgba=(0.25, 0.25, 0.3, 1.0))),
    tcp_xyz=(0.0, 0.0, 0.12),
)

#: A charger plug held rigidly by the gripper (the grasp is given): a 24 mm square plug, 40 mm long,
#: on a handle; the TCP is the centre of the plug's tip face, the insertion axis is tool +z.
PLUG = ToolSpec(
    name="plug",
    mass=0.9,
    com=(0.0, 0.0, 0.065),
    inertia_diag=(1.6e-3, 1.6e-3, 3.0e-4),
    shapes=(_HOUSING,
            Shape("box", (0.02, 0.02, 0.03), (0.0, 0.0, 0.06), rgba=(0.1, 0.1, 0.1, 1.0)),
            Shape("box", (0.012, 0.012, 0.02), (0.0, 0.0, 0.11), rgba=(0.2, 0.5, 0.9, 1.0))),
    tcp_xyz=(0.0, 0.0, 0.13),
)

#: A scraper held rigidly by the gripper: a 6 cm wide (tool y), 8 mm thick blade; the TCP is the
#: centre of its edge.
SCRAPER = ToolSpec(
    name="scraper",
    mass=0.6,
    com=(0.0, 0.0, 0.06),
    inertia_diag=(1.2e-3, 1.2e-3, 3.0e-4),
    shapes=(_HOUSING,
            Shape("cylinder", (0.012, 0.06), (0.0, 0.0, 0.06), rgba=(0.6, 0.4, 0.1, 1.0)),
            Shape("box", (0.004, 0.03, 0.02), (0.0, 0.0, 0.11), rgba=(0.75, 0.75, 0.8, 1.0))),
    tcp_xyz=(0.0, 0.0, 0.13),
)

TOOLS = {t.name: t for t in (PROBE, PUSHER, PLUG, SCRAPER)}


def _geometry(parent: ET.Element, shape: Shape) -> None:
    g = ET.SubElement(parent, "geometry")
    if shape.kind == "box":
        ET.SubElement(g, "box", size=" ".join(f"{2 * s:.6g}" for s in shape.size))
    elif shape.kind == "cylinder":
        ET.SubElement(g, "cylinder", radius=f"{shape.size[0]:.6g}", length=f"{shape.size[1]:.6g}")
    elif shape.kind == "sphere":
        ET.SubElement(g, "sphere", radius=f"{shape.size[0]:.6g}")
    else:
        raise ValueError(f"tool shape kind {shape.kind!r} is not one of box, cylinder, sphere")


def _tool_link(tool: ToolSpec, visuals: bool) -> ET.Element:
    link = ET.Element("link", name=TOOL_LINK)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=" ".join(map(str, tool.com)), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=str(tool.mass))
    ix, iy, iz = tool.inertia_diag
    ET.SubElement(inertial, "inertia", ixx=str(ix), iyy=str(iy), izz=str(iz), ixy="0", ixz="0",
                  iyz="0")
    for i, s in enumerate(tool.shapes):
        for tag in ("visual", "collision") if visuals else ("collision",):
            el = ET.SubElement(link, tag, name=f"{tool.name}_{tag}_{i}")
            ET.SubElement(el, "origin", xyz=" ".join(map(str, s.xyz)), rpy=" ".join(map(str, s.rpy)))
            _geometry(el, s)
            if tag == "visual":
                mat = ET.SubElement(el, "material", name=f"{tool.name}_mat_{i}")
                ET.SubElement(mat, "color", rgba=" ".join(map(str, s.rgba)))
    return link


def _source_urdf() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def _cache_dir() -> Path:
    base = os.environ.get("FP_ADAPTER_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "fp_adapter")
    path = Path(base) / "robots"
    path.mkdir(parents=True, exist_ok=True)
    return path


def build_robot_urdf(tool: ToolSpec = PROBE, visuals: str = "mesh") -> Path:
    """Write the arm + F/T sensor + ``tool`` URDF (atomically, content-addressed) and return its path.

    ``visuals``: ``"mesh"`` keeps the detailed visual meshes, ``"collision"`` draws the (coarser)
    collision meshes instead, which renders several times faster in TinyRenderer, and ``"none"``
    strips every ``<visual>`` (SAPIEN without a render device must not see any).
    """
    if visuals not in ("mesh", "collision", "none"):
        raise ValueError(f"visuals={visuals!r}: expected 'mesh', 'collision' or 'none'")
    src = _source_urdf()
    root = ET.parse(src).getroot()
    keep_links = {f"panda_link{i}" for i in range(8)}
    for el in list(root):
        if el.tag == "link" and el.get("name") not in keep_links:
            root.remove(el)
        elif el.tag == "joint" and el.get("name") not in ARM_JOINTS:
            root.remove(el)
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            if visuals == "none":
                link.remove(vis)
            elif visuals == "collision":
                col = link.find("collision/geometry/mesh")
                vis.find("geometry/mesh").set("filename", col.get("filename"))
        for mesh in link.iter("mesh"):
            rel = mesh.get("filename").replace("package://", "")
            mesh.set("filename", str((src.parent / rel).resolve()))
    for joint in root.findall("joint"):
        # Panda's soft limits and safety controller are ROS-only; keep the hard limits.
        for sc in joint.findall("safety_controller"):
            joint.remove(sc)
        dyn = joint.find("dynamics")
        if dyn is not None:
            joint.remove(dyn)
    ft = ET.SubElement(root, "joint", name=FT_JOINT, type="fixed")
    ET.SubElement(ft, "origin", xyz=f"0 0 {FLANGE_OFFSET}", rpy="0 0 0")
    ET.SubElement(ft, "parent", link="panda_link7")
    ET.SubElement(ft, "child", link=TOOL_LINK)
    root.append(_tool_link(tool, visuals != "none"))
    root.set("name", f"fp_panda_{tool.name}")
    ET.indent(root)
    text = ET.tostring(root, encoding="unicode")
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    out = _cache_dir() / f"panda_{tool.name}_{visuals}_{digest}.urdf"
    if not out.exists():
        atomic_write(out, ('<?xml version="1.0"?>\n' + text).encode())
    return out


def joint_limits(urdf: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lower/upper position (rad), velocity (rad/s) and effort (N*m) limits of the arm joints."""
    root = ET.parse(urdf).getroot()
    rows = []
    for name in ARM_JOINTS:
        lim = root.find(f"joint[@name='{name}']/limit")
        rows.append([float(lim.get(k)) for k in ("lower", "upper", "velocity", "effort")])
    a = np.array(rows)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3]

