"""Episode labelling, the power-source hook, evaluation against ground truth, and plots.

Fast: synthetic checks of the patch grid, phases and the hook, then a labelling round trip on two
tiny push-and-flip demos collected into a temp directory. Slow (``pytest -m slow``): the figure
checks of the issue on 20 demos per task (scrape-hard, push-and-flip, plug).
"""

from __future__ import annotations

import json

import numpy as np
import pluggy
import pytest

from fp_adapter.data.labels import load_labels
from fp_adapter.data.reader import load_episode
from fp_adapter.frames import power_source
from fp_adapter.frames.labelling import (
    LabelParams,
    _window,
    dumps,
    evaluate_dir,
    label_dir,
    label_times,
    patch_signals,
    phases_at,
    plot_frames,
)
from fp_adapter.frames.power_source import FALLBACK_SOURCE, classify_phases
from fp_adapter.frames.task_modes import TABLE_I
from fp_adapter.methods import FRAME_METHODS
from fp_adapter.plugins import hookspecs
from fp_adapter.spatial import matrices_to_rot6d, quats_to_matrices


# -- the patch grid --------------------------------------------------------------------------------
def test_label_times_are_a_50hz_grid_inside_the_state_span():
    t = np.arange(1001) * 1e-3  # 0 .. 1.0 s at 1 kHz
    lt = label_times(t, 50.0)
    assert len(lt) == 51 and lt[0] == 0.0 and lt[-1] == pytest.approx(1.0)
    assert np.allclose(np.diff(lt), 0.02)
    assert label_times(np.arange(995) * 1e-3)[-1] == pytest.approx(0.98)


def test_patches_are_centred_and_clipped_at_the_ends():
    t = np.arange(1000) * 1e-3
    idx = _window(t, np.array([0.0, 0.5, 0.999]), 10)
    assert idx[0].tolist() == list(range(10))  # clipped at the start
    assert idx[1].tolist() == list(range(495, 505))  # 5 before the centre sample 500
    assert idx[2].tolist() == list(range(990, 1000))  # clipped at the end


def test_patch_signals_average_the_samples_of_each_patch():
    n = 1000
    t = np.arange(n) * 1e-3
    pose = np.tile([0.5, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0], (n, 1))
    pose[:, 0] += t  # moving along x at 1 m/s
    twist = np.zeros((n, 6))
    twist[:, 0] = 1.0
    wrench = np.zeros((n, 6))
    wrench[:, 2] = np.where(np.arange(n) % 2 == 0, 10.0, 20.0)  # alternating samples
    sig, p = patch_signals(t, pose, twist, wrench, np.array([0.5]), 10)
    assert np.allclose(sig.f, [[0.0, 0.0, 15.0]]) and np.allclose(sig.v, [[1.0, 0.0, 0.0]])
    assert sig.f_samples.shape == (1, 10, 3) and np.allclose(sig.R_tcp[0], np.eye(3))
    assert np.allclose(p, [[1.0, 0.0, 0.2]])  # the TCP at the centre sample (t = 0.5 s)


def test_phases_follow_the_phase_events():
    ev = [(0.0, "phase:free"), (1.0, "push"), (1.0, "phase:push"), (2.0, "phase:flip")]
    got = phases_at(ev, np.array([0.0, 0.5, 1.0, 1.5, 2.5]))
    assert got.tolist() == ["free", "free", "push", "push", "flip"]
    assert phases_at([(1.0, "push")], np.array([0.0, 2.0])).tolist() == ["unknown"] * 2


def test_gt_power_split_puts_friction_on_the_motion_axes_and_compliance_on_the_force_axes():
    """Against a known frame: scraping (f = F n + mu F s, v = V s) has all its power on the
    position-controlled axes (dissipative); pressing into a compliant face (v = d n) on z
    (structural); for an insertion kind both lateral axes are force-controlled."""
    from fp_adapter.frames.labelling import _gt_power_split

    R = np.eye(3)[None].repeat(3, axis=0)  # x = s, y, z = n
    f = np.array([[12.0, 0.0, 40.0], [0.0, 0.0, 25.0], [70.0, 2.0, 0.0]])
    v = np.array([[0.03, 0.0, 0.0], [0.0, 0.0, 0.004], [0.01, 0.001, 0.0]])
    st, di = _gt_power_split(f, v, R, np.array(["surface_normal", "surface_normal",
                                                "insertion_axis"]))
    assert np.allclose(st, [0.0, 0.1, 0.002]) and np.allclose(di, [0.36, 0.0, 0.7])


