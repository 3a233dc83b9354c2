"""Plug in EV charger: insert the held plug into a tight socket against a large resistance.

The socket is a block with a square hole (24 mm plug, ``clearance`` per side), mounted on a
pedestal, its face tilted up to 15 degrees and turned about the vertical; walls and bottom are
compliant (``contact_stiffness``, the task's documented parameter). The hole's entrance has a 45°
lead-in chamfer ``chamfer_mm`` (4 mm) per side, as a charger socket's housing has: a plug that
touches within 4 mm (plus the clearance) of the axis lands on the chamfer, whose normal force points
it to the hole, and a hybrid controller that is compliant across the axis slides in (the paper's
challenge 2, "sensing incorrect contact ... and adjusting ... based on force feedback"). Variant
``tight`` has no chamfer: the socket of the figures before it (``docs/evaluation.md``), whose
sub-millimetre entrance no 64 px view resolves. Between ``latch_depth`` (8 mm)
and 24 mm of insertion a latch resists with ``resistance_n``: elasto-plastic (stick-slip) friction
along the axis applied to the plug (privileged task physics, standing in for the charger's contact
springs). An anchor follows the plug through a stiff spring ``k_latch``; while the spring force is
below ``F_res`` the plug sticks (spring plus damping), beyond it the anchor slides and the plug
meets a constant ``F_res``: the plug moves only under a sustained axial push above ``F_res`` and
stops when the push drops. (A regularised Coulomb law ``F_res tanh(v / v0)`` needs ``v0`` above
``F_res dt / m`` ≈ 3 cm/s to be stable at 1 kHz, which turns the latch into a damper.)

Scaling: the paper's charger needs ≈160 N. The simulated Panda delivers ≈150 N along the
insertion axis in this layout (joint 6's 12 N*m effort limit binds first), so the resistance is
scaled by 0.45 to 65-80 N, leaving the same kind of margin a person has.

Stages (accumulated): ``contact`` (the plug touches the socket face near the hole), ``match`` (the
tip is inside the hole), ``plug_in`` (depth ≥ 27 mm of 30; 0.5 for a partial insertion ≥ 15 mm).
Ground-truth frame in contact: x along the insertion axis (the motion intent; resistance and
friction along it make the power dissipative), z along the socket's lateral x axis (any
perpendicular is equivalent for a square-symmetric constraint; we fix one for evaluation).
"""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat
from fp_adapter_sims.base import Backend, ObjectSpec
from fp_adapter_sims.robot import PLUG
from fp_adapter_sims.tasks.base import TABLE_TOP, ContactLimits, GTFrame, Task, table_spec

__all__ = ["Plug"]

PLUG_HALF = 0.012  # m, half side of the square plug
HOLE_DEPTH = 0.03  # m
BLOCK_HALF = 0.04  # m, half side of the socket block
BLOCK_DEPTH = 0.05  # m
CHAMFER_MM = 4.0  # mm, depth and width of the 45 degree lead-in per side
LATCH = (0.008, 0.024)  # m, depth range of the resistance
K_LATCH = 2.0e4  # N/m, stick stiffness of the latch (k dt^2 / m << 1 at 1 kHz)
C_LATCH = 150.0  # N*s/m, damping while sticking


def socket_parts(hw: float, chamfer: float) -> dict[str, tuple]:
    """The socket's boxes in the socket frame S (origin at the centre of the entrance, z the
    outward face normal): name -> (half extents m, centre m, rotation in S, surface normal in S
    along which the part is compliant).

    ``hw``: the hole's half width (m); ``chamfer``: the 45° lead-in's depth and width (m, 0 for
    none). With a chamfer the walls are two layers: below ``-chamfer`` the hole's width, above it
    widened by ``chamfer`` per side, and one slanted plate per side whose face runs from the hole's
    edge at depth ``chamfer`` to the widened edge at the face. The plates overlap at the corners,
    where their faces meet in the funnel's valley.
    """
    B, D, c = BLOCK_HALF, HOLE_DEPTH, chamfer
    if not 0.0 <= c < min(D, B - hw):
        raise ValueError(f"plug socket: chamfer {c} m must be in [0, {min(D, B - hw)}) m")
    eye = np.eye(3)
    parts: dict[str, tuple] = {
        "socket_bottom": ((B, B, (BLOCK_DEPTH - D) / 2), np.array([0, 0, -(D + BLOCK_DEPTH) / 2]),
                          eye, eye[2]),
    }

    def walls(tag: str, w: float, z0: float, z1: float) -> None:
        """Four walls around an opening of half width ``w`` between depths z0 > z1 (m)."""
        hz, zc = (z0 - z1) / 2, (z0 + z1) / 2
        parts[f"socket_wall_px{tag}"] = (((B - w) / 2, B, hz), np.array([(B + w) / 2, 0, zc]), eye,
                                         eye[0])
        parts[f"socket_wall_nx{tag}"] = (((B - w) / 2, B, hz), np.array([-(B + w) / 2, 0, zc]), eye,
                                         eye[0])
        parts[f"socket_wall_py{tag}"] = ((w, (B - w) / 2, hz), np.array([0, (B + w) / 2, zc]), eye,
                                         eye[1])
        parts[f"socket_wall_ny{tag}"] = ((w, (B - w) / 2, hz), np.array([0, -(B + w) / 2, zc]), eye,
                                         eye[1])

    if c == 0.0:
        walls("", hw, 0.0, -D)
        return parts
    walls("", hw, -c, -D)
    walls("_top", hw + c, 0.0, -c)
    s2 = math.sqrt(0.5)
    # +x plate: local x into the material, local y along S's y, local z up the slope.
    m, t = np.array([s2, 0.0, -s2]), np.array([s2, 0.0, s2])
    rot_px = np.column_stack([m, eye[1], t])
    centre_px = np.array([hw + c / 2, 0.0, -c / 2]) + m * c / 2
    half = (c / 2, hw + c, c * s2)
    for k, side in enumerate(("px", "py", "nx", "ny")):
        rz = axis_angle_to_matrix([0, 0, 1], k * math.pi / 2)
        parts[f"socket_chamfer_{side}"] = (half, rz @ centre_px, rz @ rot_px,
                                           rz @ np.array([-s2, 0.0, s2]))
    return parts


