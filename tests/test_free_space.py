"""The free-space engagement counter on synthetic 50 Hz traces whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from fp_adapter.runtime.free_space import (
    CONTACT_N,
    WINDOW_S,
    engaged_without_contact_s,
    free_space_engagements,
)
from fp_adapter.runtime.router import DEFAULT_CONTACT_GATE_N

DT = 0.02
T = np.arange(150) * DT  # 3 s at 50 Hz


def _on(a: float, b: float) -> np.ndarray:
    """Force control on for a <= t < b (s)."""
    return (T >= a - 1e-9) & (T < b - 1e-9)


def _force(t_contact: float | None, level: float = 10.0) -> np.ndarray:
    """|f| 0.2 N (free space) until ``t_contact``, ``level`` N after it."""
    f = np.full(T.shape, 0.2)
    if t_contact is not None:
        f[T >= t_contact - 1e-9] = level
    return f


def test_engagement_far_from_any_contact_counts_once():
    assert free_space_engagements(T, _on(0.5, 2.5), _force(None)) == 1


def test_touch_down_within_the_window_is_in_contact():
    # the mask fires 0.3 s before the surface: force control brings the tool onto it
    assert free_space_engagements(T, _on(0.5, 3.0), _force(0.8)) == 0
    # ... and at the window's edge still counts as contact
    assert free_space_engagements(T, _on(0.5, 3.0), _force(0.5 + WINDOW_S)) == 0


def test_contact_only_after_the_window_counts():
    assert free_space_engagements(T, _on(0.5, 3.0), _force(0.5 + WINDOW_S + DT)) == 1


def test_each_rising_edge_is_judged_on_its_own():
    engaged = _on(0.2, 0.6) | _on(1.0, 1.4) | _on(2.0, 3.0)
    f = _force(None)
    f[(T >= 2.1) & (T < 3.0)] = 5.0  # only the third engagement meets a surface
    assert free_space_engagements(T, engaged, f) == 2


def test_engaging_in_contact_and_losing_it_later_is_no_free_space_engagement():
    engaged = _on(1.0, 3.0)
    f = _force(0.9)
    f[T >= 2.0] = 0.3  # contact lost for the last second, force control still on
    assert free_space_engagements(T, engaged, f) == 0
    assert engaged_without_contact_s(T, engaged, f) == pytest.approx(1.0)


def test_below_the_contact_threshold_is_free_space():
    assert free_space_engagements(T, _on(0.5, 2.5), _force(0.6, level=0.99 * CONTACT_N)) == 1
    assert free_space_engagements(T, _on(0.5, 2.5), _force(0.6, level=CONTACT_N)) == 0


def test_a_window_cut_short_by_the_end_of_the_trial_counts_on_what_it_has():
    assert free_space_engagements(T, _on(2.9, 3.0), _force(None)) == 1
    assert free_space_engagements(T, T >= 0.0, _force(None)) == 1  # engaged from the first step


def test_no_force_control_means_nothing_to_count():
    assert free_space_engagements(T, np.zeros(T.shape, bool), _force(None)) == 0
    assert engaged_without_contact_s(T, np.zeros(T.shape, bool), _force(None)) == 0.0
    assert free_space_engagements([], [], []) == 0


def test_engaged_time_without_contact():
    # 1 s of force control in free space, then 1 s in contact
    engaged, f = _on(0.5, 2.5), _force(1.5)
    assert engaged_without_contact_s(T, engaged, f) == pytest.approx(1.0)


def test_the_contact_gated_router_gate_is_the_counter_threshold():
    # the default gate engages only at |f| >= CONTACT_N, so it cannot produce a counted engagement
    assert DEFAULT_CONTACT_GATE_N >= CONTACT_N


@pytest.mark.parametrize(("args", "message"), [
    ((T, _on(0, 1)[:-1], _force(None)), "one length"),
    ((T[::-1], _on(0, 1), _force(None)), "increasing"),
    ((T, _on(0, 1), np.full(T.shape, np.nan)), "finite"),
])
def test_bad_traces_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        free_space_engagements(*args)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="contact_n"):
        free_space_engagements(T, _on(0, 1), _force(None), contact_n=0.0)
