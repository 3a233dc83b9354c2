"""Push and flip: push a box along the table against a heavy object, then flip it upright.

The box lies on its long side. The pusher (closed gripper fingers) slides it along +x until its
front face meets the heavy object (the "wall"); then it pushes on the back face, which lifts the
back about the front-bottom edge, with the wall keeping that edge from sliding, until the box
stands on its former front face. Pushing the back face with a force ``F`` at height ``h`` gives the
constant lifting moment ``F h`` about that edge; gravity resists with
``m g (L/2 cos(theta) - H/2 sin(theta))``, largest at the start, so the flip needs
``F > m g L / (2 h)`` (≈ 10 N for the default box) and finishes by itself past
``theta = atan(L / H)``.

The heavy object slides once it is pushed with more than ``mu_w M g``: about 45 N with the defaults,
three times the ≈ 15 N the flip needs, as in the paper. Its displacement ``d`` is recorded
(``metrics()["pushed_distance_cm"]``).

Stages (accumulated): ``push`` (front face within 6 mm of the wall), ``flip`` (long axis within 15
degrees of vertical and the box at rest; 0.5 for a partial flip: more than 45 degrees reached).

Shapes (``params["shape"]``): ``"box"``, or ``"cylinder"``: a cylinder lying on its side with its
axis along the box's long axis (the push direction), length ``L`` and diameter ``D``, recorded as
``box_size = [L, D, D]`` so that every consumer of ``box_size`` keeps working; it flips onto its
front end face. Everything downstream sees the object through :meth:`PushAndFlip.box_frame`, a
box-like frame (x along the long axis toward the wall, z "up" across it) that for the cylinder is
the roll-free frame of its axis (a cylinder rolling about its own axis changes nothing).

Variants (:attr:`PushAndFlip.variants`, "unseen objects"): ``large`` / ``small`` boxes (1.25x /
0.8x the nominal 12 x 8 x 5 cm), ``cylinder`` (diameter = the drawn box height), ``heavy`` /
``light`` (box mass), ``soft`` / ``stiff`` (contact stiffness), ``blue`` (colour).
"""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix
from fp_adapter_sims.base import Backend, ObjectSpec
from fp_adapter_sims.robot import PUSHER
from fp_adapter_sims.tasks.base import TABLE_TOP, ContactLimits, GTFrame, Task, table_spec

__all__ = ["PushAndFlip", "SHAPES", "roll_free_frame"]

DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down, tool x along world x
SHAPES = ("box", "cylinder")
#: Box frame (x long axis, y, z) -> cylinder body frame (axis z): the cylinder's axis is box x.
_CYL_IN_BOX = axis_angle_to_matrix([0.0, 1.0, 0.0], math.pi / 2)
_EZ = np.array([0.0, 0.0, 1.0])


