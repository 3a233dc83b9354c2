"""Scrape off sticker (easy and hard): a scraper held by the gripper removes a sticker from a surface.

The paper's self-designed polishing task (supplementary "Task Design"): in the easy version the
robot scrapes the side without glue, so contact is enough; in the hard version it scrapes the side
with glue and needs about 35 N of normal force; the operators kept 35-50 N while scraping.

Scene (all lengths in metres, world frame, z up, table top at z = 0)
--------------------------------------------------------------------
* ``surface``: a static box whose top face is the scraped surface, compliant contact
  (``contact_stiffness`` 2e4-4e4 N/m, near-critical damping for ~5 kg of arm; on SAPIEN a
  spring-mounted body along the face normal, see ``fp_adapter_sims.sapien_backend``) and Coulomb
  friction 0.25-0.45 against the steel blade. Its top-face centre is at x 0.50-0.60, y -0.05..0.05,
  z 0.07-0.10; the face is tilted 0-15 deg about a random horizontal axis, so the interaction frame
  differs in every episode. The box is 8 cm thick and its lower part sinks into the table (static
  objects do not collide with each other on either engine), so it reads as a wedge-shaped fixture.
* ``sticker_<i>``: the sticker, ``n_cells`` (8-10) strips across the scraping direction, visual-only
  decals (``collide=False``, 0.6 mm thick) lying on the face; 6-9 cm long, 3-4.5 cm wide (the blade
  is 6 cm wide: one pass covers it), random colour; ``sticker_shape`` ``"rect"`` (equal strips) or
  ``"oval"`` (each strip as wide as the ellipse's chord at its centre, at least 35 % of the width).
* Scraping direction ``s`` (unit, in the face): the sticker's long axis from its *start edge* to its
  *end edge*. Its horizontal yaw is 90 +- 35 deg or -90 +- 35 deg (sideways in front of the robot).
  Why sideways: with the blade tilted edge-first, scraping away from the base (+x) drives
  ``panda_joint6`` to its 3.75 rad limit, and scraping toward the base needs the wrist to turn by
  pi (``panda_joint7`` is limited to +-2.9 rad); sideways both stay well inside their ranges.

Force feasibility (the Panda's wrist joints have 12 N*m). A static check over this workspace with
``tau = g(q) + J^T [50 n_in + 25 s; 0]`` (50 N normal plus friction mu = 0.5; pinocchio, the same
URDF, blade tilts 15 and 28 deg) puts the worst joint, ``panda_joint6``, at 24-58 % of its limit
(3-7 N*m): the normal force is close to vertical and the TCP close to the wrist axes. In the expert's
hard episodes (PyBullet, 10 seeds) the largest ``|tau| / tau_max`` is <= 0.43 (``panda_joint2``,
mostly the arm's own weight) and <= 0.34 on the wrist joints (<= 4.1 N*m); nothing saturates. So
the paper's 35-50 N band is used unscaled.

Glue model (privileged task logic, :meth:`Scrape.on_tick` at 1 kHz; :class:`GlueModel`)
----------------------------------------------------------------------------------------
Coordinates of the TCP (the centre of the blade's edge, ``fp_adapter_sims.robot.SCRAPER``) relative to
the sticker's start edge: ``u`` along ``s``, ``e`` across it. The blade covers ``e +- h`` with ``h`` the
projection of its 3 cm half-width on the across axis; ``coverage`` = covered fraction of the
width of the cell under the edge. The normal force ``f_n`` is the contact force the tool applies,
projected on the inward normal (:meth:`Backend.contact_wrench`: exact on PyBullet; on SAPIEN that
reading is normal-only, which is exactly the component needed). The scraping speed is
``v_s = v_tcp . s``. While the edge is over cell ``i`` (``i = floor(u / cell_length)``), each tick with
``f_n >= glue_threshold_n``, ``v_s >= V_MIN`` (5 mm/s: scraping forward, edge first, the way the
blade is held) and ``coverage >= COVERAGE_MIN`` (0.9) adds ``v_s dt`` to the cell's swept length;
the cell releases once that reaches ``SWEEP_FRACTION`` (0.5) of its length, so the force must be
*held* over the cell, not spiked. A released cell is teleported below the table, so cameras see the
progress. ``glue_threshold_n``: hard 33-37 N; easy 2-3 N ("contact is enough").
The contact line is the blade's lower edge, <= 4 mm behind the TCP along ``s`` for tilts of the
blade up to 30 deg; the model uses the TCP, as an operator judges "the edge is over the sticker".

Stages (accumulated, :class:`~fp_adapter_sims.tasks.base.StageTracker`)
-------------------------------------------------------------
* ``contact``: ``f_n >= CONTACT_FORCE_N`` (1 N) with the TCP over the sticker's footprint grown by
  ``CONTACT_MARGIN`` (5 mm) and the blade overlapping the sticker's width.
* ``one_side``: every cell of one half of the sticker released: the first ``ceil(n/2)`` cells or the
  last ``ceil(n/2)`` cells along ``s``.
* ``full_off``: all cells released.

Phases and the power-source prior (paper, section III-B): ``free`` (no contact; structural, the
prior is irrelevant there); ``press`` (in contact, tangential speed < 5 mm/s, the touch-down and
force ramp before scraping): **structural**, the power is the pushing wrench along the compliant
deflection of surface and scraper; ``scrape`` (in contact and moving along the face):
**dissipative**, friction along the motion dominates the power, so the wrench is orthogonalised
against the twist. ``force_band_n``: hard (35, 50), easy (5, 20): the normal force while scraping.

Ground-truth interaction frame: origin at the TCP, ``z`` = inward face normal (the pushing
direction), ``x`` = ``s`` (the motion intent, already in the face), ``y = z x x``; kind
``"surface_normal"`` while ``f_n >= 0.5`` N, ``"none"`` (identity) otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat
from fp_adapter_sims.base import Backend, ObjectSpec
from fp_adapter_sims.robot import SCRAPER
from fp_adapter_sims.tasks.base import ContactLimits, GTFrame, Task, table_spec

__all__ = ["Scrape", "ScrapeEasy", "ScrapeHard", "GlueModel", "SurfaceFrame", "surface_frame",
           "blade_coverage", "cell_widths", "BLADE_HALF_WIDTH"]

#: Half-width of the scraper blade along tool y (m), from the tool's geometry.
BLADE_HALF_WIDTH = float(SCRAPER.shapes[-1].size[1])
V_MIN = 0.005  # m/s, the least forward scraping speed that shears glue
COVERAGE_MIN = 0.9  # fraction of the sticker width the blade must cover
SWEEP_FRACTION = 0.5  # fraction of a cell's length to sweep under glue-breaking conditions
CONTACT_FORCE_N = 1.0  # N, the "contact" stage threshold
CONTACT_MARGIN = 0.005  # m, around the sticker footprint for the "contact" stage
GT_CONTACT_N = 0.5  # N, in contact for the GT frame and the phase
NEAR_M = 0.01  # m, TCP height above the face below which the contact is queried
DECAL_HALF = 0.0003  # m, half thickness of a sticker cell
HIDDEN_Z = -0.5  # m, where released cells go (under the table)
SURFACE_HALF_THICKNESS = 0.04  # m
OVAL_MIN = 0.35  # narrowest strip of an oval sticker, fraction of its width


@dataclass(frozen=True)
class SurfaceFrame:
    """The scraped face in the world: ``R`` columns ``(s, lat, n_out)`` (scraping direction, across
    the sticker, outward normal), ``top_center`` (m, centre of the top face) and ``start_edge``
    (m, centre of the sticker's start edge, on the face)."""

    R: np.ndarray
    top_center: np.ndarray
    start_edge: np.ndarray

    @property
    def s(self) -> np.ndarray:
        return self.R[:, 0]

    @property
    def lat(self) -> np.ndarray:
        return self.R[:, 1]

    @property
    def n_out(self) -> np.ndarray:
        return self.R[:, 2]

    def local(self, p: np.ndarray) -> np.ndarray:
        """``(u, e, h)`` of world point ``p`` (m): along ``s`` and across from the start edge, and
        height above the face."""
        return self.R.T @ (np.asarray(p, dtype=float) - self.start_edge)

    def gt_rotation(self) -> np.ndarray:
        """Interaction-frame rotation: x = s, z = inward normal, y = z x x (= -lat)."""
        return np.column_stack([self.s, -self.lat, -self.n_out])


def surface_frame(params: dict) -> SurfaceFrame:
    """The face's frame for the layout ``params`` (see :meth:`Scrape.sample`)."""
    az = math.radians(params["tilt_azimuth_deg"])
    R_tilt = axis_angle_to_matrix([math.cos(az), math.sin(az), 0.0],
                                  math.radians(params["tilt_deg"]))
    R = R_tilt @ axis_angle_to_matrix([0.0, 0.0, 1.0], math.radians(params["scrape_yaw_deg"]))
    top = np.asarray(params["surface_center"], dtype=float)
    ds, dl = params["sticker_offset"]
    start = top + R @ np.array([ds - 0.5 * params["sticker_length"], dl, 0.0])
    return SurfaceFrame(R, top, start)


def blade_coverage(e: float, half_span: float, width: float) -> float:
    """Fraction of a sticker of ``width`` (m, centred at e = 0) under a blade centred at ``e``
    (m) spanning ``e +- half_span``."""
    overlap = min(e + half_span, 0.5 * width) - max(e - half_span, -0.5 * width)
    return max(0.0, overlap) / width


def cell_widths(length: float, width: float, n_cells: int, shape: str) -> np.ndarray:
    """Width (m) of each strip of a sticker of ``length`` x ``width`` (m): ``"rect"`` all
    ``width``; ``"oval"`` the ellipse's chord at the strip's centre, at least ``OVAL_MIN`` x width."""
    if shape == "rect":
        return np.full(n_cells, float(width))
    if shape == "oval":
        x = (np.arange(n_cells) + 0.5) / n_cells * 2.0 - 1.0
        return width * np.maximum(np.sqrt(1.0 - x**2), OVAL_MIN)
    raise ValueError(f"sticker shape {shape!r} is not 'rect' or 'oval'")


@dataclass
class GlueModel:
    """Which sticker cells have let go. Cells are strips of ``length / len(widths)`` along ``s``
    (cell 0 at the start edge), centred on the sticker's axis, ``widths`` (m) across it. See the
    module docstring for the law."""

    length: float
    widths: np.ndarray
    threshold_n: float
    released: np.ndarray = field(init=False)
    swept: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.widths = np.asarray(self.widths, dtype=float)
        if (self.widths.ndim != 1 or len(self.widths) < 2 or self.length <= 0
                or np.any(self.widths <= 0) or self.threshold_n <= 0):
            raise ValueError("GlueModel: need >= 2 cells and positive length, widths, threshold")
        self.released = np.zeros(self.n_cells, dtype=bool)
        self.swept = np.zeros(self.n_cells)

    @property
    def n_cells(self) -> int:
        return len(self.widths)

    @property
    def width(self) -> float:
        """The sticker's largest width (m)."""
        return float(self.widths.max())

    @property
    def cell_length(self) -> float:
        return self.length / self.n_cells

    def cell_at(self, u: float) -> int | None:
        """Index of the cell under ``u`` (m along ``s`` from the start edge), or None."""
        if not 0.0 <= u < self.length:
            return None
        return min(int(u / self.cell_length), self.n_cells - 1)

    def coverage(self, u: float, e: float, half_span: float) -> float:
        """Covered fraction of the width of the cell under ``u`` (of the widest cell outside the
        sticker) for a blade at ``e`` (m across) spanning ``+- half_span`` (m)."""
        i = self.cell_at(u)
        return blade_coverage(e, half_span, self.width if i is None else float(self.widths[i]))

    def update(self, u: float, coverage: float, f_n: float, v_s: float, dt: float) -> int | None:
        """One tick: edge at ``u`` (m), blade ``coverage`` (0..1) of that cell, normal force
        ``f_n`` (N), speed along ``s`` ``v_s`` (m/s), tick ``dt`` (s). Returns the index of a cell
        released now."""
        i = self.cell_at(u)
        if i is None or self.released[i]:
            return None
        if f_n < self.threshold_n or v_s < V_MIN or coverage < COVERAGE_MIN:
            return None
        self.swept[i] += v_s * dt
        if self.swept[i] >= SWEEP_FRACTION * self.cell_length:
            self.released[i] = True
            return i
        return None

    def half_done(self) -> bool:
        """All cells of one half (the first or the last ``ceil(n/2)``) released."""
        k = (self.n_cells + 1) // 2
        return bool(self.released[:k].all() or self.released[-k:].all())

    def all_done(self) -> bool:
        return bool(self.released.all())


@dataclass
class _ForceStats:
    """Normal-force statistics over the scraping ticks (N)."""

    n: int = 0
    total: float = 0.0
    lo: float = math.inf
    hi: float = 0.0
    in_band: int = 0

    def add(self, f: float, band: tuple[float, float]) -> None:
        self.n += 1
        self.total += f
        self.lo = min(self.lo, f)
        self.hi = max(self.hi, f)
        self.in_band += band[0] <= f <= band[1]

    def summary(self) -> dict:
        if self.n == 0:
            return {"scrape_ticks": 0}
        return {"scrape_ticks": self.n, "scrape_force_mean_n": round(self.total / self.n, 3),
                "scrape_force_min_n": round(self.lo, 3), "scrape_force_max_n": round(self.hi, 3),
                "scrape_in_band_fraction": round(self.in_band / self.n, 4)}


class Scrape(Task):
    """Scrape off sticker; :class:`ScrapeEasy` and :class:`ScrapeHard` fix the variant."""

    name = "scrape"
    tool = SCRAPER
    stages = ("contact", "one_side", "full_off")
    duration_s = 30.0
    power_source_prior = {"free": "structural", "press": "structural", "scrape": "dissipative"}
    hard: bool = False
    force_band_n = (5.0, 20.0)
    #: Glue threshold range, N.
    threshold_range: tuple[float, float] = (2.0, 3.0)

    # -- layout ------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator) -> dict:
        u = rng.uniform
        side = 1.0 if rng.random() < 0.5 else -1.0
        k = float(u(2e4, 4e4))
        return {
            "hard": self.hard,
            "sticker_shape": "oval" if rng.random() < 0.5 else "rect",
            "surface_center": [float(u(0.50, 0.60)), float(u(-0.05, 0.05)), float(u(0.07, 0.10))],
            "surface_half": [float(u(0.13, 0.15)), float(u(0.10, 0.12)), SURFACE_HALF_THICKNESS],
            "tilt_deg": float(u(0.0, 15.0)),
            "tilt_azimuth_deg": float(u(0.0, 360.0)),
            "scrape_yaw_deg": float(side * 90.0 + u(-35.0, 35.0)),
            "sticker_length": float(u(0.06, 0.09)),
            "sticker_width": float(u(0.03, 0.045)),
            "n_cells": int(rng.integers(8, 11)),
            "sticker_offset": [float(u(-0.015, 0.015)), float(u(-0.015, 0.015))],
            "glue_threshold_n": float(u(*self.threshold_range)),
            "friction": float(u(0.25, 0.45)),
            "contact_stiffness": k,
            "contact_damping": float(2.0 * 0.7 * math.sqrt(k * 5.0)),
            "surface_rgba": [float(u(0.5, 0.8)), float(u(0.55, 0.8)), float(u(0.6, 0.85)), 1.0],
            "sticker_rgba": [float(u(0.8, 1.0)), float(u(0.1, 0.6)), float(u(0.0, 0.3)), 1.0],
        }

    def build(self, backend: Backend, params: dict) -> None:
        self.params = p = params
        self.frame = surface_frame(p)
        backend.add_object(table_spec())
        backend.add_object(self._surface_spec(p))
        widths = cell_widths(p["sticker_length"], p["sticker_width"], int(p["n_cells"]),
                             p["sticker_shape"])
        self.glue = GlueModel(p["sticker_length"], widths, p["glue_threshold_n"])
        self.cell_names = [f"sticker_{i}" for i in range(self.glue.n_cells)]
        for spec in self._sticker_specs(p["sticker_rgba"]):
            backend.add_object(spec)
        self.stats = _ForceStats()
        self.f_n = 0.0
        self.v_t = np.zeros(3)
        self.max_f_n = 0.0
        self.over_band_s = 0.0
        self._contact_t: float | None = None

    def _surface_spec(self, p: dict) -> ObjectSpec:
        """The static, compliant slab whose top face is the scraped face."""
        fr = self.frame
        half = tuple(p["surface_half"])
        center = fr.top_center - half[2] * fr.n_out
        return ObjectSpec("surface", "box", half, pose=(*center, *matrix_to_quat(fr.R)),
                          rgba=tuple(p["surface_rgba"]), friction=p["friction"],
                          contact_stiffness=p["contact_stiffness"],
                          contact_damping=p["contact_damping"], compliance_axis=tuple(fr.n_out))

    def _sticker_specs(self, rgba) -> list[ObjectSpec]:
        """One visual-only decal per cell, lying on the face."""
        fr, glue = self.frame, self.glue
        q = tuple(matrix_to_quat(fr.R))
        cl = glue.cell_length
        specs = []
        for i, name in enumerate(self.cell_names):
            c = fr.start_edge + fr.R @ np.array([(i + 0.5) * cl, 0.0, DECAL_HALF])
            half = (0.5 * cl, 0.5 * float(glue.widths[i]), DECAL_HALF)
            specs.append(ObjectSpec(name, "box", half, pose=(*c, *q), rgba=tuple(rgba),
                                    collide=False))
        return specs

    def start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """10 cm above the sticker's start edge, blade pointing straight down, tool x along the
        horizontal scraping direction (the expert tilts the blade on its way down)."""
        fr = self.frame
        s_h = fr.s - fr.s[2] * np.array([0.0, 0.0, 1.0])
        s_h /= np.linalg.norm(s_h)
        R = np.column_stack([s_h, np.cross([0.0, 0.0, -1.0], s_h), [0.0, 0.0, -1.0]])
        return fr.start_edge + np.array([0.0, 0.0, 0.10]), R

    # -- privileged state ----------------------------------------------------------------------------
    def normal_force(self, backend: Backend) -> float:
        """Contact force the tool applies along the inward face normal (N, privileged)."""
        return float(backend.contact_wrench()[:3] @ -self.frame.n_out)

    def on_tick(self, backend: Backend, t: float) -> None:
        fr, glue = self.frame, self.glue
        tcp, R = backend.tcp_pose()
        u, e, h = fr.local(tcp)
        if h > NEAR_M:
            self.f_n = 0.0
            return
        f_n = self.normal_force(backend)
        v = backend.tcp_twist()[:3]
        self.f_n = f_n
        self.v_t = v - (v @ fr.n_out) * fr.n_out
        v_s = float(v @ fr.s)
        cov = glue.coverage(u, e, BLADE_HALF_WIDTH * abs(float(R[:, 1] @ fr.lat)))
        self._record(f_n, u, cov, v_s, t, backend.dt)
        i = glue.update(u, cov, f_n, v_s, backend.dt)
        if i is not None:
            pose = backend.object_pose(self.cell_names[i])
            pose[2] = HIDDEN_Z
            backend.set_object_pose(self.cell_names[i], pose)

    def _record(self, f_n: float, u: float, cov: float, v_s: float, t: float, dt: float) -> None:
        """Stage-contact time and the force figures of the scraping ticks: in contact, the edge over
        the sticker's footprint, moving forward at >= ``V_MIN``, some of the sticker still on."""
        self.max_f_n = max(self.max_f_n, f_n)
        if f_n > self.force_band_n[1]:
            self.over_band_s += dt
        L = self.glue.length
        if (self._contact_t is None and f_n >= CONTACT_FORCE_N and cov > 0.0
                and -CONTACT_MARGIN <= u <= L + CONTACT_MARGIN):
            self._contact_t = t
        scraping = f_n >= CONTACT_FORCE_N and 0.0 <= u < L and cov > 0.0 and v_s >= V_MIN
        if scraping and not self.glue.all_done():
            self.stats.add(f_n, self.force_band_n)

    def update_stages(self, backend: Backend, t: float) -> None:
        tr = self.tracker
        if self._contact_t is not None:
            tr.mark("contact", self._contact_t)
        if self.glue.half_done():
            tr.mark("one_side", t)
        if self.glue.all_done():
            tr.mark("full_off", t)

    def phase(self, backend: Backend) -> str:
        if self.f_n < GT_CONTACT_N:
            return "free"
        return "scrape" if float(np.linalg.norm(self.v_t)) >= V_MIN else "press"

    def gt_frame(self, backend: Backend) -> GTFrame:
        """z: inward face normal, x: scraping direction; "none" out of contact."""
        tcp, _ = backend.tcp_pose()
        if self.normal_force(backend) < GT_CONTACT_N:
            return GTFrame(tcp, np.eye(3), "none")
        return GTFrame(tcp, self.frame.gt_rotation(), "surface_normal")

    def privileged(self, backend: Backend) -> dict:
        fr, glue = self.frame, self.glue
        return {"surface": backend.object_pose("surface"), "normal": fr.n_out.copy(),
                "scrape_dir": fr.s.copy(), "across": fr.lat.copy(),
                "start_edge": fr.start_edge.copy(),
                "end_edge": fr.start_edge + glue.length * fr.s,
                "sticker_length": glue.length, "sticker_width": glue.width,
                "released": glue.released.copy(), "normal_force": self.f_n,
                "glue_threshold_n": glue.threshold_n}

    def metrics(self, backend: Backend) -> dict:
        return {"cells_released": int(self.glue.released.sum()), "n_cells": self.glue.n_cells,
                "max_normal_force_n": round(self.max_f_n, 3),
                "over_band_s": round(self.over_band_s, 3), **self.stats.summary()}


class ScrapeEasy(Scrape):
    """Scrape the side without glue: contact is enough (glue threshold 2-3 N)."""

    name = "scrape-easy"
    hard = False
    force_band_n = (5.0, 20.0)
    threshold_range = (2.0, 3.0)
    #: The controller's defaults, as the expert commands them: 9-16 N of normal force against a
    #: 50 N max contact wrench (fault at 75 N), 5 cm/s cap on the force axes.
    contact_limits = ContactLimits()


class ScrapeHard(Scrape):
    """Scrape the side with glue: the glue lets go at 33-37 N of normal force (paper: ~35 N)."""

    name = "scrape-hard"
    hard = True
    force_band_n = (35.0, 50.0)
    threshold_range = (33.0, 37.0)
    #: The glue needs 33-37 N held, the band is 35-50 N: with the default 50 N the fault
    #: threshold (75 N) sits one wobble above the band, so the translational axes allow 80 N
    #: (fault at 120 N), as the expert commands (it reads these limits); default impedance and
    #: speed cap.
    contact_limits = ContactLimits(max_contact_wrench=(80.0, 80.0, 80.0, 30.0, 30.0, 30.0))