# -- the power-source hook ---------------------------------------------------------------------------
def fresh_pm(*plugins) -> pluggy.PluginManager:
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    pm.register(power_source, name="fp_adapter.frames.power_source")
    for i, p in enumerate(plugins):
        pm.register(p, name=f"test-{i}")
    return pm


META = {"power_source_prior": {"free": "structural", "scrape": "dissipative"}}


def test_default_reads_the_prior_per_phase_and_defers_outside_it():
    by, fb = classify_phases(["free", "scrape", "scrape", "press"], task="scrape-hard",
                             description="", first_image=None, meta=META, pm=fresh_pm())
    assert by == {"free": "structural", "scrape": "dissipative", "press": FALLBACK_SOURCE}
    assert fb == ["press"]
    wild = {"power_source_prior": {"*": "dissipative"}}
    assert classify_phases(["x"], task="t", description="", first_image=None, meta=wild,
                           pm=fresh_pm())[0] == {"x": "dissipative"}


def test_a_plugin_answers_first_and_may_defer():
    calls = []

    class Vlm:
        @hookspecs.hookimpl
        def fp_classify_power_source(self, task, phase, description, first_image, meta):
            calls.append((task, phase, description, None if first_image is None else first_image.shape))
            return "structural" if phase == "scrape" else None

    img = np.zeros((4, 4, 3), np.uint8)
    by, _ = classify_phases(["free", "scrape"], task="scrape-hard", description="scrape it",
                            first_image=img, meta=META, pm=fresh_pm(Vlm()))
    assert by == {"free": "structural", "scrape": "structural"}  # plug-in wins for scrape
    assert calls == [("scrape-hard", "free", "scrape it", (4, 4, 3)),
                     ("scrape-hard", "scrape", "scrape it", (4, 4, 3))]


def test_an_invalid_answer_is_an_error_naming_the_phase():
    class Bad:
        @hookspecs.hookimpl
        def fp_classify_power_source(self, task, phase, description, first_image, meta):
            return "frictional"

    with pytest.raises(ValueError, match="'frictional' for task 'plug', phase 'insertion'"):
        classify_phases(["insertion"], task="plug", description="", first_image=None,
                        meta={}, pm=fresh_pm(Bad()))


def test_the_default_is_a_registered_builtin():
    from fp_adapter.plugins.manager import BUILTIN_PLUGINS, get_plugin_manager

    assert "fp_adapter.frames.power_source" in BUILTIN_PLUGINS
    impls = get_plugin_manager().hook.fp_classify_power_source.get_hookimpls()
    assert any(i.plugin_name == "fp_adapter.frames.power_source" and i.trylast for i in impls)


# -- round trip on two tiny demos ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from fp_adapter_sims.collect import collect

    d = tmp_path_factory.mktemp("flip_demos")
    res = collect("push-and-flip", "pybullet", 2, d, workers=2, image_size=32, progress=False)
    assert len(res) == 2
    return d


