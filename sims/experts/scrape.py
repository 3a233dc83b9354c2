"""Scripted expert for scrape-easy / scrape-hard (see ``fp_adapter_sims.tasks.scrape`` for the
mechanics).

The operator holds the scraper edge-first, tilted ``alpha`` (15-28 deg) about the blade's width
axis so the handle trails, and works in the face's frame (``n``: outward normal, ``s``: scraping
direction): a motion-only approach above the sticker's start edge while the blade tilts into its
working angle, a guarded touch-down in force mode (a small force, velocity-capped on the normal),
a ramp to the scraping force, then the stroke along ``s`` with force control on the normal and
motion on the tangent plane, an easing-off of the force while the stroke coasts to a stop, and a
lift along ``n``. Once the last cell is off the operator eases off at once. If part of the sticker
is still on after the stroke (the operator sees it), a second stroke starts just before the first
remaining cell with a little more force (at most two retries). The force-control frame is the
interaction frame of the task's ground truth: z into the face, x along ``s``.

Operator variability from the episode generator: tempo (``Expert.speed``), touch-down force
(4-7 N) and speed cap (0.7-1.3 cm/s), ramp time (0.4-0.9 s), pause before the stroke, scraping
force (hard 40-45.5 N, easy 9-14 N) with a slow wobble (0.3-1.5 N, period 1.5-3 s), scraping speed
(peak 2.2-3.5 cm/s times the tempo), blade tilt, a yaw error of the blade (+-3 deg about ``n``),
a lateral offset (+-3 mm) and where the stroke starts and ends (1.2-2 cm before the start edge,
1-1.5 cm past the end edge), easing-off time (0.2-0.35 s) and the force added for a retry
(2-3.5 N). The hard variant's commanded force stays within 38.5-47.5 N, inside the paper's 35-50 N
band.

Option ``recovery_fraction`` (0-1, default 0): the share of episodes whose first stroke goes wrong
the way the learned vision-only approach's strokes do (measured on validation seeds, see
docs/evaluation.md): half of them touch down past the start edge (15-40% of the sticker's length
in, so the first cells stay on), half stop the stroke short (at 55-85% of the length). The
operator then does what a person does on seeing cells still on: the usual retry, lift, move back
to before the first cell still on, touch down and stroke to past the end edge (one retry more
than the plain expert allows). Demonstrations of the second stroke that the plain expert rarely
needs. The episode is an imitation target from the wrong stroke's touch-down (late touch-down) or
its end (short stroke) on (``imitation_from_s``): the policies learn the recovery, not the error.
"""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.spatial import (
    axis_angle_to_matrix,
    pose7_split,
    rotation_slerp,
)
from fp_adapter_sims.experts.base import Expert, force_z, frame_z, motion

__all__ = ["ScrapeExpert", "blade_rotation"]

MAX_RETRIES = 2


def blade_rotation(n_out: np.ndarray, s: np.ndarray, alpha: float, yaw: float = 0.0) -> np.ndarray:
    """Tool rotation for scraping along ``s`` on a face of outward normal ``n_out`` (unit, world):
    tool z into the face tilted by ``alpha`` (rad) toward ``s`` (edge first, handle trailing),
    tool y (the blade's width) across ``s``; ``yaw`` (rad) turns the blade about the normal."""
    n_in = -np.asarray(n_out, dtype=float)
    s = axis_angle_to_matrix(n_out, yaw) @ np.asarray(s, dtype=float)
    s = s - (s @ n_in) * n_in
    s /= np.linalg.norm(s)
    z = math.cos(alpha) * n_in + math.sin(alpha) * s
    x = math.cos(alpha) * s - math.sin(alpha) * n_in
    return np.column_stack([x, np.cross(z, x), z])


