"""The router: debounced hysteresis on the local policy's mask probabilities."""

from __future__ import annotations

import numpy as np
import pytest

from fp_adapter.runtime.router import GLOBAL, LOCAL, Router, RouterConfig

DT = 0.02
Z = np.array([0, 0, 1, 0, 0, 0], dtype=float)


def run(router, probs, t0=0.0):
    return [router.update(t0 + i * DT, p) for i, p in enumerate(probs)]


def test_engages_after_engage_s_and_releases_after_release_s():
    r = Router(RouterConfig(engage_s=0.2, release_s=0.5))
    decs = run(r, [0.9 * Z] * 50 + [0.1 * Z] * 50)
    auth = np.array([d.authority == LOCAL for d in decs])
    t_on = np.argmax(auth) * DT
    t_off = (50 + np.argmax(~auth[50:])) * DT
    assert t_on == pytest.approx(0.2) and t_off - 50 * DT == pytest.approx(0.5)
    assert [d.switched for d in decs if d.switched] == ["engage", "release"]
    assert decs[30].force_axes == (False, False, True, False, False, False)
    assert decs[-1].force_axes == (False,) * 6  # released: every force axis reset
    assert r.switches == 2


def test_noisy_masks_switch_once_each_way():
    rng = np.random.default_rng(0)
    level = np.r_[np.full(150, 0.8), np.full(150, 0.2)]
    p = np.clip(level + rng.normal(0, 0.15, level.size), 0, 1)
    naive = int(np.sum(np.abs(np.diff((p >= 0.5).astype(int)))))
    assert naive >= 8  # a plain threshold chatters
    r = Router(RouterConfig(engage_s=0.2, release_s=0.5))
    decs = run(r, [pi * Z for pi in p])
    assert [d.switched for d in decs if d.switched] == ["engage", "release"]


def test_two_thresholds_give_amplitude_hysteresis():
    r = Router(RouterConfig(threshold_on=0.7, threshold_off=0.3, engage_s=0.0, release_s=0.0))
    seq = [0.6, 0.75, 0.5, 0.35, 0.29, 0.5, 0.69, 0.71]
    got = [d.authority for d in run(r, [x * Z for x in seq])]
    assert got == [GLOBAL, LOCAL, LOCAL, LOCAL, GLOBAL, GLOBAL, GLOBAL, LOCAL]


def test_axes_are_debounced_independently():
    r = Router(RouterConfig(engage_s=0.1, release_s=0.1))
    x = np.array([1.0, 0, 0, 0, 0, 0])
    decs = run(r, [0.9 * Z] * 10 + [0.9 * x] * 10)
    assert decs[9].force_axes == (False, False, True, False, False, False)
    assert decs[-1].force_axes == (True, False, False, False, False, False)
    assert all(d.authority == LOCAL for d in decs[6:])  # authority stays local through the swap


def test_missing_or_invalid_masks_release_after_the_release_time():
    r = Router(RouterConfig(engage_s=0.0, release_s=0.3))
    run(r, [0.9 * Z])
    assert r.authority == LOCAL
    decs = run(r, [None] * 10 + [np.full(6, np.nan)] * 10, t0=DT)
    auth = [d.authority for d in decs]
    # The first missing mask comes at t = DT; authority goes back exactly release_s later.
    assert auth.index(GLOBAL) == 15 and decs[15].t == pytest.approx(DT + 0.3, abs=1e-9)
    assert set(auth[:15]) == {LOCAL} and set(auth[15:]) == {GLOBAL}
    assert r.update(1.0, np.ones(3)).authority == GLOBAL  # malformed: counts as zero


def test_unflagged_contact_keeps_authority_global():
    # The router's only input is the mask: a low mask is global whatever the robot feels.
    r = Router()
    assert all(d.authority == GLOBAL for d in run(r, [np.full(6, 0.3)] * 100))


def test_config_is_validated():
    with pytest.raises(ValueError):
        RouterConfig(threshold_on=0.4, threshold_off=0.6)
    with pytest.raises(ValueError):
        RouterConfig(engage_s=-0.1)
    with pytest.raises(ValueError):
        RouterConfig(release_s=float("inf"))


