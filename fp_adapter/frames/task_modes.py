"""Task modes of contact-rich patches and their hybrid control structure (paper IV-A, Table I).

Classification from the **IF-aligned** signals of a patch: the force ``f`` (N, robot on
environment) and the angular velocity ``w`` (rad/s) of the TCP, both expressed in the axes of the
patch's interaction frame (x: motion intent, z: wrench intent). The paper's four rules, with
"approximately zero" and "much greater than" made explicit by :class:`ModeThresholds`, are
applied in this order (the first that holds wins):

* **free**: no sustained contact, ``|f| < free_force_n``. (The moment is not tested: in every
  contact of these tasks a force accompanies it, and a moment about the TCP without any force is
  a tool-inertia artefact.)
* **rotation**: rotation-dominated with an axial push, ``|w_z| >= rotation_speed_rad_s`` and
  ``|w_z| >= rotation_ratio * |w_xy|`` and ``f_z >= free_force_n``.
* **insertion**: strong force anisotropy along the motion axis, ``|f_x| >= insertion_ratio *
  |f_yz|``.
* **surface**: every other contact: the single dominant normal constraint on z that the frame
  construction produces whenever the wrench intent is non-negligible (``|f_z| >> |f_xy|``).

Each mode maps to Table I: the selection mask ``S`` (1 = force control, IF axes ``[x, y, z, rx,
ry, rz]``) and the reference wrench (NaN = "-", not force-controlled; ``f_z`` = the patch's
measured force along the IF z axis, N):

=========  ====================  ============================
mode       S                     reference wrench
=========  ====================  ============================
free       [0, 0, 0, 0, 0, 0]    [-, -, -, -, -, -]
surface    [0, 0, 1, 0, 0, 0]    [-, -, f_z, -, -, -]
insertion  [0, 1, 1, 0, 1, 1]    [-, 0, 0, -, 0, 0]
rotation   [0, 0, 1, 0, 0, 0]    [-, -, f_z, -, -, -]
=========  ====================  ============================

:data:`PHASE_MODES` maps the scripted task phases of the simulated experts to the mode they
demonstrate, the reference of the mode-agreement figure (defined here, in one place).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ModeThresholds",
    "FREE",
    "SURFACE",
    "INSERTION",
    "ROTATION",
    "MODES",
    "TABLE_I",
    "PHASE_MODES",
    "classify_modes",
    "control_structure",
    "expected_mode",
]

FREE, SURFACE, INSERTION, ROTATION = "free", "surface", "insertion", "rotation"
MODES = (FREE, SURFACE, INSERTION, ROTATION)  # == fp_adapter.data.schema.TASK_MODES

_NAN = float("nan")
_FZ = "f_z"
#: Table I: mode -> (selection mask, reference wrench template; NaN = "-", "f_z" = measured).
TABLE_I: dict[str, tuple[tuple[int, ...], tuple[float | str, ...]]] = {
    FREE: ((0, 0, 0, 0, 0, 0), (_NAN, _NAN, _NAN, _NAN, _NAN, _NAN)),
    SURFACE: ((0, 0, 1, 0, 0, 0), (_NAN, _NAN, _FZ, _NAN, _NAN, _NAN)),
    INSERTION: ((0, 1, 1, 0, 1, 1), (_NAN, 0.0, 0.0, _NAN, 0.0, 0.0)),
    ROTATION: ((0, 0, 1, 0, 0, 0), (_NAN, _NAN, _FZ, _NAN, _NAN, _NAN)),
}

#: Scripted phase of the simulated experts -> the task mode it demonstrates. Keys are phase
#: names (``"phase:<name>"`` events); ``"<task>/<phase>"`` keys override for one task.
PHASE_MODES: dict[str, str] = {
    "free": FREE,
    "push": SURFACE,  # push-and-flip: push the box along the table, force along the push
    "flip": SURFACE,  # push-and-flip: press the back face while the box tips over
    "insertion": INSERTION,  # plug: along the socket axis
    "press": SURFACE,  # scrape: touch-down and force ramp on the face
    "scrape": SURFACE,  # scrape: stroke along the face under a normal force
    "screw": ROTATION,
}


@dataclass(frozen=True)
class ModeThresholds:
    """Thresholds of :func:`classify_modes`.

    ``free_force_n`` (N): below it a patch is free (as ``FrameThresholds.eps_force_n``);
    ``insertion_ratio`` (-): ``|f_x|`` at least this many times ``|f_yz|`` is insertion ("much
    greater" read as 2x); ``rotation_speed_rad_s`` (rad/s) and ``rotation_ratio`` (-): the least
    axial angular speed, and its least ratio to the off-axis one, of a rotation patch.
    """

    free_force_n: float = 1.0
    insertion_ratio: float = 2.0
    rotation_speed_rad_s: float = 0.3
    rotation_ratio: float = 2.0

    def __post_init__(self) -> None:
        if min(self.free_force_n, self.insertion_ratio, self.rotation_speed_rad_s,
               self.rotation_ratio) <= 0:
            raise ValueError(f"invalid mode thresholds {self}: all must be positive")


def _rows(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    return a


def classify_modes(f_if: np.ndarray, w_if: np.ndarray,
                   thr: ModeThresholds = ModeThresholds()) -> np.ndarray:
    """Task mode per patch (N,) str from the IF-aligned force ``f_if`` (N,3, N) and angular
    velocity ``w_if`` (N,3, rad/s); rules and order in the module docstring."""
    f, w = _rows(f_if, "f_if"), _rows(w_if, "w_if")
    if f.shape != w.shape:
        raise ValueError(f"f_if and w_if differ in shape: {f.shape} vs {w.shape}")
    fn = np.linalg.norm(f, axis=1)
    free = fn < thr.free_force_n
    wz, wxy = np.abs(w[:, 2]), np.linalg.norm(w[:, :2], axis=1)
    rotation = ((wz >= thr.rotation_speed_rad_s) & (wz >= thr.rotation_ratio * wxy)
                & (f[:, 2] >= thr.free_force_n))
    insertion = np.abs(f[:, 0]) >= thr.insertion_ratio * np.linalg.norm(f[:, 1:], axis=1)
    return np.select([free, rotation, insertion], [FREE, ROTATION, INSERTION],
                     default=SURFACE).astype("<U9")


def control_structure(modes: np.ndarray, f_if: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table I per patch: selection mask (N,6) uint8 and reference wrench (N,6) float64 in IF
    axes (N, N*m; NaN where not force-controlled). ``f_if`` (N,3): IF-aligned force, N, whose z
    component is the reference normal force of surface and rotation patches."""
    modes = np.asarray(modes, dtype=str)
    f = _rows(f_if, "f_if")
    if modes.shape != (len(f),):
        raise ValueError(f"modes: expected shape ({len(f)},), got {modes.shape}")
    unknown = set(modes.tolist()) - set(MODES)
    if unknown:
        raise ValueError(f"unknown task modes {sorted(unknown)}; modes are {list(MODES)}")
    mask = np.zeros((len(f), 6), dtype=np.uint8)
    ref = np.full((len(f), 6), np.nan)
    for mode, (m, tmpl) in TABLE_I.items():
        rows = modes == mode
        if not rows.any():
            continue
        mask[rows] = m
        for i, v in enumerate(tmpl):
            ref[rows, i] = f[rows, 2] if v == _FZ else v
    return mask, ref


def expected_mode(task: str, phase: str) -> str | None:
    """The mode a scripted phase demonstrates (:data:`PHASE_MODES`), None when unknown."""
    return PHASE_MODES.get(f"{task}/{phase}", PHASE_MODES.get(phase))
