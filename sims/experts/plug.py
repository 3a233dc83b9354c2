"""Scripted expert for the charger plug (see ``fp_adapter_sims.tasks.plug``).

Free motion brings the plug in front of the hole, lined up with it; from just before contact it
switches to the paper's insertion structure (Table I): in a frame whose x is the insertion axis,
position control along x and about x, zero force on y and z and zero torque about them, so the plug
complies into the hole; the position target then advances along the axis, and the Cartesian
impedance turns the growing lag into the sustained axial push that beats the latch.
"""

from __future__ import annotations

import numpy as np

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, pose7_split
from fp_adapter_sims.experts.base import Expert, force_z, frame_z, motion

__all__ = ["PlugExpert"]

INSERTION_AXES = (False, True, True, False, True, True)


class PlugExpert(Expert):
    """Line up, touch, comply and push through the latch.

    Option ``recovery_fraction`` (0-1, default 0): the share of episodes whose first touch lands
    1-8 mm beside the hole (the errors of the learned vision-only approach), pushed on at 8-15 N
    until it is felt; the expert then lifts off onto the hole's axis and inserts as usual.
    Demonstrations of a recovery that the aligned expert never shows; the episode is an imitation
    target from the lift-off on (``imitation_from_s``), not the touch beside the hole.

    Option ``aim_error_mm`` (0-4.5, default 0): the operator aims the plug up to this far (mm,
    uniform over the disc) beside the hole's axis instead of within the clearance, as a person
    does who relies on the socket's lead-in chamfer: the plug touches the chamfer and the
    insertion structure (zero force across the axis) slides it in. Demonstrations of that slide."""

    OPTIONS = {"recovery_fraction": float, "aim_error_mm": float}

    def __init__(self, recovery_fraction: float = 0.0, aim_error_mm: float = 0.0) -> None:
        if not 0.0 <= recovery_fraction <= 1.0:
            raise ValueError(f"plug expert: recovery_fraction must be in [0, 1], got "
                             f"{recovery_fraction}")
        if not 0.0 <= aim_error_mm <= 4.5:
            raise ValueError(f"plug expert: aim_error_mm must be in [0, 4.5] (the chamfer's "
                             f"reach), got {aim_error_mm}")
        self.recovery_fraction = float(recovery_fraction)
        self.aim_error = float(aim_error_mm) * 1e-3

    def reset(self, env, rng) -> None:
        super().reset(env, rng)
        task = env.task
        self.o, self.R = task.o, task.R
        self.a = -self.R[:, 2]  # insertion direction
        self.R_plug = task.plug_rotation()
        hw = task.privileged(env.be)["hole_half_width"] - 0.012
        # Operator's residual misalignment: within the clearance, and a fraction of a degree.
        self.offset = rng.uniform(-0.6, 0.6, 2) * hw
        tilt_axis = rng.normal(size=3)
        tilt_axis -= (tilt_axis @ self.a) * self.a
        self.R_noisy = axis_angle_to_matrix(tilt_axis, np.radians(rng.uniform(0.0, 0.4))) \
            @ self.R_plug
        self.v_insert = float(rng.uniform(0.008, 0.014))  # m/s of the advancing target
        self.stiffness = float(rng.uniform(5000.0, 7000.0))  # N/m along the axis
        # The recovery's draws come last and only when enabled, so that recovery_fraction = 0
        # keeps every other draw (and the demonstrations) of the expert without the option.
        self.miss = np.zeros(2)
        self.f_touch = 0.0
        if self.recovery_fraction > 0.0 and rng.uniform() < self.recovery_fraction:
            ang = rng.uniform(0.0, 2.0 * np.pi)
            self.miss = rng.uniform(0.001, 0.008) * np.array([np.cos(ang), np.sin(ang)])
            self.f_touch = float(rng.uniform(8.0, 15.0))  # N along the axis at the touch
        if self.aim_error > 0.0:  # after the recovery's draws, for the same reason
            ang, r = rng.uniform(0.0, 2.0 * np.pi), self.aim_error * np.sqrt(rng.uniform())
            self.offset = r * np.array([np.cos(ang), np.sin(ang)])

    def _entrance(self, standoff: float, miss: np.ndarray | None = None) -> np.ndarray:
        """World point (m) ``standoff`` m in front of the hole's entrance along its axis, at the
        operator's residual offset plus ``miss`` (m, socket x and y) beside it."""
        off = self.offset if miss is None else self.offset + miss
        lateral = self.R[:, 0] * off[0] + self.R[:, 1] * off[1]
        return self.o + lateral - standoff * self.a

    def act(self, obs: dict, info: dict) -> MotionForceCommand:
        t = obs["t"]
        tcp = pose7_split(obs["tcp_pose"])[0]
        if self.state == "start":
            self.p_from = tcp.copy()
            self.goto("above", t)
        if self.state == "above":
            p, v, done = self.move(t, self.p_from, self._entrance(0.03, self.miss), 0.12)
            if done:
                self.p_from = p
                self.goto("near", t)
            return motion(p, self.R_noisy, v)
        if self.state == "near":
            p, v, done = self.move(t, self.p_from, self._entrance(0.002, self.miss), 0.03)
            if done:
                self.s_target = -0.002  # target depth along the axis, m
                self.goto("touch" if self.miss.any() else "insert", t)
            return motion(p, self.R_noisy, v)
        depth = info["privileged"]["depth"]
        if self.state == "touch":  # push onto the face beside the hole until it is felt
            f = float(np.linalg.norm(obs["wrench"][:3]))
            if f > 0.6 * self.f_touch or t - self.t_state > 1.5:
                self.imitation_from_s = t  # the touch beside the hole was the error
                self.p_from = tcp.copy()
                self.goto("reaim", t)
            else:
                return force_z(self._entrance(0.0, self.miss), self.R_noisy,
                               frame_z(self.a, self.R[:, 0]), self.f_touch, speed=0.02,
                               stiffness=self._stiff(),
                               max_contact_wrench=[110.0, 110.0, 110.0, 10.0, 10.0, 10.0])
        if self.state == "reaim":  # off the face and onto the hole's axis, then in as usual
            p, v, done = self.move(t, self.p_from, self._entrance(0.002), 0.03)
            if done:
                self.goto("insert", t)
            return motion(p, self.R_noisy, v)
        if self.state == "insert":
            if depth >= 0.0285 or info["stages"]["plug_in"] >= 1.0:
                self.s_hold = depth
                self.goto("seated", t)
            else:
                # Advance the target, but never more than 25 mm ahead of the tip.
                self.s_target = min(self.s_target + self.v_insert / self.env.control_hz,
                                    depth + 0.025)
                return self._insertion(self._entrance(-self.s_target), self.v_insert)
        return self._insertion(self._entrance(-self.s_hold), 0.0)  # seated: stop pushing

    def _stiff(self) -> np.ndarray:
        """Cartesian stiffness in TCP axes (N/m, N*m/rad); the insertion axis is the tool's z."""
        return np.array([3000.0, 3000.0, self.stiffness, 200.0, 200.0, 200.0])

    def _insertion(self, p: np.ndarray, v: float) -> MotionForceCommand:
        frame = np.column_stack([self.a, np.cross(self.R[:, 0], self.a), self.R[:, 0]])
        return MotionForceCommand(
            pose=np.concatenate([p, matrix_to_quat(self.R_noisy)]),
            twist=np.concatenate([v * self.a, np.zeros(3)]),
            wrench=np.zeros(6), force_frame=matrix_to_quat(frame), force_axes=INSERTION_AXES,
            stiffness=self._stiff(), max_contact_wrench=[110.0, 40.0, 40.0, 10.0, 10.0, 10.0],
            max_force_axis_speed=(0.02, 0.3))