class ScrapeExpert(Expert):
    """One class for both variants: the force level follows ``env.params["hard"]``."""

    OPTIONS = {"recovery_fraction": float}

    def __init__(self, recovery_fraction: float = 0.0) -> None:
        if not 0.0 <= recovery_fraction <= 1.0:
            raise ValueError(f"scrape expert: recovery_fraction must be in [0, 1], got "
                             f"{recovery_fraction}")
        self.recovery_fraction = float(recovery_fraction)

    def reset(self, env, rng) -> None:
        super().reset(env, rng)
        u = rng.uniform
        self.hard = bool(env.params["hard"])
        self.f_target = float(u(40.0, 45.5) if self.hard else u(9.0, 14.0))
        self.f_cap = 46.0 if self.hard else 14.5  # with the wobble: <= 47.5 / 16 N
        self.f_touch = float(u(4.0, 7.0))
        self.touch_speed = float(u(0.007, 0.013))
        self.ramp_s = float(u(0.4, 0.9))
        self.pause_s = float(u(0.1, 0.4))
        self.wobble = (float(u(0.3, 1.5)), float(u(1.5, 3.0)), float(u(0.0, 2 * math.pi)))
        self.scrape_speed = float(u(0.022, 0.035))
        self.alpha = math.radians(u(15.0, 28.0))
        self.yaw_err = math.radians(u(-3.0, 3.0))
        self.lat_off = float(u(-0.003, 0.003))
        self.pre = float(u(0.012, 0.02))
        self.post = float(u(0.01, 0.015))
        self.mcw = env.task.contact_limits.max_contact_wrench  # the task's (hard: 80 N)
        self.retry_step = float(u(2.0, 3.5))
        self.ease_s = float(u(0.2, 0.35))
        self.retries = 0
        self.retry = False
        self.f_cmd = 0.0
        # The first stroke's start and end, as fractions of the sticker's length (None: the plain
        # expert's, before the start edge and past the end edge). The recovery's draws come last
        # and only when enabled, so that recovery_fraction = 0 keeps every other draw.
        self.first_from: float | None = None
        self.first_to: float | None = None
        if self.recovery_fraction > 0.0 and rng.uniform() < self.recovery_fraction:
            if rng.uniform() < 0.5:
                self.first_from = float(u(0.15, 0.4))
            else:
                self.first_to = float(u(0.55, 0.85))

    @property
    def recovering(self) -> bool:
        """Whether this episode's first stroke is the deliberately wrong one."""
        return self.first_from is not None or self.first_to is not None

    @property
    def max_retries(self) -> int:
        """Strokes after the first: one more when the first was the deliberately wrong one."""
        return MAX_RETRIES + int(self.recovering)

    # -- per step -----------------------------------------------------------------------------------
    def act(self, obs: dict, info: dict) -> MotionForceCommand:
        t = obs["t"]
        self.tcp, self.R_tcp = pose7_split(obs["tcp_pose"])
        pv = info["privileged"]
        self.n, self.s, self.lat = pv["normal"], pv["scrape_dir"], pv["across"]
        self.start_edge, self.released = pv["start_edge"], pv["released"]
        self.f_meas = float(obs["wrench"][:3] @ -self.n)
        for _ in range(4):  # a handler returns None when it changed state: run the new one
            cmd = getattr(self, f"_{self.state}")(t, pv)
            if cmd is not None:
                return cmd
        raise AssertionError(f"expert state machine did not settle (state {self.state})")

    def _plane(self, p: np.ndarray) -> np.ndarray:
        """``p`` projected onto the face plane (m, world)."""
        return p - float((p - self.start_edge) @ self.n) * self.n

    def _on_face(self, u: float) -> np.ndarray:
        """The point ``u`` m along the stroke line (through the start edge, offset across)."""
        return self.start_edge + u * self.s + self.lat_off * self.lat

    def _frac(self, t: float) -> float:
        """Minimum-jerk progress (0..1) of the current segment."""
        seg = self.segment
        x = min(max((t - seg.t0) / seg.T, 0.0), 1.0)
        return 10 * x**3 - 15 * x**4 + 6 * x**5

    def _press(self, p: np.ndarray, f: float, v: np.ndarray | None = None,
               speed: float = 0.05) -> MotionForceCommand:
        self.f_cmd = f
        return force_z(p, self.R_blade, frame_z(-self.n, self.s), f, v=v, speed=speed,
                       max_contact_wrench=self.mcw)

    def _scrape_force(self, t: float) -> float:
        a, period, phi = self.wobble
        return self.f_target + a * math.sin(2 * math.pi * t / period + phi)

    # -- states ---------------------------------------------------------------------------------------
    def _start(self, t, pv):
        self.R_blade = blade_rotation(self.n, self.s, self.alpha, self.yaw_err)
        self.R_from = self.R_tcp.copy()
        self.p_from = self.tcp.copy()
        length = pv["sticker_length"]
        start = -self.pre if self.first_from is None else self.first_from * length
        self.p_touch = self._on_face(start)
        self.goto("above", t)

    def _above(self, t, pv):
        p, v, done = self.move(t, self.p_from, self.p_touch + 0.05 * self.n, 0.12)
        R = rotation_slerp(self.R_from, self.R_blade, self._frac(t))
        if done:
            self.p_from = p
            self.goto("descend", t)
        return motion(p, R, v)

    def _descend(self, t, pv):
        p, v, done = self.move(t, self.p_from, self.p_touch + 0.006 * self.n, 0.06)
        if done:
            if self.retries == 0 and self.first_from is not None:
                self.imitation_from_s = t  # the late approach was the error; the rest is not
            self.p_hold = self._plane(self.p_touch)
            self.n_touch = 0
            self.goto("touch", t)
        return motion(p, self.R_blade, v)

    def _touch(self, t, pv):
        self.n_touch = self.n_touch + 1 if self.f_meas > 0.6 * self.f_touch else 0
        if self.n_touch >= 5:
            self.f_from = self.f_cmd
            self.goto("ramp", t)
            return None
        return self._press(self.p_hold, self.f_touch, speed=self.touch_speed)

    def _ramp(self, t, pv):
        dt = t - self.t_state
        f0 = self._scrape_force(t)
        f = self.f_from + (f0 - self.f_from) * min(1.0, dt / self.ramp_s)
        settled = dt > self.ramp_s + self.pause_s and abs(self.f_meas - f0) < 3.0
        if settled or dt > self.ramp_s + self.pause_s + 1.5:
            self.p_from = self.p_cmd = self.p_hold
            self.v_cmd = np.zeros(3)
            self.goto("scrape", t)
            return None
        return self._press(self.p_hold, f, speed=0.05)

    def _scrape(self, t, pv):
        length = pv["sticker_length"]
        to = length + self.post
        if self.retries == 0 and self.first_to is not None:
            to = self.first_to * length
        end = self._plane(self._on_face(to))
        p, v, done = self.move(t, self.p_from, end, self.scrape_speed)
        if done or self.released.all():
            if self.retries == 0 and self.first_to is not None:
                self.imitation_from_s = t  # the short stroke was the error; its end is not
            self.retry = not self.released.all() and self.retries < self.max_retries
            self.f_from = self.f_cmd
            self.goto("ease", t)
            return None
        self.p_cmd, self.v_cmd = p, v
        return self._press(p, self._scrape_force(t), v=v)

    def _ease(self, t, pv):
        """Ease the force off while the stroke coasts to a stop (velocity ramped to zero over
        ``ease_s``): stopping the target dead makes the blade stick and the force jump."""
        x = (t - self.t_state) / self.ease_s
        if x >= 1.0:
            self.p_from = self.tcp.copy()
            self.goto("lift", t)
            return None
        p = self.p_cmd + self.v_cmd * self.ease_s * (x - 0.5 * x * x)
        return self._press(p, self.f_from + (2.0 - self.f_from) * x, v=self.v_cmd * (1.0 - x))

    def _lift(self, t, pv):
        p, v, done = self.move(t, self.p_from, self.p_from + 0.04 * self.n, 0.08)
        if done:
            self.p_from = p
            if self.retry:
                self._plan_retry(pv)
                self.goto("reposition", t)
            else:
                self.goto("hold", t)
        return motion(p, self.R_blade, v)

    def _plan_retry(self, pv) -> None:
        """Next stroke: from just before the first cell still on, a little harder."""
        self.retries += 1
        cl = pv["sticker_length"] / len(self.released)
        first = int(np.argmin(self.released))  # first False
        self.p_touch = self._on_face(first * cl - self.pre)
        self.f_target = min(self.f_target + self.retry_step, self.f_cap)

    def _reposition(self, t, pv):
        p, v, done = self.move(t, self.p_from, self.p_touch + 0.03 * self.n, 0.1)
        if done:
            self.p_from = p
            self.goto("descend", t)
        return motion(p, self.R_blade, v)

    def _hold(self, t, pv):
        return motion(self.p_from, self.R_blade)
