"""Hybrid force-position controller, torque level at 1 kHz (the paper's execution layer).

It mirrors the Flexiv RDK *non-real-time Cartesian motion-force* mode (``NRT_CARTESIAN_MOTION_FORCE``:
``SetForceControlFrame``, ``SetForceControlAxis``, ``SetMaxContactWrench``,
``SetCartesianImpedance``, ``SendCartesianMotionForce``), but takes all of those as **one atomic
command** (:class:`MotionForceCommand`) so that pose, reference wrench, frame and axes never disagree
for a tick. The command, the robot's limits, the settings and the errors are the types of
:mod:`fp_adapter.runtime.controller_types`.

Control law, at every tick, with the force-control frame ``F`` (rotation ``R_F`` in the world, origin
at the TCP), selection ``S = diag(force_axes)`` in ``F`` and ``T = blockdiag(R_F, R_F)``::

    (x_r, xi_r, a_r) = reference(x_d, xi_d, a_d)          (bounded reference, below)
    P_f = T S T^T,  P_m = I - P_f                         (world-axes projectors)
    F_m = clip_F( K e + D (xi_r - xi) ) + Lambda a_r       (impedance, motion axes)
    F_f = T S ( w_r + k_p (w_r - w) + k_i int(w_r - w) - D_f xi_F - c(xi_F) )   (force axes)
    tau = J^T (P_m F_m + F_f) + h(q, dq) + N^T tau_0 - B(dq)

``e`` = pose error of the TCP against the *reference* ``x_r`` (position, rotation vector) in world
axes; ``K``, ``D`` the Cartesian impedance, given in TCP axes, with ``D = 2 zeta sqrt(K Lambda_ii)``;
``Lambda`` the operational-space inertia; ``w`` the F/T reading (robot on environment, about the
TCP, world axes) after a first-order low-pass; ``w_r`` the slew-limited reference; ``c`` the
velocity cap on force axes (contact-loss protection); ``N^T = I - J^T Lambda J M^-1`` the
dynamically consistent null-space projector of the posture torque ``tau_0``. ``clip_F`` limits the
motion wrench, in ``F`` axes, to the max contact wrench (Flexiv's semantics for motion axes).

**Bounded reference** (what Flexiv's and libfranka's controllers do with a streamed target): the
impedance never tracks the commanded pose ``x_d`` (with its feed-forward twist ``xi_d`` and
acceleration ``a_d``) directly but a reference ``(x_r, xi_r, a_r)`` that follows it with its speed
and acceleration bounded, translation and rotation each by its own norm limit
(``ControllerLimits.max_speed`` / ``max_accel``). Per 3-D block, with ``e_r = x_r - x_d`` (rotation
vector of ``R_r R_d^T`` for the orientation)::

    s(e)  = k_p |e|                                  for |e| <= a_b / k_p^2     (linear region)
          = sqrt(2 a_b (|e| - a_b / (2 k_p^2)))      beyond                     (braking curve)
    v*    = clip_|.|( xi_d - s(e) e / |e|,  v_max )
    a_r   = clip_|.|( a_d + k_v (v* - xi_r),  a_max ),   xi_r <- clip_|.|(xi_r + a_r dt, v_max)

``a_b = brake_fraction * a_max`` (the braking curve leaves room for the velocity loop's lag) and
``k_v = 4 k_p`` (critically damped in the linear region, natural frequency
``ControllerSettings.reference_bandwidth = 2 k_p``). A target that moves within the limits with a
consistent twist is tracked exactly; a jump of any size becomes a trapezoidal move of at most
``v_max``. Along force-controlled axes the reference follows the measured pose and twist (so
releasing a force axis starts from where the TCP is, with no snap) and its acceleration there is
zero. The reference restarts from the measured pose and twist on the first tick after
:meth:`~HybridForcePositionController.reset`, after a fault latches and after ``clear_fault()``.

**Joint speeds** (URDF velocity limits ``dq_max_i``, ``RobotModel.dq_max``). A governor scales the
reference's speed limits by ``g = clip(min_i (dq_max_i - |dq_i|) / ((1 - joint_speed_onset)
dq_max_i), 0, 1)``, so a path through a poorly conditioned posture slows the reference itself
instead of letting it run away from the TCP; the barrier ``B_i = joint_speed_gain / (M^-1)_ii *
(|dq_i| - joint_barrier_onset dq_max_i) sign(dq_i)`` (zero below that onset) is the backstop: the
excess decays at the rate ``joint_speed_gain`` (1/s) whatever the joint's inertia.

The integrator of a force axis is frozen while that axis is out of contact (``|w| <
contact_threshold``) and clamped (anti-windup); at touch-down the reference restarts from the
measured force and ramps to the target (touching down with the integrator running spiked the force
in the feasibility probe: SIM_NOTES.md).

**Faults.** A command that is malformed, non-finite or out of the :class:`ControllerLimits` raises
:class:`CommandRejected`, naming the field; the controller keeps executing the last accepted
command. ``set_command`` re-checks the finiteness of every field (a frozen command's arrays can
still be made writeable and changed after validation), and every tick the compiled law checks the
installed command, the joint state and the F/T reading before anything enters a filter. A filtered
contact wrench beyond ``fault_ratio * max_contact_wrench`` on any axis, a non-finite F/T reading
(the filter keeps its last finite value; before the first finite reading it reads zero and is
seeded by that reading), a non-finite joint state or installed command, or a non-finite torque
latches a fault: force axes are released, the pose target becomes the pose at the fault,
stiffness drops to ``fault_stiffness_scale`` of the command's, and commands are refused with
:class:`ControllerFault` until :meth:`HybridForcePositionController.clear_fault`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from fp_adapter.runtime.controller_kernels import (
    _mmt3,
    _mtv,
    _mv,
    _reference_step,
    _rotvec,
    _spd_inverse,
)
from fp_adapter.runtime.controller_types import (
    DEFAULT_MAX_CONTACT_WRENCH,
    DEFAULT_STIFFNESS,
    CommandRejected,
    ControllerFault,
    ControllerSettings,
    FaultInfo,
    MotionForceCommand,
    _norm,
)
from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter.spatial import quat_to_matrix, rotvec_to_matrix

__all__ = ["HybridForcePositionController"]


# Layout of the packed arrays handed to the compiled law (offsets into 1-D float64 arrays).
# Command P: pd 0:3 | Rd 3:12 | twist 12:18 | accel 18:24 | K 24:30 | 2*zeta 30:36 | T 36:72 |
#            S 72:78 | target 78:84 | wmax 84:90 | wfault 90:96 | cap 96:102
# Gains G:   Df 0:6 | kcap 6:12 | ilim 12:18 | thr 18:24 | slew*dt 24:30 | kp 30 | ki*dt 31 |
#            alpha 32 | kn 33 | dn 34 | tau_max 35:42 | q_null 42:49 | dq_max 49:56 |
#            joint onset 56 | joint gain 57 | v_max 58:60 | a_max 60:62 | ref k_p 62 | ref k_v 63 |
#            dt 64 | brake fraction 65 | barrier onset 66
# State Z:   w_filt 0:6 | w_ref 6:12 | k_i*integral 12:18 | in_contact 18:24 | p_r 24:27 |
#            R_r 27:36 | xi_r 36:42 | a_r 42:48 | reference live 48 | filter seeded 49 |
#            h of the last good tick 50:57
_P_LEN, _G_LEN, _Z_LEN = 102, 67, 57
OK, FAULT_WRENCH, FAULT_NONFINITE, FAULT_SENSOR, FAULT_INPUT = 0, 1, 2, 3, 4
#: Which command field each packed slice of P comes from (for the fault message).
_P_FIELDS = ((0, 12, "pose"), (12, 18, "twist"), (18, 24, "accel"), (24, 30, "stiffness"),
             (30, 36, "damping_ratio"), (36, 72, "force_frame"), (72, 78, "force_axes"),
             (78, 84, "wrench"), (84, 96, "max_contact_wrench"),
             (96, 102, "max_force_axis_speed"))
_CMD_ARRAYS = ("pose", "wrench", "force_frame", "twist", "accel", "stiffness", "damping_ratio",
               "max_contact_wrench")
#: A command's settings: every field but the motion target (pose, twist, accel).
_SETTINGS_ARRAYS = ("wrench", "force_frame", "stiffness", "damping_ratio", "max_contact_wrench")
_SETTINGS_FIELDS = (*_SETTINGS_ARRAYS, "force_axes", "max_force_axis_speed")


@dataclass
class _InstalledSettings:
    """The packing of the last fully installed command's settings (P[24:], the force frame's
    ``T``, the selection ``S``) and, once computed, the map ``rel = T^T T`` between two commands
    with those settings (and ``|rel|``)."""

    cmd: MotionForceCommand
    packed: np.ndarray
    T: np.ndarray
    S: np.ndarray
    rel: np.ndarray | None = None
    abs_rel: np.ndarray | None = None


@njit(cache=True, fastmath=False)
def _hybrid_law(q, dq, w, J, Minv, h, p, R, P, G, Z, tau):  # pragma: no cover - compiled
    """The control law of the module docstring; writes ``tau`` and updates the state ``Z``.

    Runs compiled (numba): the same law in numpy glue cost ~100 us per tick, 5x the physics step.
    ``_hybrid_law.py_func`` is the identical pure-Python version, used by the tests as reference.
    Returns OK; FAULT_INPUT (non-finite joint state, model quantities or installed command: nothing
    is written); FAULT_WRENCH (filtered wrench beyond the fault threshold: nothing is written, the
    filter included); FAULT_SENSOR (a non-finite F/T reading: the filter keeps its value, ``tau``
    is written from it); FAULT_NONFINITE (a non-finite torque: ``tau`` is not written).
    """
    for i in range(7):
        if not (np.isfinite(q[i]) and np.isfinite(dq[i]) and np.isfinite(h[i])):
            return FAULT_INPUT
    for i in range(P.shape[0]):
        if not np.isfinite(P[i]):
            return FAULT_INPUT
    sensor_ok = True
    for i in range(6):
        if not np.isfinite(w[i]):
            sensor_ok = False
    for i in range(7):  # pinocchio fills the upper triangle of M^-1 only
        for j in range(i):
            Minv[i, j] = Minv[j, i]
    T = P[36:72].reshape(6, 6)
    S = P[72:78]
    wf = Z[0:6].copy()
    if sensor_ok:
        if Z[49] < 0.5:  # first finite reading seeds the filter
            wf[:] = w
        else:
            for i in range(6):
                wf[i] += G[32] * (w[i] - wf[i])
    wF = _mtv(T, wf)
    for i in range(6):
        if abs(wF[i]) > P[90 + i]:
            return FAULT_WRENCH
    if sensor_ok:
        Z[0:6] = wf
        Z[49] = 1.0
    X = np.zeros((7, 6))  # M^-1 J^T
    for i in range(7):
        for k in range(6):
            s = 0.0
            for j in range(7):
                s += Minv[i, j] * J[k, j]
            X[i, k] = s
    Li = np.zeros((6, 6))  # J M^-1 J^T
    for i in range(6):
        for k in range(i, 6):
            s = 0.0
            for j in range(7):
                s += J[i, j] * X[j, k]
            Li[i, k] = s
            Li[k, i] = s
        Li[i, i] += 1e-6
    Lam = _spd_inverse(Li)
    xi = _mv(J, dq)
    _reference_step(p, R, xi, dq, P, G, Z)
    # Motion part: Cartesian impedance in TCP axes around the reference, clipped per force-frame
    # axis.
    Rr = Z[27:36].reshape(3, 3)
    e = np.empty(6)
    e[:3] = Z[24:27] - p
    e[3:] = _rotvec(_mmt3(Rr, R))
    ev = Z[36:42] - xi
    K = P[24:30]
    Fw = np.empty(6)  # impedance wrench, world axes
    for blk in range(2):
        o = 3 * blk
        et = _mtv(R, e[o:o + 3])
        vt = _mtv(R, ev[o:o + 3])
        ft = np.empty(3)
        for i in range(3):
            lam_ii = 0.0  # (R^T Lambda_blk R)_ii: apparent inertia along TCP axis i
            for a in range(3):
                for b in range(3):
                    lam_ii += R[a, i] * Lam[o + a, o + b] * R[b, i]
            d = P[30 + o + i] * np.sqrt(K[o + i] * max(lam_ii, 1e-6))
            ft[i] = K[o + i] * et[i] + d * vt[i]
        Fw[o:o + 3] = _mv(R, ft)
    FF = _mtv(T, Fw)  # force-frame axes
    xiF = _mtv(T, xi)
    La = _mv(Lam, Z[42:48])  # feed-forward of the reference acceleration ...
    LaF = _mtv(T, La)
    for i in range(6):
        FF[i] = min(max(FF[i], -P[84 + i]), P[84 + i]) + LaF[i]
        if S[i] > 0.5:
            # Force axis (... which it replaces): slew-limited reference restarted at touch-down,
            # PI with a frozen, clamped integrator out of contact, damping and the speed cap.
            tgt = P[78 + i]
            contact = abs(wF[i]) > G[18 + i]
            if contact and Z[18 + i] < 0.5:
                Z[6 + i] = min(max(wF[i], min(0.0, tgt)), max(0.0, tgt))
            Z[18 + i] = 1.0 if contact else 0.0
            if contact:
                Z[6 + i] += min(max(tgt - Z[6 + i], -G[24 + i]), G[24 + i])
            else:
                Z[6 + i] = tgt
            err = Z[6 + i] - wF[i]
            if contact:
                Z[12 + i] = min(max(Z[12 + i] + G[31] * err, -G[12 + i]), G[12 + i])
            over = max(abs(xiF[i]) - P[96 + i], 0.0) * np.sign(xiF[i])
            FF[i] = Z[6 + i] + G[30] * err + Z[12 + i] - G[i] * xiF[i] - G[6 + i] * over
    F = _mv(T, FF)
    # Posture in the dynamically consistent null space: tau_0 - J^T Lambda J M^-1 tau_0.
    t0 = G[33] * (G[42:49] - q) - G[34] * dq
    tn = t0 - _mtv(J, _mv(Lam, _mtv(X, t0)))
    out = _mtv(J, F) + h + tn
    for i in range(7):  # joint speed barrier: the excess over the onset decays at G[57] (1/s)
        over = abs(dq[i]) - G[66] * G[49 + i]
        if over > 0.0:
            out[i] -= G[57] / max(Minv[i, i], 1e-9) * over * np.sign(dq[i])
    for i in range(7):
        if not np.isfinite(out[i]):
            return FAULT_NONFINITE
    for i in range(7):
        tau[i] = min(max(out[i], -G[35 + i]), G[35 + i])
        Z[50 + i] = h[i]
    return FAULT_SENSOR if not sensor_ok else OK


class HybridForcePositionController:
    """The 1 kHz law of the module docstring: ``set_command(cmd)``, then per tick
    ``compute(t, q, dq, wrench) -> tau``."""

    def __init__(self, model: RobotModel, settings: ControllerSettings | None = None) -> None:
        self.model = model
        self.s = s = settings or ControllerSettings()
        pair = lambda v: [v[0]] * 3 + [v[1]] * 3  # noqa: E731
        self._G = np.zeros(_G_LEN)
        G = self._G
        G[0:6] = pair(s.force_damping)
        G[6:12] = pair(s.speed_cap_gain)
        G[12:18] = pair(s.integral_limit)
        G[18:24] = pair(s.contact_threshold)
        G[24:30] = np.array(pair(s.wrench_slew)) * s.dt
        G[30] = s.force_kp
        G[31] = s.force_ki * s.dt
        G[32] = 1.0 - math.exp(-2.0 * math.pi * s.ft_cutoff_hz * s.dt)
        G[33] = s.null_stiffness
        G[34] = s.null_damping
        G[35:42] = model.tau_max
        G[49:56] = model.dq_max
        G[56] = s.joint_speed_onset
        G[57] = s.joint_speed_gain
        G[66] = s.joint_barrier_onset
        G[58:60] = s.limits.max_speed
        G[60:62] = s.limits.max_accel
        G[62] = 0.5 * s.reference_bandwidth  # k_p; k_v = 4 k_p: critically damped, w_n = 2 k_p
        G[63] = 2.0 * s.reference_bandwidth
        G[64] = s.dt
        G[65] = s.brake_fraction
        self._P = np.zeros(_P_LEN)
        self._settings: _InstalledSettings | None = None
        self._Z = np.zeros(_Z_LEN)
        self._tau = np.zeros(7)
        self.cmd: MotionForceCommand | None = None
        self.fault: FaultInfo | None = None
        self.rejected = 0
        self.reset()

    # -- commands ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget filter, integrator, reference, posture and command (call after a backend reset)."""
        self._Z[:] = 0.0
        self._started = False
        self._pending_hold = None
        self.cmd = None
        self._settings = None
        self.fault = None
        if self.s.q_null is not None:
            self._G[42:49] = self.s.q_null

    @property
    def wrench_filtered(self) -> np.ndarray:
        """Low-passed F/T wrench (N, N*m; robot on environment, about the TCP, world axes)."""
        return self._Z[0:6].copy()

    @property
    def reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The bounded reference the impedance tracks: position (m), rotation matrix, twist
        ``[v, w]`` (m/s, rad/s) and acceleration (m/s^2, rad/s^2), world axes; valid after a tick
        (module docstring)."""
        Z = self._Z
        return (Z[24:27].copy(), Z[27:36].reshape(3, 3).copy(), Z[36:42].copy(),
                Z[42:48].copy())

    @property
    def wrench_reference(self) -> np.ndarray:
        """Current slew-limited reference on force axes, in force-frame axes (N, N*m)."""
        return self._Z[6:12] * self._P[72:78]

    @property
    def pose_target(self) -> np.ndarray:
        """The pose target being executed, ``[x, y, z, qw, qx, qy, qz]`` (world, m): the installed
        command's pose, advanced by :meth:`advance_target` since; NaN before any command."""
        from fp_adapter.spatial import matrix_to_quat

        if self.cmd is None:
            return np.full(7, np.nan)
        return np.concatenate([self._P[0:3], matrix_to_quat(self._P[3:12].reshape(3, 3))])

    def set_command(self, cmd: MotionForceCommand) -> None:
        """Accept ``cmd`` atomically, or raise (:class:`CommandRejected`, :class:`ControllerFault`)
        and keep executing the previous one.

        A command that carries the installed command's own settings arrays (a
        :meth:`MotionForceCommand.with_motion` of it: the 1 kHz stream) has only its pose, twist
        and acceleration checked and packed; its settings were checked when they were installed
        and are read-only (one made writeable again takes the full checks)."""
        if self.fault is not None:
            self.rejected += 1
            raise ControllerFault(f"controller fault latched at t={self.fault.t:.3f}s "
                                  f"({self.fault.reason}); call clear_fault() first")
        if not isinstance(cmd, MotionForceCommand):
            self.rejected += 1
            raise CommandRejected(f"expected a MotionForceCommand, got {type(cmd).__name__}")
        shared = self._shares_settings(cmd)
        try:
            if shared:
                self._check_motion(cmd)
            else:
                self._check_finite(cmd)
                self._check_limits(cmd)
        except CommandRejected:
            self.rejected += 1
            raise
        self._install(cmd, shared)

    def _shares_settings(self, cmd: MotionForceCommand) -> bool:
        """Whether ``cmd``'s settings (every field but pose, twist and accel) are the very
        objects of the last fully installed command, its arrays still read-only."""
        st = self._settings
        if st is None:
            return False
        ref = st.cmd
        for name in _SETTINGS_FIELDS:
            if getattr(cmd, name) is not getattr(ref, name):
                return False
        return not any(getattr(cmd, name).flags.writeable for name in _SETTINGS_ARRAYS)

    @staticmethod
    def _check_finite(cmd: MotionForceCommand) -> None:
        """Re-check finiteness: validation ran at construction, but a frozen command's arrays can
        be made writeable and changed since."""
        arrays = [getattr(cmd, name) for name in _CMD_ARRAYS]
        try:
            flat = np.concatenate([np.ravel(a) for a in arrays]
                                  + [np.asarray(cmd.max_force_axis_speed, float)])
            ok = flat.dtype.kind == "f" and bool(np.isfinite(flat).all())
        except (TypeError, ValueError):
            ok = False
        if ok:
            return
        for name in (*_CMD_ARRAYS, "max_force_axis_speed"):
            try:
                a = np.asarray(getattr(cmd, name), dtype=float)
            except (TypeError, ValueError) as exc:
                raise CommandRejected(f"{name}: not numeric ({getattr(cmd, name)!r})") from exc
            if not np.all(np.isfinite(a)):
                raise CommandRejected(f"{name}: non-finite value in {a.tolist()} (changed after "
                                      "validation)")

    def _check_limits(self, cmd: MotionForceCommand) -> None:
        lim = self.s.limits
        self._check_workspace(cmd)
        if np.any(cmd.stiffness > lim.max_stiffness):
            raise CommandRejected(f"stiffness: {cmd.stiffness.tolist()} above {lim.max_stiffness}")
        if np.any(cmd.max_contact_wrench > lim.max_wrench) or np.any(
                np.abs(cmd.wrench) > lim.max_wrench):
            raise CommandRejected(f"wrench/max_contact_wrench: beyond the robot's {lim.max_wrench}")
        lin, ang = lim.max_speed
        if (_norm(cmd.twist[:3]) > lin or _norm(cmd.twist[3:]) > ang
                or cmd.max_force_axis_speed[0] > lin or cmd.max_force_axis_speed[1] > ang):
            raise CommandRejected(f"twist/max_force_axis_speed: above the robot's {lim.max_speed}")

    def _check_workspace(self, cmd: MotionForceCommand) -> None:
        lim = self.s.limits
        x, y, z = cmd.pose[:3].tolist()
        (x0, y0, z0), (x1, y1, z1) = lim.workspace_min, lim.workspace_max
        if x < x0 or y < y0 or z < z0 or x > x1 or y > y1 or z > z1:
            raise CommandRejected(f"pose: position {cmd.pose[:3].round(4).tolist()} outside the "
                                  f"workspace {lim.workspace_min}..{lim.workspace_max} m")

    def _check_motion(self, cmd: MotionForceCommand) -> None:
        """:meth:`_check_finite` and :meth:`_check_limits` of the motion fields (pose, twist,
        accel) alone, for a command whose settings are installed already. Arrays still
        read-only since their validation are finite; one made writeable is checked again."""
        if cmd.pose.flags.writeable or cmd.twist.flags.writeable or cmd.accel.flags.writeable:
            self._check_finite(cmd)
        self._check_workspace(cmd)
        lin, ang = self.s.limits.max_speed
        tw = cmd.twist
        if _norm(tw[:3]) > lin or _norm(tw[3:]) > ang:
            raise CommandRejected(f"twist/max_force_axis_speed: above the robot's "
                                  f"{self.s.limits.max_speed}")

    def _install(self, cmd: MotionForceCommand, shared: bool = False) -> None:
        """Pack ``cmd`` into P and carry the force loop's state over (``shared``: ``cmd`` has
        the settings of the last full install, :meth:`_shares_settings`, whose packing is
        reused; the arithmetic is the same)."""
        P = np.empty(_P_LEN)
        if shared:
            st = self._settings
            T, S = st.T, st.S
            P[24:] = st.packed
        else:
            RF = quat_to_matrix(cmd.force_frame)
            T = np.zeros((6, 6))
            T[:3, :3] = RF
            T[3:, 3:] = RF
            S = np.array(cmd.force_axes, dtype=float)
            P[24:30] = cmd.stiffness
            P[30:36] = 2.0 * cmd.damping_ratio
            P[36:72] = T.reshape(-1)
            P[72:78] = S
            P[78:84] = cmd.wrench * S
            P[84:90] = cmd.max_contact_wrench
            P[90:96] = cmd.max_contact_wrench * self.s.fault_ratio
            P[96:102] = [cmd.max_force_axis_speed[0]] * 3 + [cmd.max_force_axis_speed[1]] * 3
        pose = cmd.pose  # validated at construction: a (7,) float array
        P[0:3] = pose[:3]
        P[3:12] = quat_to_matrix(pose[3:]).reshape(-1)
        P[12:18] = cmd.twist
        P[18:24] = cmd.accel
        Z = self._Z
        if self.cmd is None:
            # First command: force axes start from the measured wrench.
            Z[6:12] = np.where(S > 0, T.T @ Z[0:6], 0.0)
            Z[12:18] = 0.0
            Z[18:24] = 0.0
        elif shared:
            # The same frame and axes as before: what the branch below computes when no axis is
            # newly force-controlled, with its frame-to-frame map (identity up to rounding) kept.
            if st.rel is None:
                st.rel = T.T @ self._P[36:72].reshape(6, 6)
                st.abs_rel = np.abs(st.rel)
            rel = st.rel
            Z[6:12] = (rel @ (Z[6:12] * S)) * S
            Z[12:18] = (rel @ (Z[12:18] * S)) * S
            Z[18:24] = st.abs_rel @ Z[18:24] > 0.5
        else:
            # The force frame may rotate from one command to the next (the interaction frame is
            # re-estimated at 50 Hz): carry reference and integral over in the new axes; an axis
            # that just became force-controlled starts from the measured wrench.
            S_old = self._P[72:78]
            rel = T.T @ self._P[36:72].reshape(6, 6)  # old force-frame coords -> new
            newly = (S > 0) & (S_old < 0.5)
            Z[6:12] = np.where(newly, T.T @ Z[0:6], (rel @ (Z[6:12] * S_old))) * S
            Z[12:18] = np.where(newly, 0.0, rel @ (Z[12:18] * S_old)) * S
            Z[18:24] = np.where(newly, 0.0, np.abs(rel) @ Z[18:24] > 0.5)
        self._P = P
        self.cmd = cmd
        if not shared:
            self._settings = _InstalledSettings(cmd, P[24:].copy(), T, S)

    def advance_target(self, dt: float) -> None:
        """First-order hold between streamed commands: move the installed pose target along the
        command's own feed-forward twist for ``dt`` seconds (what a motion-force controller does
        with a 50 Hz stream). Everything else of the command is unchanged."""
        P = self._P
        v = P[12:15]
        w = P[15:18]
        if not (v.any() or w.any()):
            return
        P[0:3] += v * dt
        ang = float(np.linalg.norm(w)) * dt
        if ang > 0.0:
            P[3:12] = (rotvec_to_matrix(w * dt) @ P[3:12].reshape(3, 3)).reshape(-1)

    def clear_fault(self) -> None:
        """Leave the fault state; the hold command stays until a new one is set. The bounded
        reference restarts from the measured pose on the next tick; the wrench filter keeps its
        last finite value (or, if no finite reading came yet, is seeded by the next one)."""
        self.fault = None
        self._Z[48] = 0.0
        if not np.all(np.isfinite(self._Z[0:6])):  # cannot happen through compute(); be sure
            self._Z[0:6] = 0.0
            self._Z[49] = 0.0

    def _latch_fault(self, t: float, reason: str, hold_now: bool = True) -> None:
        """Latch a fault and install the soft hold at the measured pose (``hold_now=False``: at the
        next tick with a finite joint state, when there is no measured pose now)."""
        P = self._P
        scale = self.s.fault_stiffness_scale
        K, zeta2, wmax = P[24:30].copy(), P[30:36].copy(), P[84:90].copy()
        if not (np.all(np.isfinite(np.r_[K, zeta2, wmax])) and np.all(K >= 0)
                and np.all(wmax > 0)):
            # The installed command itself is broken (changed after validation): hold with the
            # defaults instead, and say so.
            K, zeta2 = np.array(DEFAULT_STIFFNESS), np.full(6, 1.6)
            wmax = np.array(DEFAULT_MAX_CONTACT_WRENCH)
            reason += "; holding with the default impedance"
        self.fault = FaultInfo(t, reason, tuple(float(x) for x in self._Z[0:6]))
        self._pending_hold = (K * scale, zeta2 / 2.0, wmax)
        if hold_now:
            self._install_pending_hold()

    def _install_pending_hold(self) -> None:
        m = self.model
        K, zeta, wmax = self._pending_hold
        self._install(MotionForceCommand.hold(m.p.copy(), m.R.copy(), stiffness=K,
                                              damping_ratio=zeta, max_contact_wrench=wmax))
        self._pending_hold = None
        self._Z[12:18] = 0.0
        self._Z[48] = 0.0  # the reference restarts from the measured pose

    def _input_fault_reason(self, q: np.ndarray, dq: np.ndarray) -> str:
        """Which input made the compiled law return FAULT_INPUT (for the fault message)."""
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            return f"non-finite joint state (q={np.asarray(q).tolist()}, dq={np.asarray(dq).tolist()})"
        for lo, hi, name in _P_FIELDS:
            if not np.all(np.isfinite(self._P[lo:hi])):
                return f"non-finite value in the installed command's {name}"
        return "non-finite model quantity (pinocchio) at the measured joint state"

    # -- the 1 kHz law -------------------------------------------------------------------------
    def compute(self, t: float, q: np.ndarray, dq: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Joint torques (N*m, 7, clipped to the effort limits) for joint state ``q`` (rad),
        ``dq`` (rad/s) and the F/T ``wrench`` (robot on environment, about the TCP, world axes).
        Without a command it holds the pose of its first tick."""
        m = self.model
        m.update(q, dq)
        if not self._started or self.cmd is None or self._pending_hold is not None:
            # Rare ticks (the first, the first good one after a bad joint state). With a
            # non-finite state nothing is installed: the law refuses that state below.
            if np.all(np.isfinite(q)) and np.all(np.isfinite(dq)):
                if not self._started:
                    if self.s.q_null is None:
                        self._G[42:49] = q
                    self._started = True
                if self.cmd is None:
                    self._install(MotionForceCommand.hold(m.p.copy(), m.R.copy()))
                if self._pending_hold is not None:
                    self._install_pending_hold()
        args = (q, dq, wrench, m.J, m.Minv, m.h, m.p, m.R)
        code = _hybrid_law(*args, self._P, self._G, self._Z, self._tau)
        if code == OK:
            return self._tau.copy()
        if code == FAULT_INPUT:
            reason = self._input_fault_reason(q, dq)
            if reason.startswith("non-finite joint") or reason.startswith("non-finite model"):
                # No model at this state: gravity and Coriolis of the last good tick; the hold is
                # installed at the next finite state.
                if self.fault is None:
                    self._latch_fault(t, reason, hold_now=False)
                return np.clip(self._Z[50:57], -m.tau_max, m.tau_max)
            self._latch_fault(t, reason)  # the hold replaces the broken command
            code = _hybrid_law(*args, self._P, self._G, self._Z, self._tau)
        if code == FAULT_SENSOR and self.fault is None:
            self._latch_fault(t, "non-finite F/T reading")
            code = _hybrid_law(*args, self._P, self._G, self._Z, self._tau)
        if code == FAULT_WRENCH and self.fault is None:
            self._latch_fault(t, "contact wrench beyond fault_ratio * max_contact_wrench")
            code = _hybrid_law(*args, self._P, self._G, self._Z, self._tau)
        if code == FAULT_WRENCH:
            # Already faulted and still pushed beyond the threshold: keep yielding (hold law).
            self._P[90:96] = np.finfo(float).max  # finite: the law refuses a non-finite command
            code = _hybrid_law(*args, self._P, self._G, self._Z, self._tau)
        if code == FAULT_NONFINITE:
            if self.fault is None:
                self._latch_fault(t, "non-finite torque")
            self._tau[:] = np.clip(m.h, -m.tau_max, m.tau_max)  # finite: the law checked h
        return self._tau.copy()