def test_contact_gate_blocks_engagement_without_contact_and_releases_on_loss():
    from fp_adapter.runtime.router import Router, RouterConfig

    r = Router(RouterConfig(engage_s=0.0, release_s=0.1, contact_gate_n=1.0))
    on = np.array([0, 0, 0.9, 0, 0, 0])
    assert r.update(0.0, on, contact_n=0.2).authority == "global"  # mask fires in free space
    assert r.update(0.02, on, contact_n=3.0).authority == "local"  # contact: engage
    assert r.update(0.04, on, contact_n=0.1).authority == "local"  # debounced
    assert r.update(0.16, on, contact_n=0.1).authority == "global"  # released after release_s
    plain = Router(RouterConfig(engage_s=0.0))
    assert plain.update(0.0, on, contact_n=0.0).authority == "local"  # default: mask only
    with pytest.raises(ValueError, match="contact_gate_n"):
        RouterConfig(contact_gate_n=0.0)


def test_named_routers():
    from fp_adapter.runtime.router import DEFAULT_CONTACT_GATE_N, DEFAULT_ROUTER, ROUTERS, router_config

    assert ROUTERS == ("contact-gated", "paper", "global-motion")
    assert DEFAULT_ROUTER == "contact-gated"
    gated = router_config()
    assert gated.contact_gate_n == DEFAULT_CONTACT_GATE_N == 1.0 and gated.name == "contact-gated"
    assert router_config("contact-gated", 2.5).contact_gate_n == 2.5
    paper = router_config("paper", release_s=0.3)
    assert paper.contact_gate_n is None and paper.name == "paper" and paper.release_s == 0.3
    assert RouterConfig().name == "paper"  # the component alone is the paper's router
    assert gated.motion == paper.motion == "local"
    moving = router_config("global-motion", 2.0)
    assert moving.motion == "global" and moving.contact_gate_n == 2.0
    assert moving.name == "global-motion"
    with pytest.raises(ValueError, match="no contact gate"):
        router_config("paper", 1.0)
    with pytest.raises(ValueError, match="unknown router 'gated'"):
        router_config("gated")


def test_gated_touch_down_engages_once_contact_has_lasted_engage_s():
    # The mask fires 0.3 s before touch-down (position control carries the tool down meanwhile);
    # contact at t = 0.3 s; force control starts engage_s later, not before.
    from fp_adapter.runtime.router import router_config

    r = Router(router_config(engage_s=0.2, release_s=0.5))
    t = np.arange(40) * DT
    f = np.where(t >= 0.3 - 1e-9, 5.0, 0.0)
    decs = [r.update(ti, 0.9 * Z, contact_n=fi) for ti, fi in zip(t, f, strict=True)]
    first_local = next(d.t for d in decs if d.authority == LOCAL)
    assert first_local == pytest.approx(0.5)
    assert all(d.force_axes == (False,) * 6 for d in decs if d.t < 0.5 - 1e-9)
    paper = Router(router_config("paper", engage_s=0.2, release_s=0.5))
    decs = [paper.update(ti, 0.9 * Z, contact_n=fi) for ti, fi in zip(t, f, strict=True)]
    assert next(d.t for d in decs if d.authority == LOCAL) == pytest.approx(0.2)  # in free space


def test_a_global_motion_result_is_named_apart_from_the_default_router(tmp_path):
    from fp_adapter.evaluation.eval_runs import result_name
    from fp_adapter.evaluation.run_spec import RunSpec

    ck = tmp_path / "ck"
    ck.mkdir()
    name = lambda **kw: result_name(RunSpec(policy="vision-global", local=str(ck), **kw),  # noqa: E731
                                    "vision-global", "adaptive")
    assert name() == "push-and-flip__pybullet__force-policy__vision-global"
    assert name(router="global-motion") == name() + "__global-motion"
    assert name(router="global-motion", contact_gate_n=2.0) == name() + "__global-motion__gate2N"
    assert name(router="paper") == name() + "__paper-router"
