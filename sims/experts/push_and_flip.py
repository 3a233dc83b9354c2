"""Scripted expert for push-and-flip (see ``fp_adapter_sims.tasks.push_and_flip`` for the mechanics)."""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import axis_angle_to_matrix, pose7_split
from fp_adapter_sims.experts.base import Expert, force_z, frame_z, motion

__all__ = ["PushAndFlipExpert"]


class PushAndFlipExpert(Expert):
    """Push the box to the wall in force mode (velocity-capped), then flip it: press its back face
    (force along the face normal, in a frame that follows the face) while sliding up the face."""

    def reset(self, env, rng) -> None:
        super().reset(env, rng)
        p = env.params
        self.L, self.W, self.H = p["box_size"]
        self.f_push = float(rng.uniform(6.0, 9.0))
        self.f_flip = float(rng.uniform(13.0, 18.0))
        self.h_frac = float(rng.uniform(0.5, 0.65))
        self.slide_speed = float(rng.uniform(0.015, 0.025))
        self.y_off = float(rng.uniform(-0.004, 0.004))
        self.push_speed = float(rng.uniform(0.035, 0.055))
        self.tries = 0

    def act(self, obs: dict, info: dict) -> MotionForceCommand:
        t = obs["t"]
        self.tcp = pose7_split(obs["tcp_pose"])[0]
        self.c, self.Rb = pose7_split(info["privileged"]["box"])
        if self.state in ("start", "above", "descend", "push", "realign"):  # frozen in the flip
            self.yaw = math.atan2(self.Rb[1, 0], self.Rb[0, 0])
        yaw = self.yaw
        self.R_tool = axis_angle_to_matrix([0, 0, 1], yaw) @ np.diag([1.0, -1.0, -1.0])
        self.ax = self.Rb[:, 0]  # box long axis, toward the wall
        self.back = self.c - (self.L / 2) * self.ax + self.y_off * self.Rb[:, 1]
        for _ in range(4):  # a handler returns None when it changed state: run the new one
            cmd = getattr(self, f"_{self.state}")(t, obs, info)
            if cmd is not None:
                return cmd
        raise AssertionError(f"expert state machine did not settle (state {self.state})")

    def _start(self, t, obs, info):
        self.p_from = self.tcp.copy()
        self.goto("above", t)

    def _above(self, t, obs, info):
        target = self.back - 0.05 * self.ax
        target[2] = 0.10
        p, v, done = self.move(t, self.p_from, target)
        if done:
            self.p_from = p
            self.goto("descend", t)
        return motion(p, self.R_tool, v)

    def _descend(self, t, obs, info):
        target = self.back - 0.05 * self.ax
        target[2] = 0.012
        p, v, done = self.move(t, self.p_from, target, 0.1)
        if done:
            self.p_hold = p
            self.goto("push", t)
        return motion(p, self.R_tool, v)

    def _push(self, t, obs, info):
        if info["stages"]["push"] >= 1.0 and t - self.t_state > (1.0 if self.tries else 0.3):
            self.p_from = self.tcp.copy()
            self.goto("back_off", t)
            return None
        return force_z(self.p_hold, self.R_tool, frame_z(self.ax), self.f_push,
                       speed=self.push_speed)

    def _back_off(self, t, obs, info):
        target = self.p_from - 0.02 * self.ax
        target[2] = self.h_frac * self.H
        p, v, done = self.move(t, self.p_from, target, 0.08)
        if done:
            self.goto("flip", t)
            self.p_hold = None
            self.lifted = False
            self.lateral = None
            self.p_local = None
            self.tries += 1
        return motion(p, self.R_tool, v)

    def _flip(self, t, obs, info):
        # Break the box free of the wall: press the back face and slide up it; the friction lifts
        # the back about the front-bottom edge (a push along the face normal alone is balanced by
        # the wall's reaction while the front face still touches it). Once the box has tilted,
        # the wall touches only that edge and pressing the face at a fixed height gives the
        # lifting moment F h.
        tilt = info["privileged"]["tilt_deg"]
        if self.lateral is None:
            self.lateral = self.tcp.copy()
            self.side0 = self.Rb[:, 1] - self.Rb[2, 1] * np.array([0.0, 0.0, 1.0])
            self.side0 /= np.linalg.norm(self.side0)
        # The flip turns the box about its (horizontal) lateral axis at the start of the flip:
        # face normal and slide direction live in the plane normal to it, so a roll of the box
        # cannot feed back into the finger's motion.
        n_in = _in_plane(self.Rb[:, 0], self.side0)
        up = _in_plane(self.Rb[:, 2], self.side0)
        frame = frame_z(n_in, up)
        face0 = self.c - (self.L / 2) * n_in - (self.H / 2) * up + self.y_off * self.Rb[:, 1]
        height = float((self.tcp - face0) @ up) / self.H  # contact height on the face, 0..1
        # Slide targets start from the TCP; hold the finger where the flip started across the
        # face (following the box sideways would feed back into a sideways push).
        recentre = float((self.lateral - self.tcp) @ self.side0) * self.side0
        if tilt > 80.0 or info["stages"]["flip"] >= 1.0:
            self.p_from = self.tcp.copy()
            self.goto("retreat", t)
            return None
        if (self.lifted and tilt < 0.5) or (not self.lifted and height > 0.9):
            # Fell back against the wall, or slid to the top without breaking free: again.
            self.p_from = self.tcp.copy()
            self.goto("back_off", t)
            return None
        yaw = math.atan2(self.Rb[1, 0], self.Rb[0, 0])
        roll = math.degrees(math.asin(min(1.0, abs(float(self.Rb[:, 1] @ _in_plane(
            np.array([0.0, 0.0, 1.0]), self.side0))))))
        if roll > 8.0 or (tilt < 10.0 and abs(math.remainder(yaw - self.yaw, math.tau))
                          > math.radians(6.0)):
            # The box turns about the vertical (pushed off-centre against the wall's friction):
            # push it flush against the wall again, then restart the flip.
            self.p_from = self.tcp.copy()
            self.goto("realign", t)
            return None
        if tilt > 1.5 or self.lifted:
            # Broken free: keep pressing and sliding up the face, so friction keeps helping the
            # lift (a finger held still rubs against the rising face and stops the flip), but not
            # over the top edge, which drops the box.
            self.lifted = True
            if height < 0.88 and self.p_local is None:
                v = self.slide_speed * up
                return force_z(self.tcp + 0.1 * v + recentre, self.R_tool, frame, self.f_flip,
                               v=v, speed=0.05)
            # Near the top edge: ride the face's material point under the finger, a step ahead
            # of the box's motion (sliding on would drop off the edge; standing still would rub
            # against the rising face and stop the flip). The normal force alone now lifts:
            # F h with h ~ H beats m g L / 2.
            if self.p_local is None:
                self.p_local = self.Rb.T @ (self.tcp - self.c)
                self.p_prev = None
            p_mat = self.c + self.Rb @ self.p_local
            v = np.zeros(3) if self.p_prev is None else (p_mat - self.p_prev) * self.env.control_hz
            self.p_prev = p_mat
            return force_z(p_mat + 0.04 * v, self.R_tool, frame, self.f_flip, v=v, speed=0.05)
        if float(obs["wrench"][:3] @ n_in) > 0.7 * self.f_flip:  # slide only while pressing
            v = self.slide_speed * up
            self.p_hold = self.tcp + 0.1 * v + recentre
            return force_z(self.p_hold, self.R_tool, frame, self.f_flip, v=v, speed=0.05)
        if self.p_hold is None:
            self.p_hold = self.tcp.copy()
        return force_z(self.p_hold, self.R_tool, frame, self.f_flip, speed=0.025)  # touch-down

    def _realign(self, t, obs, info):
        target = self.back - 0.03 * self.ax
        target[2] = 0.012
        p, v, done = self.move(t, self.p_from, target, 0.06)
        if done:
            self.p_hold = p
            self.goto("push", t)
        return motion(p, self.R_tool, v)

    def _retreat(self, t, obs, info):
        target = self.p_from + np.array([-0.04, 0.0, 0.08])
        p, v, _ = self.move(t, self.p_from, target, 0.1)
        return motion(p, self.R_tool, v)


def _in_plane(v: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Unit vector of ``v`` projected onto the plane normal to the unit vector ``normal``."""
    w = v - float(v @ normal) * normal
    return w / np.linalg.norm(w)