def test_labels_round_trip_with_table_one_and_provenance(demos):
    summary = label_dir(demos, "adaptive")
    assert summary["episodes"] == 2 and summary["labels"] > 500
    for path in sorted(demos.glob("episode_*.h5")):
        ep = load_episode(path)
        lab = load_labels(path, "adaptive")
        a = lab.arrays
        L = len(a["t"])
        assert np.allclose(np.diff(a["t"]), 0.02) and lab.attrs["frame"] == "tcp"
        assert lab.attrs["patch_samples"] == 10 and lab.attrs["recovery"] == "adaptive"
        assert json.loads(lab.attrs["power_source_by_phase"]) == {
            k: v for k, v in ep.meta["power_source_prior"].items()
            if k in set(np.char.decode(a["phase"]).tolist())}
        # frames: proper rotations, relative to the TCP, rot6d consistent
        R, Rw = a["R"], a["R_world"]
        assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
        i = np.abs(ep.state.t[None, :] - a["t"][:, None]).argmin(axis=1)  # patch centres
        R_tcp = quats_to_matrices(ep.state.tcp_pose[i, 3:])
        assert np.allclose(np.einsum("nij,njk->nik", R_tcp, R), Rw, atol=1e-9)
        assert np.allclose(a["rot6d"], matrices_to_rot6d(R))
        assert np.allclose(a["rot6d_world"], matrices_to_rot6d(Rw))
        assert np.allclose(a["origin"], ep.state.tcp_pose[i, :3])
        # control structure: Table I per mode, reference force = IF-aligned force on z
        modes = np.char.decode(a["mode"])
        for mode, (mask, _) in TABLE_I.items():
            rows = modes == mode
            assert (a["mask"][rows] == np.array(mask)).all()
        surf = modes == "surface"
        assert np.allclose(a["wrench_ref"][surf, 2], a["wrench_if"][surf, 2])
        assert set(np.char.decode(a["power_source"]).tolist()) <= {"structural", "dissipative"}
        assert len(a["phase"]) == L and a["wrench_if"].shape == (L, 6)


def test_relabelling_replaces_atomically_and_keeps_other_methods(demos):
    label_dir(demos, "adaptive")
    label_dir(demos, "twist")
    label_dir(demos, "adaptive", LabelParams(patch_samples=20))
    path = sorted(demos.glob("episode_*.h5"))[0]
    ep = load_episode(path)
    assert set(ep.labels) >= {"adaptive", "twist"}
    assert ep.labels["adaptive"].attrs["patch_samples"] == 20
    assert ep.labels["twist"].attrs["patch_samples"] == 10
    assert not list(demos.glob(".*.tmp"))  # no temp file left behind
    assert set(np.char.decode(ep.labels["twist"].arrays["power_source"]).tolist()) == {"dissipative"}


def test_evaluation_reports_every_method_overall_and_per_phase(demos):
    res = evaluate_dir(demos)
    json.loads(dumps(res))  # JSON-ready
    assert res["episodes"] == 2 and res["contact_patches"] > 50
    assert set(res["methods"]) == set(FRAME_METHODS)
    for m in res["methods"].values():
        assert 0.0 <= m["median_deg"] <= 180.0 and 0.0 <= m["failure_rate"] <= 1.0
        assert {"push-and-flip/push", "push-and-flip/flip"} <= set(m["phases"])
        assert sum(p["patches"] for p in m["phases"].values()) == m["patches"]
        assert m["loaded"]["patches"] <= m["patches"]
    # Physics that holds whatever the prior: the push force lies along the push direction, so
    # taking the wrench as the intent recovers the ground truth's z there.
    assert res["methods"]["wrench"]["phases"]["push-and-flip/push"]["median_deg"] < 15.0
    ps = res["power_sources"]["push-and-flip/push"]
    assert ps["used"] == "structural" and ps["gt_implied"] == "structural"  # the task's prior


def test_plot_frames_writes_a_png(demos, tmp_path):
    out = plot_frames(sorted(demos.glob("episode_*.h5"))[0], tmp_path / "frames.png", "wrench")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_errors_name_the_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory"):
        label_dir(tmp_path / "missing")
    with pytest.raises(ValueError, match="no episode files"):
        evaluate_dir(tmp_path)
    with pytest.raises(ValueError, match="unknown method"):
        label_dir(tmp_path, "vlm")


# -- figure-level checks (slow) ---------------------------------------------------------------------
def _collect(root, task: str, n: int = 20):
    from fp_adapter_sims.collect import collect

    d = root / task
    collect(task, "pybullet", n, d, workers=2, image_size=32, progress=False)
    return d