class PushAndFlip(Task):
    name = "push-and-flip"
    tool = PUSHER
    stages = ("push", "flip")
    half_credit = ("flip",)
    duration_s = 18.0
    # Push: the finger's force-controlled push is what drives the box (W* ~ W, z along the push).
    # Flip: the finger slides up the face under friction while pressing it; the friction along
    # the motion dominates the power (dissipative: x along the slide, z the face normal).
    power_source_prior = {"free": "structural", "push": "structural", "flip": "dissipative"}
    force_band_n = (8.0, 25.0)
    #: The expert's contact phase runs on the controller's defaults (5000 N/m, 300 N*m/rad, 50 N /
    #: 30 N*m, 5 cm/s on force axes), and so does the deployment: the push needs < 10 N, the flip
    #: 10-18 N, and anything near 45 N slides the 9 kg object (``d``), so 50 N clips the motion
    #: wrench just above the force that already spoils the task.
    contact_limits = ContactLimits()
    shape = "box"  # the built object's shape (set by build())
    #: Overrides on top of :meth:`sample` (nominal box 0.12 x 0.08 x 0.05 m, 0.4-0.6 kg, contact
    #: stiffness 2.5e4-4e4 N/m, reddish); the cylinder's diameter follows the drawn box height
    #: (:meth:`complete_variant`).
    variants = {
        "default": {},
        "large": {"box_size": [0.15, 0.10, 0.0625]},
        "small": {"box_size": [0.096, 0.064, 0.04]},
        "cylinder": {"shape": "cylinder"},
        "heavy": {"box_mass": 0.8},
        "light": {"box_mass": 0.3},
        "soft": {"contact_stiffness": 1.0e4},
        "stiff": {"contact_stiffness": 1.0e5},
        "blue": {"box_rgba": [0.12, 0.25, 0.85, 1.0]},
    }

    def sample(self, rng: np.random.Generator) -> dict:
        u = rng.uniform
        L, W, H = 0.12 * u(0.92, 1.08), 0.08 * u(0.9, 1.1), 0.05 * u(0.92, 1.08)
        wall_x = 0.74 + u(-0.02, 0.02)
        return {
            "box_size": [L, W, H],
            "box_mass": u(0.4, 0.6),
            "box_friction": u(0.35, 0.55),
            "box_yaw_deg": u(-5.0, 5.0),
            "box_y": u(-0.04, 0.04),
            "gap": u(0.06, 0.12),
            "wall_x": wall_x,
            "wall_mass": 9.0,
            "wall_friction": 0.5,
            "contact_stiffness": float(u(2.5e4, 4e4)),
            "box_rgba": [float(u(0.6, 0.95)), float(u(0.1, 0.4)), float(u(0.1, 0.3)), 1.0],
            "shape": "box",
        }

    def complete_variant(self, params: dict) -> dict:
        """A cylinder is ``L`` long with diameter ``D`` = the drawn height: ``box_size = [L, D, D]``."""
        if params["shape"] == "cylinder":
            L, _, D = params["box_size"]
            params["box_size"] = [L, D, D]
        return params

    def build(self, backend: Backend, params: dict) -> None:
        self.params = p = params
        L, W, H = p["box_size"]
        shape = p.get("shape", "box")
        if shape not in SHAPES:
            raise ValueError(f"push-and-flip: shape {shape!r} not in {SHAPES}")
        if shape == "cylinder" and not math.isclose(W, H):
            raise ValueError(f"push-and-flip: a cylinder needs box_size [L, D, D], got {[L, W, H]}")
        self.shape = shape
        backend.add_object(table_spec())
        wall_half = (0.03, 0.12, 0.06)
        self.wall0 = np.array([p["wall_x"] + wall_half[0], 0.0, TABLE_TOP + wall_half[2]])
        backend.add_object(ObjectSpec("wall", "box", wall_half, pose=(*self.wall0, 1, 0, 0, 0),
                                      mass=p["wall_mass"], friction=p["wall_friction"],
                                      rgba=(0.3, 0.3, 0.35, 1.0)))
        R = axis_angle_to_matrix([0, 0, 1], math.radians(p["box_yaw_deg"]))
        c = np.array([p["wall_x"] - p["gap"] - L / 2, p["box_y"], TABLE_TOP + H / 2])
        k = p["contact_stiffness"]
        if shape == "cylinder":  # axis (body z) along the box's long axis
            kind, size, R = "cylinder", (H / 2, L / 2), R @ _CYL_IN_BOX
        else:
            kind, size = "box", (L / 2, W / 2, H / 2)
        backend.add_object(ObjectSpec("box", kind, size, pose=(*c, *matrix_to_quat(R)),
                                      mass=p["box_mass"], friction=p["box_friction"],
                                      rgba=tuple(p["box_rgba"]), contact_stiffness=k,
                                      contact_damping=2 * 0.7 * math.sqrt(k * p["box_mass"])))
        self.max_tilt_deg = 0.0

    def start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        L, _, H = self.params["box_size"]
        back = self.params["wall_x"] - self.params["gap"] - L
        yaw = axis_angle_to_matrix([0, 0, 1], math.radians(self.params["box_yaw_deg"]))
        return np.array([back - 0.08, self.params["box_y"], 0.15]), yaw @ DOWN

    # -- privileged state --------------------------------------------------------------------------
    def box_frame(self, backend: Backend) -> tuple[np.ndarray, np.ndarray]:
        """Centre (m, world) and box-like rotation of the object: x its long axis (toward the
        wall at the start), z across it, up while it lies. For the cylinder: the roll-free frame
        of its axis (:func:`roll_free_frame`)."""
        pose = backend.object_pose("box")
        R = quat_to_matrix(pose[3:])
        if self.shape == "cylinder":
            R_box = R @ _CYL_IN_BOX.T  # the body-fixed box-like frame, used where a is vertical
            return pose[:3], roll_free_frame(R_box[:, 0], R_box[:, 1])
        return pose[:3], R

    def box_pose7(self, backend: Backend) -> np.ndarray:
        """:meth:`box_frame` as ``[x, y, z, qw, qx, qy, qz]``."""
        c, R = self.box_frame(backend)
        return np.concatenate([c, matrix_to_quat(R)])

    def tilt_deg(self, backend: Backend) -> float:
        """Angle of the box's long axis above the horizontal (0 lying, 90 upright)."""
        _, R = self.box_frame(backend)
        return math.degrees(math.asin(min(1.0, abs(float(R[2, 0])))))

    def privileged(self, backend: Backend) -> dict:
        """``box``: the object's box-like pose (:meth:`box_frame`, also for the cylinder)."""
        return {"box": self.box_pose7(backend), "wall": backend.object_pose("wall"),
                "tilt_deg": self.tilt_deg(backend), "wall_face_x": self._wall_face_x(backend)}

    def _wall_face_x(self, backend: Backend) -> float:
        return float(backend.object_pose("wall")[0] - 0.03)

    def _front_gap(self, backend: Backend) -> float:
        """Distance (m) along world x from the object's frontmost point to the wall's face."""
        c, R = self.box_frame(backend)
        L, W, H = self.params["box_size"]
        if self.shape == "cylinder":  # the rim of an end face: h |a_x| + r sqrt(1 - a_x^2)
            ax = float(R[0, 0])
            front = float(c[0]) + 0.5 * L * abs(ax) + 0.5 * H * math.sqrt(max(0.0, 1.0 - ax * ax))
            return self._wall_face_x(backend) - front
        corners = np.array([[sx * L / 2, sy * W / 2, sz * H / 2] for sx in (-1, 1)
                            for sy in (-1, 1) for sz in (-1, 1)])
        return self._wall_face_x(backend) - float((c + corners @ R.T)[:, 0].max())

    def update_stages(self, backend: Backend, t: float) -> None:
        tilt = self.tilt_deg(backend)
        self.max_tilt_deg = max(self.max_tilt_deg, tilt)
        tr = self.tracker
        if tilt < 20.0 and self._front_gap(backend) < 0.006:
            tr.mark("push", t)
        if tr.reached.get("push"):
            if tilt > 75.0 and self._box_speed(backend) < 0.02:
                tr.mark("flip", t)
            elif self.max_tilt_deg > 45.0:
                tr.mark("flip", t, 0.5)

    def _box_speed(self, backend: Backend) -> float:
        pose = backend.object_pose("box")
        prev = getattr(self, "_prev_box", None)
        self._prev_box = (pose, backend.t)
        if prev is None or backend.t <= prev[1]:
            return 1.0
        return float(np.linalg.norm(pose[:3] - prev[0][:3]) / (backend.t - prev[1]))

    def phase(self, backend: Backend) -> str:
        touching = np.linalg.norm(backend.contact_wrench()[:3]) >= 0.5
        if self.tracker.reached.get("flip", 0.0) >= 1.0 and not touching:
            return "free"  # done and let go (still "flip" while the finger touches the box)
        return "flip" if self.tracker.reached.get("push") else "push"

    def gt_frame(self, backend: Backend) -> GTFrame:
        """z: inward normal of the box's back face (the pushing direction), x: up that face (the
        direction the contact moves during the flip); "none" out of contact. The same for the
        cylinder's back end face (:meth:`box_frame`)."""
        tcp, _ = backend.tcp_pose()
        if np.linalg.norm(backend.contact_wrench()[:3]) < 0.5:
            return GTFrame(tcp, np.eye(3), "none")
        _, R = self.box_frame(backend)
        z = R[:, 0]
        x = R[:, 2]
        kind = "flip_face_normal" if self.tracker.reached.get("push") else "push_direction"
        return GTFrame(tcp, np.column_stack([x, np.cross(z, x), z]), kind)

    def metrics(self, backend: Backend) -> dict:
        d = np.linalg.norm(backend.object_pose("wall")[:2] - self.wall0[:2])
        return {"pushed_distance_cm": round(float(100 * d), 3),
                "max_tilt_deg": round(self.max_tilt_deg, 2)}


def roll_free_frame(axis: np.ndarray, y_fallback: np.ndarray) -> np.ndarray:
    """Rotation with x along the unit ``axis``, y horizontal (``z_world x axis``) and z = x × y,
    "up" across the axis; where the axis is vertical, y is ``y_fallback`` made normal to it."""
    x = np.asarray(axis, dtype=float)
    x = x / np.linalg.norm(x)
    y = np.cross(_EZ, x)
    n = float(np.linalg.norm(y))
    if n < 1e-6:
        y = np.asarray(y_fallback, dtype=float) - float(np.dot(y_fallback, x)) * x
        n = float(np.linalg.norm(y))
    y = y / n
    return np.column_stack([x, y, np.cross(x, y)])
