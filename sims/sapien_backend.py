"""SAPIEN 3 backend (CPU PhysX): 1 kHz torque control, a fixed-joint F/T sensor at the flange.

The counterpart of :mod:`fp_adapter_sims.pybullet_backend`, with the same semantics at the
:class:`fp_adapter_sims.base.Backend` boundary. Engine facts this module handles (each checked in
``tests/test_sapien_backend.py``):

* The scene is ``sapien.Scene([PhysxCpuSystem()])``: a plain ``sapien.Scene()`` also creates a
  render system and fails on a machine without a Vulkan device. The solver is **PGS**
  (``PhysxSceneConfig.enable_tgs = False``; TGS chattered in contact, SIM_NOTES.md), with
  :data:`SOLVER_POSITION_ITERATIONS` / :data:`SOLVER_VELOCITY_ITERATIONS` on every body. The scene
  config is global in SAPIEN and read when the system is created: it is set for that moment only
  and restored afterwards.
* SAPIEN's hidden defaults are zeroed so the engine agrees with a pinocchio model of the same URDF:
  0.05 linear/angular damping on every link, 0.05 friction on every joint, joint drives
  (stiffness/damping 0). The URDF inertias are kept (the loader sets them explicitly). The robot
  never sleeps (``sleep_threshold = 0``), self-collision is off (as in PyBullet's default).
* ``set_qf`` persists across steps: :meth:`step` sets it every step. ``get_qpos``/``get_qvel`` are
  float32: cast to float64.
* :meth:`reset` does not step (as on PyBullet): ``set_qpos`` moves the links at once, but the joint
  reaction exists only after a solved step, so until the first :meth:`step` :meth:`read` reports a
  zero wrench (plus configured noise), ``q`` exactly ``q0`` (float64; the engine holds float32),
  ``dq = 0`` and ``t = 0``.
* F/T: ``PhysxArticulation.get_link_incoming_joint_forces()`` (``(n_links, 6)`` float32,
  ``[f, m]``) is the wrench the parent applies on the child, moment about the joint origin, in the
  joint frame ``child_link_pose * joint.pose_in_child``. For URDF fixed joints SAPIEN puts that
  frame at 180 deg about x from the child link (``pose_in_child.q = [0, 1, 0, 0]``: y and z
  flipped); the conversion uses the joint's own ``pose_in_child``, not a hard-coded flip.
* Friction: PhysX *averages* the two materials' coefficients and SAPIEN 3.0.3 exposes no combine
  mode. The tool therefore carries one private copy of its collision shapes per distinct object
  friction, each colliding only with the objects of that friction (collision groups), with a
  material chosen so that the average is exactly ``spec.friction * TOOL_FRICTION``, PyBullet's
  product. Object materials carry ``spec.friction ** 2``: two objects then meet with
  ``(mu_a^2 + mu_b^2) / 2`` instead of PyBullet's ``mu_a * mu_b`` (exact when equal, off by
  ``(mu_a - mu_b)^2 / 2`` otherwise); the arm links count as friction :data:`ARM_FRICTION`.
* Supports (``ObjectSpec.support``: static, friction 1, e.g. the table) are exact too: each support
  carries one private copy of its shape per distinct friction ``mu`` of the *dynamic* objects, with
  material ``2 mu - mu^2`` (average with ``mu^2``: ``mu``, PyBullet's ``mu * 1``), meeting only those
  objects. Copies are made lazily: a new support gets one per friction seen so far, a new friction
  gets one on every support; no existing shape changes its groups. A support's own shape (material
  1) meets the tool (its friction-1 copy: ``1 * TOOL_FRICTION``), the arm links (``(0.25 + 1) / 2``,
  not PyBullet's 0.5: the arm is not meant to touch the table) and dynamic objects of friction 1
  (exact without a copy). Static objects never meet a support (nor each other), as in PyBullet,
  so they get no copy. Collision groups (``g0`` "is", ``g1`` "meets"; ``b_mu``: one bit per
  distinct object friction, at most 29, shared by the tool and support copies of that friction):

  =======================  ======================  =========================  =================
  shape                    g0                      g1                         g2 (ignore), g3
  =======================  ======================  =========================  =================
  arm link                 DYN | ARM               DYN | STATIC               robot, robot id
  tool original            0                       0                          robot, robot id
  tool copy ``mu``         0                       b_mu                       robot | copy, id
  dynamic object ``mu``    DYN | b_mu              DYN | STATIC | b_mu        0, 0
  static object ``mu``     STATIC | b_mu           DYN                        0, 0
  support                  b_1                     ARM                        0, 0
  support copy ``mu``      b_mu                    0                          copy, id
  visual-only              0                       0                          0, 0
  =======================  ======================  =========================  =================
* Compliant contact, static object: a spring-mounted dynamic body (:data:`SPRING_MASS` kg, gravity
  off) held to its nominal pose by a D6 drive (``PhysxDriveComponent``, world anchor) whose x axis
  is ``compliance_axis``: drive stiffness ``contact_stiffness``, damping ``contact_damping``
  (default: critical, ``2 sqrt(k m)``); the two other translations are locked (a ``(0, 0)`` limit
  locks an axis in SAPIEN), twist is limited to zero, swing is held by a stiff drive (SAPIEN 3.0.3
  leaves swing free whatever its cone/pyramid limit; PhysX body lock flags made the body creep
  along the drive axis under friction). It does not collide with other static objects (static
  objects never meet in PyBullet).
  Compliant contact, dynamic object: PhysX compliant contacts (a negative restitution is a
  per-contact-point spring stiffness; the pair value is the average of both materials, so the
  object's material gets ``-2 k``). SAPIEN does not expose the material damping, so these contacts
  are undamped (``contact_damping`` is ignored, with a warning) and apply to all of the object's
  contacts (with the ground too), per contact point.
* ``ObjectSpec.collide = False`` (visual-only, static): a static body whose collision groups meet
  nothing, so poses and rendering work as for any object.
* ``scene.get_contacts()`` impulses are normal-only: :meth:`contact_wrench` lacks friction.
* A dynamic ``PhysxCollisionShapeCylinder`` lying on its side rolls away by itself once it turns
  at all: kicked with 0.05 rad/s about its axis on a rigid plane it speeds up to ~7 rad/s
  within a second, rigid or compliant, PGS or TGS (contact generation feeds energy into the roll;
  a 32-gon convex prism rolled off too, a 16-gon one did not). Dynamic cylinders therefore get
  PhysX angular damping :data:`CYLINDER_ANGULAR_DAMPING` (a torque ``c I w``: ~0.015 N*m at
  1 rad/s for the push-and-flip cylinder, a few per cent of the flip moment), the counterpart of
  PyBullet's rolling friction on cylinders. Kicked as above, the damped cylinder comes to rest
  within 2 cm.
* ``add_force_at_point`` / ``add_force_torque`` on a link accumulate into PhysX's force buffer,
  which each ``scene.step()`` consumes and clears: :meth:`apply_link_force` acts for one step.
* Rendering: without a render device SAPIEN cannot draw; a
  :class:`fp_adapter_sims.render.MirrorRenderer` (visual-only PyBullet copy, TinyRenderer) is posed from
  SAPIEN's joints and object poses. Where a SAPIEN ``RenderSystem`` can be created, a SAPIEN camera is
  used instead.
  :attr:`SapienBackend.renderer_name` says which.
* Quaternions: SAPIEN is ``[w, x, y, z]`` like the library; no conversion needed.

``BackendConfig.extra`` keys read here:

* ``"sapien_renderer"``: ``"auto"`` (default: SAPIEN's camera where a render device exists, the
  PyBullet mirror otherwise), ``"mirror"`` (always the mirror) or ``"sapien"`` (SAPIEN's camera;
  :class:`RuntimeError` without a render device). Any other value: :class:`ValueError`.
* ``"sapien_spring_mass"``: mass in kg of the moving body of a spring-mounted (compliant static)
  object, default :data:`SPRING_MASS`; with the spring it sets the contact's natural frequency.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from fp_adapter.data.camera import CameraImage
from fp_adapter.spatial import cross3, frame_with_z, matrix_to_quat, pose7_split, quat_to_matrix
from fp_adapter_sims.base import (
    GRAVITY,
    ROBOT_LINKS,
    Backend,
    BackendConfig,
    ObjectSpec,
    RobotState,
    ft_to_tcp_wrench,
)
from fp_adapter_sims.render import MirrorRenderer, camera_pose
from fp_adapter_sims.robot import ARM_JOINTS, FT_JOINT, TOOL_LINK

__all__ = ["SapienBackend", "sapien_render_available"]

TOOL_FRICTION = 1.0   # the tool's own coefficient, as in PyBullet (which multiplies)
ARM_FRICTION = 0.5    # PyBullet's default link friction, for arm links other than the tool
SOLVER_POSITION_ITERATIONS = 10
SOLVER_VELOCITY_ITERATIONS = 1
SPRING_MASS = 0.5     # kg, the moving body of a spring-mounted (compliant static) object
SPRING_ROT_STIFFNESS = 1e5  # N*m/rad, holds the spring-mounted body's swing rotation
#: 1/s, PhysX angular damping of dynamic cylinders: damps SAPIEN's spurious roll (module docstring)
CYLINDER_ANGULAR_DAMPING = 20.0

SUPPORT_FRICTION = 1.0  # a support's own coefficient (ObjectSpec enforces it)

# Collision groups [g0, g1, g2, g3]: A and B collide iff ((A.g0 & B.g1) or (A.g1 & B.g0)) and not
# ((A.g2 & B.g2) and A.g3 == B.g3) (low 16 bits of g3). The table in the module docstring says who
# carries what.
_G_DYN = 1 << 0       # dynamic objects and arm links
_G_STATIC = 1 << 1    # non-support static objects, spring-mounted bodies included
_G_ARM = 1 << 2       # arm links (a support's own shape meets them, not dynamic objects)
_FIRST_CLASS_BIT = 3  # bits 3..31: one per distinct object friction (tool and support copies)
_MAX_CLASSES = 32 - _FIRST_CLASS_BIT
_ROBOT_IGNORE, _ROBOT_ID = 1, 1
_COPY_IGNORE = 2      # tool copies and support copies never meet each other (same id group)
# SAPIEN primitive cylinders lie along x; ObjectSpec and URDF cylinders along z.
_CYL_Q = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])
# OpenCV camera axes (x right, y down, z forward) -> SAPIEN camera (x forward, y left, z up).
_CV_TO_SAPIEN = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

_render_probe: bool | None = None


def sapien_render_available() -> bool:
    """Whether SAPIEN can create a render system here (probed once per process)."""
    global _render_probe
    if _render_probe is None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                import sapien

                sapien.render.RenderSystem()
            _render_probe = True
        except Exception:  # no Vulkan device: RuntimeError "failed to find a rendering device"
            _render_probe = False
    return _render_probe


# SAPIEN is the optional extra [sapien]: it requires opencv-python (the GUI build), which
# overwrites the headless cv2 this project uses, so a plain install leaves it out (README).
SAPIEN_INSTALL_HINT = ("the sapien backend needs SAPIEN, an optional extra: `bash "
                       "scripts/install.sh` installs it (and keeps cv2 headless); by hand: pip "
                       "install 'fp-adapter[sapien]', then the cv2 repair of the README's "
                       "\"Other ways to install\"")


def _import_sapien():
    try:
        with warnings.catch_warnings():  # "Failed to find system libvulkan" on CPU-only machines
            warnings.simplefilter("ignore")
            import sapien
            import sapien.physx  # noqa: F401
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] != "sapien":
            raise
        raise RuntimeError(f"sapien: not installed; {SAPIEN_INSTALL_HINT}") from None
    return sapien


def _pose_pR(pose) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pose.p, dtype=float), quat_to_matrix(np.asarray(pose.q, dtype=float))


def _inertia_diag(spec: ObjectSpec, mass: float) -> list[float]:
    if spec.kind == "box":
        a, b, c = spec.size
        return [mass * (b * b + c * c) / 3, mass * (a * a + c * c) / 3, mass * (a * a + b * b) / 3]
    if spec.kind == "cylinder":
        r, h = spec.size
        i = mass * (3 * r * r + 4 * h * h) / 12
        return [i, i, mass * r * r / 2]
    i = 0.4 * mass * spec.size[0] ** 2
    return [i, i, i]


_DAMPING_WARNED: set[str] = set()
CONTACT_OFFSET = 0.002  # m, PhysX contact offset of every shape (SAPIEN's default is 0.01)


class SapienBackend(Backend):
    """The arm in a private SAPIEN scene on the CPU PhysX system (no GUI, safe to run many)."""

    name = "sapien"

    def __init__(self, config: BackendConfig | None = None) -> None:
        config = config or BackendConfig()
        want = config.extra.get("sapien_renderer", "auto")  # "auto" | "mirror" | "sapien"
        if want not in ("auto", "mirror", "sapien"):
            raise ValueError(f"sapien: extra['sapien_renderer']={want!r} not auto/mirror/sapien")
        self._use_sapien_render = want != "mirror" and sapien_render_available()
        if want == "sapien" and not self._use_sapien_render:
            raise RuntimeError("sapien: no render device, SAPIEN's renderer cannot be created")
        self.renderer_name = "sapien" if self._use_sapien_render else MirrorRenderer.name
        super().__init__(config)
        sapien = self._sapien = _import_sapien()
        px = sapien.physx

        cfg = px.PhysxSceneConfig()
        cfg.gravity = np.asarray(GRAVITY, dtype=np.float32)
        cfg.enable_tgs = False  # PGS
        previous = px.get_scene_config()
        px.set_scene_config(cfg)
        try:
            self.system = px.PhysxCpuSystem()
        finally:
            px.set_scene_config(previous)
        # PhysX generates contacts within contact_offset (SAPIEN: 1 cm). Edge-on-face contacts in a
        # sub-millimetre clearance (the plug task) then come out with the wrong normal and hold
        # the plug on the socket's rim; 2 mm keeps contacts stable at 1 kHz without that. The
        # shape config is process-global and read when a shape is created.
        shape_cfg = px.PhysxShapeConfig()
        shape_cfg.contact_offset = CONTACT_OFFSET
        shape_cfg.rest_offset = 0.0
        px.set_shape_config(shape_cfg)
        systems = [self.system]
        self._render_system = None
        if self._use_sapien_render:
            self._render_system = sapien.render.RenderSystem()
            systems.append(self._render_system)
        self.scene = sapien.Scene(systems)
        self.scene.set_timestep(self.dt)

        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        loader.set_material(ARM_FRICTION ** 2, ARM_FRICTION ** 2, 0.0)
        self.robot = loader.load(str(self.urdf))
        self.robot.set_solver_position_iterations(SOLVER_POSITION_ITERATIONS)
        self.robot.set_solver_velocity_iterations(SOLVER_VELOCITY_ITERATIONS)
        self.robot.set_sleep_threshold(0.0)
        names = [j.name for j in self.robot.active_joints]
        if names != list(ARM_JOINTS):  # qpos/qf follow this order
            raise RuntimeError(f"sapien: unexpected active joints {names}, expected {ARM_JOINTS}")
        for j in self.robot.active_joints:
            j.set_friction(0.0)
            j.set_drive_properties(0.0, 0.0)
            j.set_armature(np.zeros(1, dtype=np.float32))
        links = self.robot.links
        self._links = {lk.name: lk for lk in links}
        if set(self._links) != set(ROBOT_LINKS):
            raise RuntimeError(f"sapien: robot links {sorted(self._links)}, expected {ROBOT_LINKS}")
        self._tool_index = next(i for i, lk in enumerate(links) if lk.name == TOOL_LINK)
        self._tool = links[self._tool_index]
        if self._tool.joint.name != FT_JOINT:
            raise RuntimeError(f"sapien: {TOOL_LINK} hangs on {self._tool.joint.name}, not {FT_JOINT}")
        for lk in links:
            lk.set_linear_damping(0.0)
            lk.set_angular_damping(0.0)
            groups = ([0, 0, _ROBOT_IGNORE, _ROBOT_ID] if lk is self._tool else
                      [_G_DYN | _G_ARM, _G_DYN | _G_STATIC, _ROBOT_IGNORE, _ROBOT_ID])
            for s in lk.collision_shapes:
                s.set_collision_groups(groups)
        # The joint frame in which the engine reports the F/T reaction, relative to the tool link.
        self._j_p, self._j_R = _pose_pR(self._tool.joint.pose_in_child)
        self._tool_shapes = list(self._tool.collision_shapes)  # inert originals, copied per class
        self._tool_classes: dict[float, int] = {}  # object friction -> collision-group bit
        self._supports: dict[str, tuple[object, ObjectSpec]] = {}  # name -> (body, spec)
        self._support_classes: list[float] = []  # frictions every support carries a copy for

        self._com_local = np.array(self.tool.com, dtype=float)
        self._tcp_local = np.array(self.tool.tcp_xyz, dtype=float)
        self._tcp_R_local = self.tool.tcp_in_flange()[1]
        self._mass = float(self.tool.mass)
        self._bodies: dict[str, object] = {}   # name -> rigid component (static or dynamic)
        self._drives: dict[str, object] = {}   # name -> D6 drive of a spring-mounted body
        self._mirror: MirrorRenderer | None = None
        self._sapien_cams: dict[str, object] = {}
        if self._render_system is not None:
            self.scene.set_ambient_light([0.4, 0.4, 0.4])
            self.scene.add_directional_light([0.3, 0.2, -1.0], [0.8, 0.8, 0.8])
        self._last_state: RobotState | None = None
        self._reset_q: np.ndarray | None = None  # q0 from reset() until the first step()
        self.robot.set_qpos(np.asarray(self.config.q0, dtype=np.float32))

    def _urdf_visuals(self) -> str:
        # The URDF loader creates render materials for <visual>: fatal without a render device.
        return self.config.visuals if self._use_sapien_render else "none"

    # -- materials and collision groups ------------------------------------------------------------
    def _tool_class_bit(self, friction: float) -> int:
        """The collision-group bit of the tool copy that meets objects of ``friction``."""
        if friction in self._tool_classes:
            return self._tool_classes[friction]
        if len(self._tool_classes) >= _MAX_CLASSES:
            raise ValueError(
                f"sapien: object friction {friction} would be distinct friction number "
                f"{_MAX_CLASSES + 1}; at most {_MAX_CLASSES} distinct object frictions are supported "
                "(one collision-group bit each, so that tool and support contacts stay exact): "
                "round the coefficients to share values")
        bit = 1 << (_FIRST_CLASS_BIT + len(self._tool_classes))
        px = self._sapien.physx
        target = friction * TOOL_FRICTION
        mu = 2.0 * target - friction ** 2  # (mu + friction^2) / 2 == target
        if mu < 0.0:
            warnings.warn(f"sapien: object friction {friction} > 2 cannot be matched exactly "
                          "under PhysX averaging; the tool contact gets less", stacklevel=3)
            mu = 0.0
        mat = px.PhysxMaterial(mu, mu, 0.0)
        for s in self._tool_shapes:
            if isinstance(s, px.PhysxCollisionShapeSphere):
                c = px.PhysxCollisionShapeSphere(s.radius, mat)
            elif isinstance(s, px.PhysxCollisionShapeCylinder):
                c = px.PhysxCollisionShapeCylinder(s.radius, s.half_length, mat)
            elif isinstance(s, px.PhysxCollisionShapeBox):
                c = px.PhysxCollisionShapeBox(np.asarray(s.half_size, dtype=np.float32), mat)
            else:
                raise TypeError(f"sapien: tool collision shape {type(s).__name__} not supported")
            c.set_local_pose(s.local_pose)
            c.set_collision_groups([0, bit, _ROBOT_IGNORE | _COPY_IGNORE, _ROBOT_ID])
            self._tool.attach(c)
        self._tool_classes[friction] = bit
        return bit

    def _attach_support_copy(self, body, spec: ObjectSpec, friction: float) -> None:
        """Give support ``spec`` a copy of its shape that meets only dynamic objects of ``friction``,
        with a material whose average with theirs (``friction ** 2``) is ``friction * 1.0``."""
        px = self._sapien.physx
        mu = 2.0 * friction * SUPPORT_FRICTION - friction ** 2
        if mu < 0.0:
            warnings.warn(f"sapien: object friction {friction} > 2 cannot be matched exactly "
                          "under PhysX averaging; its support contact gets less", stacklevel=4)
            mu = 0.0
        shape = self._shape(spec, px.PhysxMaterial(mu, mu, 0.0))
        shape.set_collision_groups([self._tool_classes[friction], 0, _COPY_IGNORE, _ROBOT_ID])
        body.attach(shape)

    def _support_class(self, friction: float) -> None:
        """Make every support meet dynamic objects of ``friction`` exactly (lazily, once)."""
        if friction == SUPPORT_FRICTION or friction in self._support_classes:
            return  # a support's own shape already gives (1 + 1) / 2 == 1 * 1
        for body, spec in self._supports.values():
            self._attach_support_copy(body, spec, friction)
        self._support_classes.append(friction)

    def _shape(self, spec: ObjectSpec, material):
        px = self._sapien.physx
        if spec.kind == "box":
            s = px.PhysxCollisionShapeBox(np.asarray(spec.size, dtype=np.float32), material)
        elif spec.kind == "cylinder":
            s = px.PhysxCollisionShapeCylinder(spec.size[0], spec.size[1], material)
            s.set_local_pose(self._sapien.Pose(q=_CYL_Q.astype(np.float32)))
        else:
            s = px.PhysxCollisionShapeSphere(spec.size[0], material)
        return s

    def _visual(self, spec: ObjectSpec):
        r = self._sapien.render
        mat = r.RenderMaterial(base_color=list(spec.rgba))
        if spec.kind == "box":
            shape = r.RenderShapeBox(np.asarray(spec.size, dtype=np.float32), mat)
        elif spec.kind == "cylinder":
            shape = r.RenderShapeCylinder(spec.size[0], spec.size[1], mat)
            shape.set_local_pose(self._sapien.Pose(q=_CYL_Q.astype(np.float32)))
        else:
            shape = r.RenderShapeSphere(spec.size[0], mat)
        body = r.RenderBodyComponent()
        body.attach(shape)
        return body

    # -- scene ---------------------------------------------------------------------------------
    def add_object(self, spec: ObjectSpec) -> None:
        if spec.name in self._bodies:
            raise ValueError(f"sapien: object {spec.name!r} already exists")
        sapien = self._sapien
        px = sapien.physx
        collide = spec.collide
        support = spec.support and collide
        bit = self._tool_class_bit(float(spec.friction)) if collide else 0
        static = spec.mass == 0.0
        if collide and not static:
            self._support_class(float(spec.friction))
        compliant = spec.contact_stiffness is not None and collide
        restitution = 0.0
        if compliant and not static:
            restitution = -2.0 * float(spec.contact_stiffness)  # pair average with 0: -k
            if spec.contact_damping is not None and spec.name not in _DAMPING_WARNED:
                _DAMPING_WARNED.add(spec.name)  # once per object name and process
                warnings.warn(f"sapien: object {spec.name!r}: PhysX compliant-contact damping is "
                              "not exposed by SAPIEN 3.0.3; contact_damping ignored", stacklevel=2)
        mu = float(spec.friction) ** 2
        shape = self._shape(spec, px.PhysxMaterial(mu, mu, restitution))
        if not collide:  # visual-only (a decal): a static body that meets nothing
            groups = [0, 0, 0, 0]
        elif support:  # the tool (its copy for friction 1), arm links, dynamic objects of mu 1
            groups = [bit, _G_ARM, 0, 0]
        elif static:
            groups = [_G_STATIC | bit, _G_DYN, 0, 0]
        else:  # the bit twice: the tool copy and the support copies of this friction meet it
            groups = [_G_DYN | bit, _G_DYN | _G_STATIC | bit, 0, 0]
        shape.set_collision_groups(groups)
        p, R = pose7_split(spec.pose)
        pose = sapien.Pose(p.astype(np.float32), matrix_to_quat(R).astype(np.float32))
        entity = sapien.Entity()
        entity.set_name(spec.name)
        if static and not compliant:
            body = px.PhysxRigidStaticComponent()
            body.attach(shape)
            entity.add_component(body)
        else:
            body = px.PhysxRigidDynamicComponent()
            body.attach(shape)
            mass = float(spec.mass) if not static else float(self.config.extra.get(
                "sapien_spring_mass", SPRING_MASS))
            body.set_mass(mass)
            body.set_inertia(_inertia_diag(spec, mass))
            body.set_cmass_local_pose(sapien.Pose())
            body.set_linear_damping(0.0)
            body.set_angular_damping(CYLINDER_ANGULAR_DAMPING if spec.kind == "cylinder" and not static
                                     else 0.0)
            body.set_solver_position_iterations(SOLVER_POSITION_ITERATIONS)
            body.set_solver_velocity_iterations(SOLVER_VELOCITY_ITERATIONS)
            entity.add_component(body)
            if static:  # spring-mounted: see the module docstring
                body.set_disable_gravity(True)
                body.set_sleep_threshold(0.0)
                k = float(spec.contact_stiffness)
                c = (2.0 * math.sqrt(k * mass) if spec.contact_damping is None
                     else float(spec.contact_damping))
                drive = px.PhysxDriveComponent(body)
                drive.set_parent(None)  # anchored to the world
                axis = frame_with_z(spec.compliance_axis)
                axis_R = np.column_stack([axis[:, 2], axis[:, 0], axis[:, 1]])  # x = normal
                drive.set_pose_in_parent(sapien.Pose(p.astype(np.float32),
                                                     matrix_to_quat(axis_R).astype(np.float32)))
                drive.set_pose_in_child(sapien.Pose(
                    np.zeros(3, dtype=np.float32), matrix_to_quat(R.T @ axis_R).astype(np.float32)))
                drive.set_limit_y(0.0, 0.0)  # (0, 0) locks the axis in SAPIEN
                drive.set_limit_z(0.0, 0.0)
                drive.set_drive_property_x(k, c)
                # Rotation: twist limited to [0, 0]; SAPIEN 3.0.3 leaves swing free whatever its
                # limit, so a stiff, critically damped swing drive holds it. (PhysX lock flags on
                # the body made it drift along the drive axis under friction.)
                drive.set_limit_twist(0.0, 0.0)
                i_max = float(max(body.inertia))
                drive.set_drive_property_swing(SPRING_ROT_STIFFNESS,
                                               2.0 * math.sqrt(SPRING_ROT_STIFFNESS * i_max))
                drive.set_drive_target(sapien.Pose())
                entity.add_component(drive)
                self._drives[spec.name] = drive
        if support:
            for friction in self._support_classes:
                self._attach_support_copy(body, spec, friction)
            self._supports[spec.name] = (body, spec)
        if self._render_system is not None:
            entity.add_component(self._visual(spec))
        entity.set_pose(pose)
        self.scene.add_entity(entity)
        self._bodies[spec.name] = body
        self.objects[spec.name] = spec
        if self._mirror is not None:
            self._mirror.add_object(spec)

    def object_pose(self, name: str) -> np.ndarray:
        pose = self._bodies[name].entity_pose
        return np.concatenate([np.asarray(pose.p, dtype=float), np.asarray(pose.q, dtype=float)])

    def set_object_pose(self, name: str, pose7: np.ndarray) -> None:
        p, R = pose7_split(pose7)
        sapien = self._sapien
        pose = sapien.Pose(p.astype(np.float32), matrix_to_quat(R).astype(np.float32))
        body = self._bodies[name]
        body.entity.set_pose(pose)
        if name in self._drives:  # move the anchor: the new pose is the nominal one
            drive = self._drives[name]
            axis_R = quat_to_matrix(np.asarray(drive.pose_in_parent.q, dtype=float))
            drive.set_pose_in_parent(sapien.Pose(p.astype(np.float32),
                                                 matrix_to_quat(axis_R).astype(np.float32)))
            drive.set_pose_in_child(sapien.Pose(
                np.zeros(3, dtype=np.float32), matrix_to_quat(R.T @ axis_R).astype(np.float32)))
        if isinstance(body, self._sapien.physx.PhysxRigidDynamicComponent):
            body.set_linear_velocity(np.zeros(3, dtype=np.float32))
            body.set_angular_velocity(np.zeros(3, dtype=np.float32))

    # -- robot ---------------------------------------------------------------------------------
    def reset(self, q0: np.ndarray | None = None) -> RobotState:
        q0 = np.asarray(self.config.q0 if q0 is None else q0, dtype=float)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"sapien: q0 must be 7 finite joint angles, got {q0!r}")
        q32 = q0.astype(np.float32)
        zero = np.zeros(7, dtype=np.float32)
        self.robot.set_qpos(q32)  # link poses follow at once, no step needed
        self.robot.set_qvel(zero)
        self.robot.set_qf(zero)
        self.t = 0.0
        # As on PyBullet: the engine fills joint reactions only when it solves a step, and a step
        # now would move the arm, so until the first step() the sensor reports zero and the joints
        # report exactly q0 (float64; the engine holds it as float32) and zero velocity.
        self._reset_q = q0.copy()
        return self.read()

    def step(self, tau: np.ndarray) -> None:
        tau = self.check_torque(tau)
        self.robot.set_qf(tau.astype(np.float32))  # persists in SAPIEN: set on every step
        self.scene.step()
        self.t += self.dt
        self._reset_q = None

    def _flange(self) -> tuple[np.ndarray, np.ndarray]:
        return _pose_pR(self._tool.entity_pose)

    def read(self) -> RobotState:
        p, R = self._flange()
        if self._reset_q is not None:  # reset, not stepped yet: see reset()
            q, dq, w = self._reset_q.copy(), np.zeros(7), np.zeros(6)
        else:
            q = self.robot.get_qpos().astype(np.float64)
            dq = self.robot.get_qvel().astype(np.float64)
            F = self.robot.get_link_incoming_joint_forces()[self._tool_index].astype(np.float64)
            Rj = R @ self._j_R
            f_s = Rj @ F[:3]
            m_s = Rj @ F[3:]
            w = ft_to_tcp_wrench(f_s, m_s, p + R @ self._j_p, p + R @ self._com_local,
                                 p + R @ self._tcp_local, self._mass)
        state = RobotState(self.t, q, dq, self._noisy(w), R, p)
        self._last_state = state
        return state

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        p, R = self._flange()
        return p + R @ self._tcp_local, R @ self._tcp_R_local

    def tcp_twist(self) -> np.ndarray:
        p, R = self._flange()
        # PhysX reports the linear velocity of the centre of mass.
        v_com = np.asarray(self._tool.linear_velocity, dtype=float)
        w = np.asarray(self._tool.angular_velocity, dtype=float)
        return np.concatenate([v_com + cross3(w, R @ (self._tcp_local - self._com_local)), w])

    def contact_wrench(self) -> np.ndarray:
        tcp, _ = self.tcp_pose()
        tool = self._tool
        total = np.zeros(6)
        for c in self.scene.get_contacts():
            b0, b1 = c.bodies
            if b0 == tool:
                sign = -1.0  # the point impulse acts on bodies[0]: the tool's push is its negative
            elif b1 == tool:
                sign = 1.0
            else:
                continue
            for pt in c.points:
                f = sign * np.asarray(pt.impulse, dtype=float) / self.dt
                total[:3] += f
                total[3:] += cross3(np.asarray(pt.position, dtype=float) - tcp, f)
        return total

    def apply_link_force(self, link: str, force: np.ndarray, point: np.ndarray | None = None) -> None:
        force, point = self.check_link_force(link, force, point)
        lk = self._links[link]
        # PhysX clears accumulated forces after each simulate: this acts for the next step only
        # (tests/test_disturbance.py checks it).
        if point is None:
            lk.add_force_torque(force.astype(np.float32), np.zeros(3, dtype=np.float32))
        else:
            lk.add_force_at_point(force.astype(np.float32), point.astype(np.float32))

    def link_com(self, link: str) -> np.ndarray:
        self.check_link(link)
        lk = self._links[link]
        p, R = _pose_pR(lk.entity_pose)
        return p + R @ np.asarray(lk.cmass_local_pose.p, dtype=float)

    # -- rendering -----------------------------------------------------------------------------
    def render(self, camera: str) -> CameraImage:
        spec = self.cameras[camera]
        cam_p, cam_R = camera_pose(spec, self.tool, *self._flange())
        if self._render_system is not None:
            return self._render_sapien(spec, cam_p, cam_R)
        if self._mirror is None:
            self._mirror = MirrorRenderer(self.tool, visuals=self.config.visuals)
            for s in self.objects.values():
                self._mirror.add_object(s)
        q = self.robot.get_qpos().astype(np.float64)
        poses = {name: self.object_pose(name) for name in self.objects}
        return self._mirror.render(spec, q, poses, cam_p, cam_R, self.t)

    def _render_sapien(self, spec, cam_p: np.ndarray, cam_R: np.ndarray) -> CameraImage:
        sapien = self._sapien
        cam = self._sapien_cams.get(spec.name)
        if cam is None:
            cam = self.scene.add_camera(spec.name, spec.width, spec.height,
                                        math.radians(spec.fov_deg), spec.near, spec.far)
            self._sapien_cams[spec.name] = cam
        cam.entity.set_pose(sapien.Pose(cam_p.astype(np.float32),
                                        matrix_to_quat(cam_R @ _CV_TO_SAPIEN).astype(np.float32)))
        self.scene.update_render()
        cam.take_picture()
        rgba = np.asarray(cam.get_picture("Color"))
        rgb = (np.clip(rgba[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        depth = None
        if spec.depth:
            depth = (-np.asarray(cam.get_picture("Position"))[..., 2]).astype(np.float32)
        return CameraImage(spec.name, self.t, rgb, depth, spec.intrinsics(),
                           np.concatenate([cam_p, matrix_to_quat(cam_R)]), "sapien")

    def close(self) -> None:
        if getattr(self, "_mirror", None) is not None:
            self._mirror.close()
        self._mirror = None
        self._sapien_cams = {}
        self._bodies = {}
        self._drives = {}
        self._supports = {}
        self.robot = None
        self.scene = None
        self.system = None