@pytest.fixture(scope="module")
def scrape_tasks():
    """scrape-easy / scrape-hard registered for the collection if fp_adapter_sims.tasks lacks them."""
    from fp_adapter_sims.experts import EXPERTS
    from fp_adapter_sims.tasks import TASKS

    added = []
    if "scrape-hard" not in TASKS:
        from fp_adapter_sims.experts.scrape import ScrapeExpert
        from fp_adapter_sims.tasks.scrape import ScrapeEasy, ScrapeHard

        for name, cls in (("scrape-easy", ScrapeEasy), ("scrape-hard", ScrapeHard)):
            TASKS[name], EXPERTS[name] = cls, ScrapeExpert
            added.append(name)
    yield
    for name in added:
        TASKS.pop(name, None)
        EXPERTS.pop(name, None)


@pytest.mark.slow
def test_scrape_hard_figure(tmp_path_factory, scrape_tasks):
    """The paper's IF-recovery figure on 20 scrape-hard demos: adaptive has the lowest failure
    rate with a median <= 5 deg; twist-only has the next-lowest median; wrench-only is clearly
    worse (friction tilts the measured force); modes agree with the phases on >= 95 %."""
    d = _collect(tmp_path_factory.mktemp("scrape"), "scrape-hard")
    label_dir(d, "adaptive")
    m = evaluate_dir(d)["methods"]
    fail = {k: v["failure_rate"] for k, v in m.items()}
    med = {k: v["median_deg"] for k, v in m.items()}
    assert fail["adaptive"] == min(fail.values()) and med["adaptive"] <= 5.0
    assert med["twist"] == min(v for k, v in med.items() if k != "adaptive")
    assert fail["wrench"] > max(0.1, 3 * fail["twist"], 3 * fail["adaptive"])
    assert m["adaptive"]["mode_agreement"] >= 0.95


@pytest.mark.slow
def test_plug_figure(tmp_path_factory):
    res = evaluate_dir(_collect(tmp_path_factory.mktemp("plug"), "plug"))
    a = res["methods"]["adaptive"]
    assert a["median_deg"] <= 10.0
    # The plug's ground truth stays "insertion_axis" after the expert lets go (no force left to
    # classify): mode agreement is checked on the loaded contact patches.
    assert a["loaded"]["mode_agreement"] >= 0.95


@pytest.fixture(scope="module")
def flip_dir(tmp_path_factory):
    return _collect(tmp_path_factory.mktemp("flip"), "push-and-flip")


@pytest.mark.slow
def test_flip_figure_with_the_declared_priors(flip_dir):
    a = evaluate_dir(flip_dir)["methods"]["adaptive"]
    assert a["median_deg"] <= 10.0
    assert a["loaded"]["mode_agreement"] >= 0.95


def test_a_broken_episode_or_plugin_writes_nothing_and_names_the_file(demos, tmp_path):
    import shutil

    good = sorted(demos.glob("episode_*.h5"))[0]
    shutil.copy(good, tmp_path / "episode_000000.h5")
    (tmp_path / "episode_000001.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="episode_000001.h5"):
        label_dir(tmp_path, "wrench")
    assert "wrench" not in load_episode(tmp_path / "episode_000000.h5").labels

    class Bad:
        @hookspecs.hookimpl
        def fp_classify_power_source(self, task, phase, description, first_image, meta):
            return "heat"

    (tmp_path / "episode_000001.h5").unlink()
    before = (tmp_path / "episode_000000.h5").read_bytes()
    with pytest.raises(ValueError, match=r"episode_000000\.h5: fp_classify_power_source returned"):
        label_dir(tmp_path, "adaptive", pm=fresh_pm(Bad()))
    assert (tmp_path / "episode_000000.h5").read_bytes() == before


def test_relabelling_replaces_broken_labels(demos, tmp_path):
    """Old labels with a missing mask are reported as the mask, and `label` replaces them."""
    import shutil

    import h5py

    from fp_adapter.data.schema import DemoFormatError

    path = tmp_path / "episode_000000.h5"
    shutil.copy(sorted(demos.glob("episode_*.h5"))[0], path)
    label_dir(tmp_path, "wrench")
    with h5py.File(path, "r+") as f:
        del f["labels/wrench/mask"]
    with pytest.raises(DemoFormatError, match="labels/wrench/mask: missing"):
        load_episode(path)
    summary = label_dir(tmp_path, "wrench")
    assert summary["episodes"] == 1
    lab = load_episode(path).labels["wrench"]
    assert lab.arrays["mask"].shape == (len(lab.t), 6)
