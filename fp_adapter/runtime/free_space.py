"""Engagements without contact: force control switched on in free space.

Out of contact a force-controlled axis drives the tool toward its reference wrench at the
force-axis speed cap (5 cm/s by default) until it meets something; a false-positive mask on scrape
drove the tool that way into the rigid table (400-970 N impacts, controller faults). This module
counts such events on the 50 Hz execution steps of a trial.

**Definition.** An *engagement* is a rising edge of force control in the command sent to the
controller: a step whose command force-controls at least one axis while the previous step's
command force-controlled none. It is *without contact* (a free-space engagement) when the
measured contact-force norm ``|f|`` (F/T reading, robot on environment, N) stays below
``contact_n`` (:data:`CONTACT_N`, 1 N: the controller's contact threshold) at every sample from the
edge through ``window_s`` after it (:data:`WINDOW_S`, 0.5 s). The window lets a touch-down count
as in contact: a mask that fires just above the surface engages force control, which then brings
the tool onto it; within 0.5 s at the 5 cm/s cap that is up to 2.5 cm of approach, about what the
expert's guarded touch-downs cover. A window cut short by the end of the trial counts on the
samples it has. Contact lost *during* an engagement is not an engagement; its duration is
:func:`engaged_without_contact_s`.
"""

from __future__ import annotations

import numpy as np

from fp_adapter.runtime.controller_types import ControllerSettings

__all__ = ["CONTACT_N", "WINDOW_S", "free_space_engagements", "engaged_without_contact_s"]

CONTACT_N = float(ControllerSettings().contact_threshold[0])  # N
WINDOW_S = 0.5  # s


def _check(t: np.ndarray, engaged: np.ndarray, force_n: np.ndarray) -> tuple[np.ndarray, ...]:
    t = np.asarray(t, dtype=float)
    e = np.asarray(engaged, dtype=bool)
    f = np.asarray(force_n, dtype=float)
    if t.ndim != 1 or e.shape != t.shape or f.shape != t.shape:
        raise ValueError(f"t, engaged and force_n must be 1-D of one length, got shapes "
                         f"{t.shape}, {e.shape}, {f.shape}")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("t must be strictly increasing (s)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
        raise ValueError("t and force_n must be finite")
    return t, e, f


def free_space_engagements(t: np.ndarray, engaged: np.ndarray, force_n: np.ndarray,
                           contact_n: float = CONTACT_N, window_s: float = WINDOW_S) -> int:
    """Engagements without contact (module docstring) in a trace sampled at times ``t`` (s,
    increasing): ``engaged[i]`` whether the command at ``t[i]`` force-controls any axis,
    ``force_n[i]`` the measured contact-force norm (N). The first sample's engagement counts as a
    rising edge."""
    t, e, f = _check(t, engaged, force_n)
    if not (contact_n > 0 and window_s >= 0):
        raise ValueError(f"need contact_n > 0 N and window_s >= 0 s, got {contact_n}, {window_s}")
    rising = np.flatnonzero(e & ~np.r_[False, e[:-1]])
    n = 0
    for i in rising:
        win = (t >= t[i]) & (t <= t[i] + window_s + 1e-9)
        n += bool(np.all(f[win] < contact_n))
    return n


def engaged_without_contact_s(t: np.ndarray, engaged: np.ndarray, force_n: np.ndarray,
                              contact_n: float = CONTACT_N) -> float:
    """Time (s) during which the command force-controlled some axis while ``|f| < contact_n``:
    each such sample counts until the next one (the last sample counts one median step)."""
    t, e, f = _check(t, engaged, force_n)
    if t.size == 0:
        return 0.0
    dt = np.diff(t, append=t[-1] + (np.median(np.diff(t)) if t.size > 1 else 0.0))
    return float(np.sum(dt[e & (f < contact_n)]))
