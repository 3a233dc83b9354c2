"""PRIVILEGED scripted stand-in for a global policy: fast, for tests and quick demos.

It is *not* a vision policy: it reads the task's object poses straight from the simulator
(``PolicyContext.privileged_at``), as a perception system would deliver them, with Gaussian noise
(``noise_mm`` per position axis, ``noise_deg`` on the yaw; drawn once per inference) and
``perception_latency_s`` of delay, and plans position-only action chunks the way a visuomotor
policy would: ``horizon`` waypoints ``action_dt`` s apart (1 s), absolute TCP poses, no force
commands. Results of ``fp-adapter wrap`` mark it ``"privileged": true``.

Plans (lengths in m, world frame):

* **push-and-flip**: above the box's back face, down to 12 mm, push the box along its axis until
  its front face meets the heavy object (target ``press_mm`` past the flush position: the
  Cartesian impedance turns that into the pushing force), back off 2 cm and rise to 60 % of the
  box height, then press the back face along an arc about the box's front-bottom edge (the pivot),
  ``press_mm`` inside the face, turning ``flip_deg_s`` ahead of the perceived tilt; retreat once
  the box stands. Position control only: the push succeeds; the flip often does not (the paper's
  point about vision-only policies at contact).
* **plug**: 3 cm in front of the socket lined up with it, then along the insertion axis at
  1 cm/s to full depth. The perception noise (3 mm) exceeds the hole's clearance (0.4-0.8 mm), so
  the rigid, position-controlled plug lands on the rim: ``contact`` succeeds, ``match`` only
  when the noise is kind, and ``plug_in`` cannot (beyond the jamming, position control with the
  default impedance cannot build the latch's 65-80 N: the motion wrench is capped at the 50 N
  max contact wrench).
* **scrape-easy**, **scrape-hard**: the face from the surface's perceived pose, the sticker's start
  edge and scraping direction ``s`` from the sticker's perceived pose (put on that face). Approach
  at 12 cm/s to 5 cm above the face, 1.5 cm before the start edge, the blade held as the demos
  hold it (edge first, tilted 20 deg toward ``s``, its width across ``s``); within 1.5 cm the
  plan commits to that inference's estimate and follows it open loop: down at 6 cm/s to 6 mm
  above the face, touch down at 1 cm/s to ``press_mm`` below the perceived face (the blade's
  lowest edge; the Cartesian impedance turns it into ~5 N/mm of normal force), 0.5 s on the spot,
  the stroke along ``s`` at 2 cm/s to 1.25 cm past the end edge, lift 4 cm along the normal at
  8 cm/s, retreat to 10 cm. No retry stroke. What matters is the perceived face height (3 mm of
  noise against a 3 mm press): scrape-easy (2-3 N releases a cell) succeeds unless the face is
  perceived ~2.5 mm or more too high (then the blade never touches): 16 of 20 seeds with
  ``--latency 0.1``, at peak normal forces of 5-39 N (the demos keep 9-14 N); scrape-hard (glue
  lets go at 33-37 N, held) fails with no cell off unless the face is perceived ~4 mm or more
  too low (0 of 10 seeds with ``--latency 0.1``): position control cannot hold a force.

Options (``fp-adapter wrap plugins/scripted_global.py --option key=value``): ``noise_mm``,
``noise_deg``, ``perception_latency_s``, ``press_mm``, ``flip_deg_s``.
"""

from __future__ import annotations

import math

import numpy as np

from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat, pose7_from, quat_to_matrix

__version__ = "0.1.0"

DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down, tool x along world x
PUSHER_HALF_THICKNESS = 0.006  # m, the pusher blade in front of the TCP along tool x
SCRAPER_HALF_THICKNESS = 0.004  # m, the scraper blade about the TCP along tool x


