"""Closed-loop model selection (``fp_adapter.learning.model_selection``, ``--select-every``): the
ranking rule, the seed-range checks, candidates of both trainers, installing the chosen one (its files
become OUT and load with the normal loaders) and resuming after a selection. The evaluations are
canned (a fake ``run_eval``) except in the end-to-end tests, which run real trials (``slow``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

# Synthetic episodes of the sibling test modules (tests/ is on sys.path under pytest).
from test_local_policy import TINY, write_labelled_episode
from test_vision_policy import SIZE, _tiny_demo

from fp_adapter.cli import main
from fp_adapter.data.schema import episode_filename
from fp_adapter.evaluation import eval_runs
from fp_adapter.evaluation.results import TrialResult
from fp_adapter.learning.local_checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    load_checkpoint,
)
from fp_adapter.learning.model_selection import (
    SELECTION_FILE,
    SelectionSpec,
    candidate_dir,
    candidate_entry,
    candidate_epochs,
    check_resumed_candidates,
    check_seed_range,
    choose,
    local_selection_policy,
    score,
    select_checkpoint,
)
from fp_adapter.learning.training import TrainConfig, train
from fp_adapter.learning.vision_policy import TrainSettings, train_vision_policy
from fp_adapter.learning.vision_policy import load_checkpoint as load_vision

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _cfg(**kw) -> TrainConfig:
    base = dict(epochs=1, batch_size=32, lr=1e-3, label_method="synthetic", threads=1,
                val_fraction=0.34, eval_batch_size=64, phi_max_age=0.3)
    base.update(kw)
    return TrainConfig(**base)


def _result(stages_per_trial: list[dict[str, float]], faults: int = 0) -> dict:
    """A canned ``run_eval`` result of trials with these stage values."""
    names = list(stages_per_trial[0])
    trials = [TrialResult(seed=i, stages=st, success=all(v == 1.0 for v in st.values()),
                          max_contact_force_n=0.0) for i, st in enumerate(stages_per_trial)]
    return {"per_trial": trials, "stage_names": names,
            "stages": {n: float(np.mean([st[n] for st in stages_per_trial])) for n in names},
            "faults": faults, "free_space_engagements": 0, "seed_warning": None}


def _entry(epoch: int, final: float, mean_stages: float) -> dict:
    return {"epoch": epoch, "final": final, "mean_stages": mean_stages}


# -- the rule -----------------------------------------------------------------------------------
def test_success_first_then_stages_reached_then_the_later_epoch():
    a, b = _entry(2, 0.5, 2.5), _entry(4, 0.6, 1.8)
    assert choose([a, b]) is b  # final success outranks stages reached
    c = _entry(3, 0.6, 2.1)
    assert choose([a, b, c]) is c  # equal success: the one whose trials get further
    d = _entry(1, 0.6, 2.1)
    assert choose([d, c]) is c and choose([c, d]) is c  # a full tie: the later epoch
    # a global policy alone fails the last stage: ranked by how far it gets
    g = [_entry(1, 0.0, 0.9), _entry(2, 0.0, 1.4), _entry(3, 0.0, 1.1)]
    assert choose(g)["epoch"] == 2
    assert score(c) == (0.6, 2.1, 3)
    with pytest.raises(ValueError, match="no candidates"):
        choose([])


def test_candidate_entry_counts_half_credit_and_stages_reached():
    res = _result([{"push": 1.0, "flip": 0.5}, {"push": 1.0, "flip": 0.0},
                   {"push": 0.0, "flip": 0.0}, {"push": 1.0, "flip": 1.0}], faults=2)
    e = candidate_entry(5, res, 12.34)
    assert e["epoch"] == 5 and e["final"] == pytest.approx(0.375)
    assert e["mean_stages"] == pytest.approx((1.5 + 1.0 + 0.0 + 2.0) / 4)
    assert e["stages"] == {"push": 0.75, "flip": 0.375} and e["faults"] == 2
    assert e["wall_s"] == 12.3 and e["free_space_engagements"] == 0


def test_candidate_epochs_are_every_kth_and_the_last():
    assert candidate_epochs(10, 3) == [3, 6, 9, 10]
    assert candidate_epochs(6, 3) == [3, 6]
    assert candidate_epochs(2, 5) == [2]
    assert candidate_epochs(3, 1) == [1, 2, 3]
    assert candidate_dir("/x", 7) == Path("/x/candidates/epoch_007")


# -- seeds and options --------------------------------------------------------------------------
def test_selection_seeds_must_be_validation_seeds_and_held_out():
    assert check_seed_range(10000, 10, [0, 1, 2]) == range(10000, 10010)
    assert check_seed_range(19990, 10, []) == range(19990, 20000)
    for seed, trials in ((20000, 10), (19995, 10), (9995, 10), (0, 5)):
        with pytest.raises(ValueError, match="leave the validation range 10000-19999"):
            check_seed_range(seed, trials, [])
    with pytest.raises(ValueError, match=r"1 seed\(s\) are layouts of the demonstrations "
                                         r"\(10005\)"):
        check_seed_range(10000, 10, [3, 10005, 30000])


def test_a_local_policy_on_a_plugins_phi_is_selected_with_that_plugin(tmp_path):
    vision = str(ROOT / "plugins" / "vision_global.py")
    assert local_selection_policy(None, None, {}, {}) == ("scripted-privileged", {})
    assert local_selection_policy("vision-global", None, {}, {"checkpoint": "c"}) == (
        "vision-global", {"checkpoint": "c"})
    assert local_selection_policy(None, vision, {"checkpoint": "c"}, {}) == (
        vision, {"checkpoint": "c"})
    assert local_selection_policy("vision-global", vision, {}, {})[0] == vision  # same file
    with pytest.raises(ValueError, match="only that policy can feed it"):
        local_selection_policy("scripted-privileged", vision, {}, {})
    with pytest.raises(ValueError, match="drop --select-option"):
        local_selection_policy(None, vision, {}, {"noise_mm": "1"})
    with pytest.raises(ValueError, match="--select-trials must be an int >= 1"):
        SelectionSpec(kind="local", every=1, trials=0, policy="scripted-privileged")
    with pytest.raises(ValueError, match="with method global or global\\+scheduler"):
        SelectionSpec(kind="global", every=1, method="force-policy")


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sel_demos")
    for i in range(3):
        write_labelled_episode(d / episode_filename(i), seed=i)
    return d


def test_bad_selection_options_fail_before_any_epoch(tmp_path, capsys):
    d = tmp_path / "demos"
    d.mkdir()
    for i, seed in enumerate((3, 10004)):
        write_labelled_episode(d / episode_filename(i), seed=seed, duration=0.3)
    out = tmp_path / "out"
    for extra, msg in ((["--select-seed", "20000"], "leave the validation range"),
                       ([], "are layouts of the demonstrations (10004)")):
        rc = main(["train", str(d), "--out", str(out), "--labels", "synthetic",
                   "--select-every", "1", *extra])
        assert rc == 2 and msg in capsys.readouterr().err
        assert not (out / CONFIG_FILE).exists() and not (out / "candidates").exists()
    rc = main(["train", str(d), "--out", str(out), "--select-trials", "3"])
    assert rc == 2 and "--select-trials needs --select-every K" in capsys.readouterr().err
    rc = main(["train-global", str(d), "--out", str(out), "--select-method", "global"])
    assert rc == 2 and "--select-method needs --select-every K" in capsys.readouterr().err
    assert not (out / CONFIG_FILE).exists()


# -- installing the chosen candidate ------------------------------------------------------------
def _weights(d: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(d / WEIGHTS_FILE))


def _same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


class FakeEval:
    """Stands in for ``run_eval``: the canned stage values of each candidate epoch."""

    def __init__(self, by_epoch: dict[int, list[dict[str, float]]]) -> None:
        self.by_epoch = by_epoch
        self.specs: list = []

    def __call__(self, spec, on_trial=None) -> dict:
        self.specs.append(spec)
        ckpt = spec.local if spec.method == "force-policy" else spec.options["checkpoint"]
        epoch = int(Path(ckpt).name.split("_")[1])
        for _ in range(spec.trials):
            on_trial({"seed": 0})
        return _result(self.by_epoch[epoch])


def test_the_chosen_local_candidate_becomes_out_and_resume_continues_the_last_epoch(
        episodes, tmp_path, monkeypatch):
    out = tmp_path / "run"
    train(episodes, out, _cfg(epochs=3), TINY, progress=False, candidate_every=2)
    for e in (2, 3):
        _, conf = load_checkpoint(candidate_dir(out, e))
        assert conf["training"]["epochs_done"] == e
    assert not candidate_dir(out, 1).exists()
    assert _same(_weights(out), _weights(candidate_dir(out, 3)))
    ref = tmp_path / "ref"  # the run as it was before the selection
    shutil.copytree(out, ref, ignore=shutil.ignore_patterns("candidates"))
    fake = FakeEval({2: [{"a": 1.0, "b": 1.0}, {"a": 1.0, "b": 0.0}],
                     3: [{"a": 1.0, "b": 0.5}, {"a": 1.0, "b": 0.0}]})
    monkeypatch.setattr(eval_runs, "run_eval", fake)
    spec = SelectionSpec(kind="local", every=2, trials=2, workers=3, seed=10100,
                         policy="scripted-privileged", options={"noise_mm": "1"})
    rec = select_checkpoint(out, spec, 3, "plug", progress=False)
    s0 = fake.specs[0]
    assert (s0.method, s0.policy, s0.task, s0.seed, s0.trials, s0.workers) == (
        "force-policy", "scripted-privileged", "plug", 10100, 2, 3)
    assert (s0.latency_s, s0.local_latency_s, s0.options) == (0.1, 0.005, {"noise_mm": "1"})
    assert [Path(s.local) for s in fake.specs] == [candidate_dir(out, 2).resolve(),
                                                   candidate_dir(out, 3).resolve()]
    assert rec["chosen_epoch"] == 2 and rec["chosen"] == "candidates/epoch_002"
    assert rec["seeds"] == {"first": 10100, "count": 2} and rec["method"] == "force-policy"
    assert [c["final"] for c in rec["candidates"]] == [0.5, 0.25]
    assert set(rec["candidates"][0]) >= {"epoch", "final", "mean_stages", "stages", "faults",
                                         "free_space_engagements", "wall_s"}
    # OUT is the epoch-2 checkpoint, loads with the normal loader and records the selection
    assert _same(_weights(out), _weights(candidate_dir(out, 2)))
    _, conf = load_checkpoint(out)
    assert conf["selection"] == rec and conf["training"]["epochs_done"] == 2
    assert json.loads((out / SELECTION_FILE).read_text()) == rec
    # the hash covers the record: an edited selection does not load
    raw = json.loads((out / CONFIG_FILE).read_text())
    raw["selection"]["chosen_epoch"] = 3
    (tmp_path / "edited").mkdir()
    (tmp_path / "edited" / CONFIG_FILE).write_text(json.dumps(raw))
    (tmp_path / "edited" / WEIGHTS_FILE).write_bytes((out / WEIGHTS_FILE).read_bytes())
    with pytest.raises(CheckpointError, match="checkpoint_sha256"):
        load_checkpoint(tmp_path / "edited")
    # resuming continues from the last epoch's weights (not the selected ones): the same
    # weights as resuming the same run without a selection
    train(episodes, out, _cfg(epochs=4), TINY, progress=False, resume=True)
    train(episodes, ref, _cfg(epochs=4), TINY, progress=False, resume=True)
    assert _same(_weights(out), _weights(ref))
    assert not (out / SELECTION_FILE).exists() and "selection" not in load_checkpoint(out)[1]
    # resuming with candidates needs those of the epochs done (checked before training)
    check_resumed_candidates(out, 6, 3)  # epoch 3 is there
    for run, every in ((out, 2), (ref, 3)):  # epoch 4 (out), 3 (ref: none) missing
        with pytest.raises(ValueError, match="wrote no candidate of epoch"):
            check_resumed_candidates(run, 6, every)
    stale = candidate_dir(tmp_path / "fresh", 1)
    stale.mkdir(parents=True)
    (stale / CONFIG_FILE).write_text("{}")
    with pytest.raises(ValueError, match="holds candidates of an earlier run"):
        train(episodes, tmp_path / "fresh", _cfg(epochs=1), TINY, progress=False,
              candidate_every=1)


@pytest.fixture(scope="module")
def vision_demos(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sel_vdemos")
    for k in range(2):
        _tiny_demo(d / episode_filename(k), seed=k)
    return d


def test_global_candidates_are_the_weights_at_their_epoch_and_the_choice_loads(
        vision_demos, tmp_path, monkeypatch):
    out = tmp_path / "g"
    rep = train_vision_policy(vision_demos, out, TrainSettings(
        epochs=3, batch_size=16, horizon=3, image_size=SIZE, threads=1, val_fraction=0.5),
        progress=False, candidate_every=1)
    curve = json.loads((out / CONFIG_FILE).read_text())["training"]["val_curve"]
    states = {e: load_vision(candidate_dir(out, e))[1].state_dict() for e in (1, 2, 3)}
    assert not _same(states[1], states[3])
    best = int(np.argmin(curve)) + 1  # OUT keeps the best validation loss, as before
    assert _same(load_vision(out)[1].state_dict(), states[best])
    for e in (1, 2, 3):
        tr = load_vision(candidate_dir(out, e))[2]["training"]
        assert tr["epochs_done"] == e and tr["val_loss"] == round(curve[e - 1], 5)
    assert rep["val_loss"] == round(min(curve), 5)
    fake = FakeEval({1: [{"push": 1.0, "flip": 0.0}], 2: [{"push": 0.5, "flip": 0.0}],
                     3: [{"push": 0.0, "flip": 0.0}]})
    monkeypatch.setattr(eval_runs, "run_eval", fake)
    spec = SelectionSpec(kind="global", every=1, trials=1, method="global+scheduler")
    rec = select_checkpoint(out, spec, 3, "push-and-flip", progress=False)
    assert [s.method for s in fake.specs] == ["global+scheduler"] * 3
    assert {s.policy for s in fake.specs} == {"vision-global"} and fake.specs[0].local is None
    assert fake.specs[2].options == {"checkpoint": str(candidate_dir(out, 3).resolve())}
    assert rec["chosen_epoch"] == 1  # nobody flips: the one that gets furthest
    _, model, conf = load_vision(out)
    assert _same(model.state_dict(), states[1]) and conf["selection"] == rec


def test_train_global_command_with_selection(vision_demos, tmp_path, monkeypatch, capsys):
    fake = FakeEval({1: [{"push": 1.0, "flip": 0.0}] * 2, 2: [{"push": 1.0, "flip": 0.5}] * 2})
    monkeypatch.setattr(eval_runs, "run_eval", fake)
    out = tmp_path / "c"
    assert main(["train-global", str(vision_demos), "--out", str(out), "--epochs", "2",
                 "--horizon", "3", "--image-size", str(SIZE), "--threads", "1",
                 "--select-every", "1", "--select-trials", "2", "--select-seed", "12000",
                 "--select-workers", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    sel = rep["selection"]
    assert sel["chosen_epoch"] == 2 and sel["seeds"] == {"first": 12000, "count": 2}
    assert sel["candidates"] == [{"epoch": 1, "final": 0.0, "mean_stages": 1.0},
                                 {"epoch": 2, "final": 0.5, "mean_stages": 1.5}]
    assert sel["method"] == "global" and Path(sel["file"]) == out / SELECTION_FILE
    assert load_vision(out)[2]["selection"]["chosen_epoch"] == 2
    assert fake.specs[0].workers == 1 and fake.specs[0].latency_s == 0.1


# -- end to end (real trials) -------------------------------------------------------------------
@pytest.mark.slow
def test_train_global_selects_by_real_closed_loop_trials(tmp_path, capsys):
    """Collected plug demos, 2 epochs, a candidate per epoch, one short real trial each."""
    demos = tmp_path / "plug"
    assert main(["collect", "--task", "plug", "--episodes", "2", "--image-size", "32",
                 "--out", str(demos), "--json"]) == 0
    capsys.readouterr()
    out = tmp_path / "g"
    assert main(["train-global", str(demos), "--out", str(out), "--epochs", "2",
                 "--image-size", "32", "--threads", "1", "--select-every", "1",
                 "--select-trials", "1", "--select-workers", "1", "--select-max-seconds", "1",
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    rec = json.loads((out / SELECTION_FILE).read_text())
    assert [c["epoch"] for c in rec["candidates"]] == [1, 2]
    assert rec["chosen_epoch"] == rep["selection"]["chosen_epoch"]
    assert rec["task"] == "plug" and rec["method"] == "global" and rec["seeds"]["first"] == 10000
    assert set(rec["candidates"][0]["stages"]) == {"contact", "match", "plug_in"}
    _, _, conf = load_vision(out)
    assert conf["selection"] == rec