class Plug(Task):
    name = "plug"
    tool = PLUG
    stages = ("contact", "match", "plug_in")
    half_credit = ("plug_in",)
    duration_s = 16.0
    power_source_prior = {"free": "structural", "insertion": "dissipative"}
    force_band_n = (60.0, 110.0)
    variants = {"default": {}, "tight": {"chamfer_mm": 0.0}}
    #: The latch needs a sustained 65-80 N along the insertion axis, which the hole leaves
    #: position-controlled (Table I): the Cartesian impedance builds it from the lag of the
    #: target. As the expert commands it: 7000 N/m along tool z (the insertion axis; the top of the
    #: expert's 5000-7000 N/m, so 80 N needs 11.4 mm of lag), 3000 N/m across and 200 N*m/rad, a
    #: 2 cm/s cap on the force axes, 10 N*m on the torques; and 110 N of contact force, which the
    #: expert allows along the axis. 110 N is declared on all three translational axes: the limit
    #: is per axis of the force-control frame, which is the insertion frame only under the local
    #: policy (under global authority it is world-aligned, the axis up to 15 deg off vertical);
    #: the lateral axes are force-controlled at 0 N in contact, so the higher bound there costs
    #: nothing. 110 N is within the robot's 120 N and below the Panda's ~150 N along the axis.
    contact_limits = ContactLimits(stiffness=(3000.0, 3000.0, 7000.0, 200.0, 200.0, 200.0),
                                   max_contact_wrench=(110.0, 110.0, 110.0, 10.0, 10.0, 10.0),
                                   max_force_axis_speed=(0.02, 0.3))

    def sample(self, rng: np.random.Generator) -> dict:
        u = rng.uniform
        return {
            "socket_xy": [u(0.56, 0.66), u(-0.08, 0.08)],
            "socket_height": u(0.07, 0.09),
            "tilt_deg": u(0.0, 15.0),
            "tilt_dir_deg": u(0.0, 360.0),
            "yaw_deg": u(-25.0, 25.0),
            "clearance_mm": u(0.4, 0.8),
            "resistance_n": u(65.0, 80.0),
            "friction": u(0.15, 0.3),
            "contact_stiffness": float(u(4e4, 7e4)),
            "socket_rgba": [float(u(0.1, 0.3)), float(u(0.1, 0.3)), float(u(0.1, 0.3)), 1.0],
            "chamfer_mm": CHAMFER_MM,  # not drawn: the socket's design, fixed per variant
        }

    # -- geometry --------------------------------------------------------------------------------
    def socket_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Origin (centre of the entrance, m) and rotation of the socket: its z is the outward
        face normal, so the insertion direction is ``-R[:, 2]``."""
        p = self.params
        t = math.radians(p["tilt_dir_deg"])
        R = (axis_angle_to_matrix([math.cos(t), math.sin(t), 0.0], math.radians(p["tilt_deg"]))
             @ axis_angle_to_matrix([0, 0, 1], math.radians(p["yaw_deg"])))
        o = np.array([*p["socket_xy"], TABLE_TOP + p["socket_height"]])
        return o, R

    def build(self, backend: Backend, params: dict) -> None:
        self.params = p = params
        backend.add_object(table_spec())
        o, R = self.socket_frame()
        self.o, self.R = o, R
        hw = PLUG_HALF + p["clearance_mm"] * 1e-3
        k = p["contact_stiffness"]
        rgba = tuple(p["socket_rgba"])
        for name, (half, centre, rot, normal) in socket_parts(hw, p["chamfer_mm"] * 1e-3).items():
            pose = (*(o + R @ centre), *matrix_to_quat(R @ rot))
            backend.add_object(ObjectSpec(name, "box", tuple(map(float, half)), pose=pose,
                                          rgba=rgba, friction=p["friction"], contact_stiffness=k,
                                          contact_damping=2 * 0.7 * math.sqrt(k * 2.0),
                                          compliance_axis=tuple(R @ normal)))
        bottom = o - R[:, 2] * BLOCK_DEPTH
        ped_h = max(bottom[2] - TABLE_TOP - 0.01, 0.01)
        backend.add_object(ObjectSpec("pedestal", "box", (0.03, 0.03, ped_h / 2),
                                      pose=(o[0], o[1], TABLE_TOP + ped_h / 2, 1, 0, 0, 0),
                                      rgba=(0.5, 0.5, 0.55, 1.0), friction=0.5))
        self.max_depth = -1.0
        self._prev_depth: float | None = None
        self._anchor: float | None = None
        self.latch_force = 0.0

    def start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.o + 0.09 * self.R[:, 2] + np.array([-0.06, 0.0, 0.0]), self.plug_rotation()

    def plug_rotation(self) -> np.ndarray:
        """Tool rotation that lines the plug up with the hole: tool z along the insertion
        direction, tool x along the socket's x."""
        a = -self.R[:, 2]
        x = self.R[:, 0]
        return np.column_stack([x, np.cross(a, x), a])

    # -- privileged state ------------------------------------------------------------------------
    def tip_in_socket(self, backend: Backend) -> np.ndarray:
        """Plug tip (the TCP) in the socket frame, m; ``-z`` is the insertion depth."""
        tcp, _ = backend.tcp_pose()
        return self.R.T @ (tcp - self.o)

    def on_tick(self, backend: Backend, t: float) -> None:
        s = self.tip_in_socket(backend)
        depth = -float(s[2])
        prev = self._prev_depth
        self._prev_depth = depth
        if prev is None or not (LATCH[0] <= depth <= LATCH[1]) or math.hypot(s[0], s[1]) > 0.01:
            self._anchor = None
            self.latch_force = 0.0
            return
        if self._anchor is None:
            self._anchor = depth
        f_res = self.params["resistance_n"]
        stretch = depth - self._anchor
        if abs(stretch) * K_LATCH > f_res:  # slip: the anchor follows, the force saturates
            self._anchor = depth - math.copysign(f_res / K_LATCH, stretch)
            f = -math.copysign(f_res, stretch)
        else:
            v = (depth - prev) / backend.dt
            f = max(-f_res, min(f_res, -K_LATCH * stretch - C_LATCH * v))
        self.latch_force = f
        tcp, _ = backend.tcp_pose()
        backend.apply_external_force(f * -self.R[:, 2], tcp)  # along -insertion: resists

    def privileged(self, backend: Backend) -> dict:
        s = self.tip_in_socket(backend)
        return {"socket_origin": self.o.copy(), "socket_R": self.R.copy(), "tip_in_socket": s,
                "latch_force_n": self.latch_force,
                "depth": -float(s[2]), "lateral": float(math.hypot(s[0], s[1])),
                "hole_half_width": PLUG_HALF + self.params["clearance_mm"] * 1e-3}

    def update_stages(self, backend: Backend, t: float) -> None:
        pr = self.privileged(backend)
        depth, lateral = pr["depth"], pr["lateral"]
        self.max_depth = max(self.max_depth, depth)
        tr = self.tracker
        touching = (float(np.linalg.norm(backend.contact_wrench()[:3])) > 1.0
                    or abs(self.latch_force) > 1.0)
        if touching and lateral < 0.02 and depth > -0.004:
            tr.mark("contact", t)
        if depth > 0.003 and lateral < pr["hole_half_width"]:
            tr.mark("match", t)
        if depth >= 0.027:
            tr.mark("plug_in", t)
        elif depth >= 0.015:
            tr.mark("plug_in", t, 0.5)

    def phase(self, backend: Backend) -> str:
        """``"insertion"`` while the plug is at or in the socket *and loaded* (contact or latch
        force ≥ 0.5 N); a seated plug the operator has let go of is ``"free"``: no signal
        defines a frame there."""
        pr = self.privileged(backend)
        near = pr["lateral"] < 0.02 and pr["depth"] > -0.004
        loaded = (float(np.linalg.norm(backend.contact_wrench()[:3])) >= 0.5
                  or abs(self.latch_force) >= 0.5)
        return "insertion" if near and loaded and self.tracker.reached.get("contact") else "free"

    def gt_frame(self, backend: Backend) -> GTFrame:
        tcp, _ = backend.tcp_pose()
        if self.phase(backend) != "insertion":
            return GTFrame(tcp, np.eye(3), "none")
        x = -self.R[:, 2]
        z = self.R[:, 0]
        return GTFrame(tcp, np.column_stack([x, np.cross(z, x), z]), "insertion_axis")

    def metrics(self, backend: Backend) -> dict:
        return {"max_depth_mm": round(1e3 * self.max_depth, 2)}