def _float(options, key: str, default: float) -> float:
    raw = options.get(key, default)
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise ValueError(f"--option {key}={raw!r} is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"--option {key}={raw!r} must be finite and >= 0")
    return value


def _along(p0: np.ndarray, targets: list[tuple[np.ndarray, float]], times: np.ndarray) -> np.ndarray:
    """Positions at ``times`` (s from now) moving from ``p0`` through the ``(target, speed m/s)``
    segments in turn, holding the last target."""
    out = np.empty((times.shape[0], 3))
    seg_t, seg_p = [0.0], [np.asarray(p0, float)]
    for target, speed in targets:
        d = float(np.linalg.norm(target - seg_p[-1]))
        seg_t.append(seg_t[-1] + d / max(speed, 1e-6))
        seg_p.append(np.asarray(target, float))
    seg_t = np.array(seg_t)
    for k, tk in enumerate(times):
        i = int(np.searchsorted(seg_t, tk, side="right")) - 1
        if i >= len(seg_p) - 1:
            out[k] = seg_p[-1]
            continue
        s = (tk - seg_t[i]) / max(seg_t[i + 1] - seg_t[i], 1e-9)
        out[k] = seg_p[i] + s * (seg_p[i + 1] - seg_p[i])
    return out


class _Perception:
    """Noisy, delayed object poses: ``pose(priv, name)`` -> position (m) and yaw-perturbed
    rotation of a 7-vector pose in ``priv``."""

    def __init__(self, rng: np.random.Generator, noise_m: float, noise_rad: float) -> None:
        self.rng = rng
        self.noise_m = noise_m
        self.noise_rad = noise_rad

    def pose(self, pose7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(pose7[:3], float) + self.rng.normal(0.0, self.noise_m, 3)
        R = quat_to_matrix(np.asarray(pose7[3:], float))
        return p, axis_angle_to_matrix([0, 0, 1], self.rng.normal(0.0, self.noise_rad)) @ R


class _FlipPlan:
    """Position-only push and flip (module docstring)."""

    def __init__(self, params: dict, press_m: float, flip_rad_s: float) -> None:
        self.L, self.W, self.H = params["box_size"]
        self.press = press_m
        self.flip_rate = flip_rad_s
        self.phase = "above"
        self.R_tool = None
        self.anchor = None

    def __call__(self, tcp: np.ndarray, priv: dict, per: _Perception,
                 times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, Rb = per.pose(priv["box"])
        wall_face = float(priv["wall"][0] - 0.03) + per.rng.normal(0.0, per.noise_m)
        ax = Rb[:, 0] / np.linalg.norm(Rb[:, 0])
        if self.R_tool is None:
            yaw = math.atan2(ax[1], ax[0])
            self.R_tool = axis_angle_to_matrix([0, 0, 1], yaw) @ DOWN
        tilt = math.asin(min(1.0, abs(float(Rb[2, 0]))))
        back = c - 0.5 * self.L * ax
        blade = PUSHER_HALF_THICKNESS
        if self.phase in ("above", "descend", "push"):
            hor = np.array([ax[0], ax[1], 0.0]) / math.hypot(ax[0], ax[1])
            above = back - 0.05 * hor
            above[2] = 0.10
            low = above.copy()
            low[2] = 0.012
            front_gap = (wall_face - float(c[0])) / max(hor[0], 1e-3) - 0.5 * self.L
            flush = back + (front_gap + self.press - blade) * hor
            flush[2] = 0.012
            if self.phase == "above" and (np.linalg.norm(tcp - above) < 0.01 or (
                    tcp[2] < 0.095 and np.linalg.norm((tcp - above)[:2]) < 0.01)):
                self.phase = "descend"
            if self.phase == "descend" and tcp[2] < 0.016:
                self.phase = "push"
            if self.phase == "push" and front_gap < 0.004 and np.linalg.norm(tcp - flush) < 0.008:
                self.phase = "back_off"
                self.anchor = tcp - 0.02 * hor
                self.anchor[2] = 0.6 * self.H
            else:
                route = {"above": [(above, 0.15), (low, 0.08), (flush, 0.04)],
                         "descend": [(low, 0.08), (flush, 0.04)],
                         "push": [(flush, 0.04)]}[self.phase]
                return _along(tcp, route, times), self.R_tool
        if self.phase == "back_off":
            if np.linalg.norm(tcp - self.anchor) < 0.004:
                self.phase = "flip"
            else:
                return _along(tcp, [(self.anchor, 0.08)], times), self.R_tool
        if self.phase == "flip":
            if tilt > math.radians(75.0):
                self.phase = "retreat"
                self.anchor = tcp + np.array([-0.04, 0.0, 0.08])
            else:
                return self._arc(c, Rb, tilt, times), self.R_tool
        return _along(tcp, [(self.anchor, 0.1)], times), self.R_tool

    def _arc(self, c: np.ndarray, Rb: np.ndarray, tilt: float, times: np.ndarray) -> np.ndarray:
        """Points ``press`` inside the back face at 60 % of its height, turning about the pivot
        edge from the perceived tilt onwards. With ``a0`` the box axis at rest (horizontal, toward
        the wall), the box turned by ``th`` has ``a = cos(th) a0 - sin(th) z`` and
        ``u = cos(th) z + sin(th) a0``; the pivot is its front-bottom edge."""
        a = Rb[:, 0] / np.linalg.norm(Rb[:, 0])
        a0 = np.array([a[0], a[1], 0.0]) / math.hypot(a[0], a[1])
        z = np.array([0.0, 0.0, 1.0])
        a_now = math.cos(tilt) * a0 - math.sin(tilt) * z
        u_now = math.cos(tilt) * z + math.sin(tilt) * a0
        pivot = c + 0.5 * self.L * a_now - 0.5 * self.H * u_now
        out = np.empty((times.shape[0], 3))
        for k, tk in enumerate(times):
            th = min(tilt + self.flip_rate * tk, math.radians(85.0))
            ak = math.cos(th) * a0 - math.sin(th) * z
            uk = math.cos(th) * z + math.sin(th) * a0
            contact = pivot - self.L * ak + 0.6 * self.H * uk
            out[k] = contact - (PUSHER_HALF_THICKNESS - self.press) * ak
        return out


class _PlugPlan:
    """Line up in front of the socket, then advance along the insertion axis (position only).

    The phase follows from where the tip is (perceived): within 1 cm of the axis and less than
    4 cm in front of the entrance it inserts, otherwise it lines up 3 cm in front."""

    def __init__(self, params: dict, press_m: float, flip_rad_s: float) -> None:
        self.phase = "approach"

    def __call__(self, tcp: np.ndarray, priv: dict, per: _Perception,
                 times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o, R = per.pose(np.concatenate([priv["socket_origin"], matrix_to_quat(priv["socket_R"])]))
        a = -R[:, 2]
        R_plug = np.column_stack([R[:, 0], np.cross(a, R[:, 0]), a])
        s = float((tcp - o) @ a)  # m along the insertion axis, < 0 in front of the entrance
        lateral = float(np.linalg.norm((tcp - o) - s * a))
        if s > -0.04 and lateral < 0.01:
            self.phase = "insert"
        elif self.phase == "insert" and (s < -0.05 or lateral > 0.015):
            self.phase = "approach"
        if self.phase == "approach":
            route = [(o - 0.03 * a, 0.12)]
        else:
            route = [(o + max(s, -0.03) * a, 0.03), (o + 0.03 * a, 0.01)]
        return _along(tcp, route, times), R_plug


class _ScrapePlan:
    """Position-only scraping stroke (module docstring).

    While approaching it re-perceives the face and the sticker at every inference; once the TCP is
    within 1.5 cm of the point above the stroke's start it commits to that inference's estimate and
    follows a timed trajectory (knots ``self.knots``: times in s from the commit, positions):
    descend, touch down, dwell, stroke, lift, retreat. Faces: ``n`` outward normal, ``s`` scraping
    direction in the face, ``start`` the sticker's start edge on the face (all perceived)."""

    TILT = math.radians(20.0)  # blade tilt toward s (the demos: 15-28 deg), handle trailing
    PRE, POST = 0.015, 0.0125  # m, stroke from before the start edge to past the end edge
    ABOVE = 0.05  # m, along n above the touch-down point
    COMMIT = 0.015  # m from the point above: commit to the estimate (> the re-perception jitter)
    SLOW_FROM = 0.006  # m, along n above the face: from here on the touch-down speed
    SPEEDS = {"approach": 0.12, "descend": 0.06, "touch": 0.01, "stroke": 0.02, "lift": 0.08,
              "retreat": 0.1}  # m/s, the demos' (the stroke: their mean, min-jerk peak 2.2-3.5)
    DWELL_S = 0.5  # s, on the surface before the stroke (the demos' force ramp and pause)
    LIFT, RETREAT = 0.04, 0.10  # m along n above the face

    def __init__(self, params: dict, press_m: float, flip_rad_s: float) -> None:
        self.press = press_m
        self.half_thickness = float(params["surface_half"][2])  # the fixture's known slab
        self.phase = "approach"
        self.now = 0.0  # s, episode time of the current inference (set by the policy)
        self.t0 = None
        self.knots = None
        self.phases = None
        self.R_blade = None

    def perceive(self, priv: dict, per: _Perception) -> tuple[np.ndarray, ...]:
        """Perceived ``(start, s, n, L)``: the face from the surface body's pose, the sticker (its
        centre, its axis as the frame's x) from its pose, both noisy, the sticker put on the face."""
        p_surf, R_surf = per.pose(priv["surface"])
        n = R_surf[:, 2]
        top = p_surf + self.half_thickness * n
        L = float(priv["sticker_length"])
        s_true = np.asarray(priv["scrape_dir"], float)
        c_true = np.asarray(priv["start_edge"], float) + 0.5 * L * s_true
        R_st = np.column_stack([s_true, priv["across"], priv["normal"]])
        c, R_c = per.pose(pose7_from(c_true, R_st))
        s = R_c[:, 0] - float(R_c[:, 0] @ n) * n
        s /= np.linalg.norm(s)
        start = c - 0.5 * L * s
        start = start - float((start - top) @ n) * n
        return start, s, n, L

    def blade(self, s: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Tool z into the face tilted ``TILT`` toward ``s``, tool y (the blade's width) across."""
        z = -math.cos(self.TILT) * n + math.sin(self.TILT) * s
        x = math.cos(self.TILT) * s + math.sin(self.TILT) * n
        return np.column_stack([x, np.cross(z, x), z])

    def press_height(self) -> float:
        """TCP height (m, along n) that puts the blade's lowest edge ``press`` below the face: the
        tilted blade's trailing edge lies ``SCRAPER_HALF_THICKNESS sin(TILT)`` below the TCP."""
        return SCRAPER_HALF_THICKNESS * math.sin(self.TILT) - self.press

    def _commit(self, tcp: np.ndarray, start: np.ndarray, s: np.ndarray, n: np.ndarray,
                L: float) -> None:
        """The timed trajectory from ``tcp`` (knots at the speeds of ``SPEEDS``)."""
        def at(u: float, h: float) -> np.ndarray:  # u along s from the start edge, h along n
            return start + u * s + h * n

        h_p = self.press_height()
        end = L + self.POST
        route = [("descend", at(-self.PRE, self.SLOW_FROM)), ("touch", at(-self.PRE, h_p)),
                 ("press", at(-self.PRE, h_p)), ("stroke", at(end, h_p)),
                 ("lift", at(end, self.LIFT)), ("retreat", at(end, self.RETREAT))]
        ts, ps = [0.0], [np.asarray(tcp, float)]
        for name, p in route:
            ts.append(ts[-1] + (self.DWELL_S if name == "press"
                                else float(np.linalg.norm(p - ps[-1])) / self.SPEEDS[name]))
            ps.append(p)
        self.phases = [name for name, _ in route]
        self.knots = (np.array(ts), np.array(ps))
        self.t0 = self.now

    def __call__(self, tcp: np.ndarray, priv: dict, per: _Perception,
                 times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.t0 is None:
            start, s, n, L = self.perceive(priv, per)
            self.R_blade = self.blade(s, n)
            above = start - self.PRE * s + self.ABOVE * n
            if np.linalg.norm(tcp - above) >= self.COMMIT:
                return _along(tcp, [(above, self.SPEEDS["approach"])], times), self.R_blade
            self._commit(tcp, start, s, n, L)
        kt, kp = self.knots
        tau = self.now - self.t0
        i = int(np.searchsorted(kt, tau, side="right")) - 1
        self.phase = self.phases[i] if i < len(self.phases) else "done"
        tk = tau + times
        pos = np.column_stack([np.interp(tk, kt, kp[:, j]) for j in range(3)])
        return pos, self.R_blade


PLANS = {"push-and-flip": _FlipPlan, "plug": _PlugPlan, "scrape-easy": _ScrapePlan,
         "scrape-hard": _ScrapePlan}


class ScriptedGlobalPolicy:
    """The privileged stand-in (module docstring); ``__call__(obs)`` returns
    ``{"t": absolute times (s), "poses": (N, 7)}``."""

    privileged = True
    cameras = ("global",)
    image_size = 64

    def __init__(self, task: str, privileged_at, seed: int = 0, noise_mm: float = 3.0,
                 noise_deg: float = 1.0, perception_latency_s: float = 0.1,
                 press_mm: float = 3.0, flip_deg_s: float = 20.0, horizon: int = 10,
                 action_dt: float = 0.1) -> None:
        if task not in PLANS:
            raise ValueError(f"the scripted stand-in has no plan for task {task!r}; it has "
                             f"{', '.join(sorted(PLANS))}")
        if privileged_at is None:
            raise ValueError("the scripted stand-in needs the simulator's privileged state "
                             "(PolicyContext.privileged_at); it cannot run on a real robot")
        self.task = task
        self.privileged_at = privileged_at
        self.seed = int(seed)
        self.noise_m = noise_mm * 1e-3
        self.noise_rad = math.radians(noise_deg)
        self.latency = perception_latency_s
        self.press = press_mm * 1e-3
        self.flip_rate = math.radians(flip_deg_s)
        self.horizon = int(horizon)
        self.action_dt = float(action_dt)
        self.episodes = 0
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed + 7919 * self.episodes)
        self.episodes += 1
        self.perception = _Perception(self.rng, self.noise_m, self.noise_rad)
        self.plan = None

    def __call__(self, obs: dict) -> dict:
        t = float(obs["t"])
        priv = self.privileged_at(t - self.latency)
        if self.plan is None:
            self.plan = PLANS[self.task](priv["params"], self.press, self.flip_rate)
        self.plan.now = t  # the plans that follow a timed trajectory read the clock
        tcp = np.asarray(obs["tcp_pose"][:3], float)
        times = self.action_dt * np.arange(1, self.horizon + 1)
        pos, R = self.plan(tcp, priv, self.perception, times)
        q = matrix_to_quat(R)
        poses = np.hstack([pos, np.repeat(q[None], pos.shape[0], axis=0)])
        return {"t": t + times, "poses": poses}


@hookimpl
def fp_register_global_policies(register) -> None:
    def factory(ctx):
        o = ctx.options
        return ScriptedGlobalPolicy(
            ctx.task, ctx.privileged_at, seed=ctx.seed, noise_mm=_float(o, "noise_mm", 3.0),
            noise_deg=_float(o, "noise_deg", 1.0),
            perception_latency_s=_float(o, "perception_latency_s", 0.1),
            press_mm=_float(o, "press_mm", 3.0), flip_deg_s=_float(o, "flip_deg_s", 20.0))

    register("scripted-privileged", factory, privileged=True,
             description="PRIVILEGED stand-in: object poses from the simulator (noisy, delayed), "
                         "position-only chunks")
