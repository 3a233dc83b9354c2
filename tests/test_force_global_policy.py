"""The force-aware global baselines (issue 16): the wrench window, the networks (force reaching
the chunk, the FoAR gate closing it), checkpoints, the plug-ins, a 1-epoch train-global run per
baseline on tiny demos, the zero-force ablation, and the simulator's wrench history."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fp_adapter.cli import main
from fp_adapter.data.reader import list_episodes
from fp_adapter.data.schema import episode_filename
from fp_adapter.data.writer import EpisodeWriter
from fp_adapter.learning.force_global_policy import (
    CHECKPOINT_FORMAT,
    ForceGlobalPolicy,
    ForceInputConfig,
    ForceMotorNet,
    ForceSettings,
    contact_labels,
    demo_observations,
    load_force_checkpoint,
    load_global_checkpoint,
    make_plugin_policy,
    train_force_policy,
    wrench_window,
    zero_force_ablation,
    zero_force_observation,
)
from fp_adapter.learning.local_checkpoint import CheckpointError, rehash_checkpoint
from fp_adapter.learning.vision_policy import TrainSettings, VisionPolicyConfig, train_vision_policy
from fp_adapter.plugins.global_policy import PolicyContext

ROOT = Path(__file__).resolve().parents[1]
SIZE = 32


def _force_demo(path: Path, seed: int, duration: float = 2.0) -> None:
    """A synthetic episode: the TCP moves along +x at 3 cm/s, touches down at t = 1 s and then
    pushes with 5 N + a seed-dependent offset along -z (1 kHz state, 50 Hz commands, 15 Hz
    global images of a red square moving with the TCP)."""
    rng = np.random.default_rng(seed)
    meta = {"task": "push-and-flip", "backend": "pybullet", "seed": seed, "parameters": {}}
    w = EpisodeWriter(path, meta)
    x0 = 0.5 + 0.02 * rng.standard_normal()
    from fp_adapter.runtime.controller_types import MotionForceCommand

    for i in range(int(duration * 1000) + 1):
        t = i / 1000.0
        pose = [x0 + 0.03 * t, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0]
        wrench = np.zeros(6)
        if t >= 1.0:
            wrench[2] = -(5.0 + 2.0 * seed)
        w.add_state(t, pose, [0.03, 0, 0, 0, 0, 0], wrench, np.zeros(7), np.zeros(7), 0.0)
        if i % 20 == 0:
            w.add_command(t, MotionForceCommand(pose=pose, twist=[0.03, 0, 0, 0, 0, 0]))
    for k in range(int(duration * 15) + 1):
        t = k / 15.0
        rgb = np.full((SIZE, SIZE, 3), 90, np.uint8)
        c = int(4 + 20 * t / duration)
        rgb[12:20, c:c + 8] = (220, 40, 40)
        w.add_image("global", t, rgb, None, np.eye(3), np.array([1, 0, 0.5, 1, 0, 0, 0.0]), "test")
    w.finish(True, {"push": 0.0, "flip": 0.0})


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("force_demos")
    for k in range(2):
        _force_demo(d / episode_filename(k), seed=k)
    return d


SETTINGS = TrainSettings(epochs=1, batch_size=16, horizon=5, image_size=SIZE, threads=1,
                         val_fraction=0.5)


@pytest.fixture(scope="module")
def checkpoints(demos, tmp_path_factory) -> dict[str, Path]:
    out = {}
    for kind in ("vision-force", "foar"):
        out[kind] = tmp_path_factory.mktemp(kind)
        train_force_policy(demos, out[kind], SETTINGS, ForceSettings(kind=kind), progress=False)
    out["vision"] = tmp_path_factory.mktemp("vision")
    train_vision_policy(demos, out["vision"], SETTINGS, progress=False)
    return out


# -- the wrench window ----------------------------------------------------------------------------
def test_wrench_window_is_bin_means_oldest_first_and_holds_before_the_stream():
    t = np.arange(0, 2001) / 1000.0
    w = np.zeros((t.size, 6))
    w[:, 0] = t  # a ramp: each bin's mean is its centre (up to the right-closed edges)
    w[:, 5] = 1.0
    win = wrench_window(t, w, [1.0, 0.05], window=4, bin_s=0.1)
    assert win.shape == (2, 4, 6)
    assert np.allclose(win[0, :, 0], [0.6505, 0.7505, 0.8505, 0.9505], atol=1e-9)
    assert np.allclose(win[0, :, 5], 1.0)
    # at t = 0.05 s three bins lie before the stream: they hold its first sample (0)
    assert np.allclose(win[1, :3, 0], 0.0) and np.isclose(win[1, 3, 0], 0.025, atol=1e-9)
    with pytest.raises(ValueError, match="expected t \\(N,\\) and wrench \\(N, 6\\)"):
        wrench_window(t, w[:, :3], [1.0], 4, 0.1)


def test_contact_labels_use_the_force_threshold_around_the_sample():
    t = np.arange(0, 3001) / 1000.0
    w = np.zeros((t.size, 6))
    w[(t > 1.5) & (t < 1.6), 2] = -3.0
    lab = contact_labels(t, w, [0.2, 0.6, 1.55, 1.65, 1.75], before_s=0.1, after_s=1.0,
                         contact_n=1.0)
    assert lab.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0]
    assert contact_labels(t, w, [1.55], 0.1, 1.0, contact_n=5.0).tolist() == [0.0]


# -- the networks ---------------------------------------------------------------------------------
def _net(kind: str):
    cfg = VisionPolicyConfig(image_size=SIZE, horizon=5, channels=(8, 8, 8, 8), feature_dim=32)
    torch.manual_seed(0)
    return ForceMotorNet(cfg, ForceInputConfig(kind=kind, window=6, force_dim=16)).eval()


def _inputs(b: int = 3, requires_grad: bool = False):
    g = torch.Generator().manual_seed(1)
    img = torch.rand(b, 3, SIZE, SIZE, generator=g) - 0.5
    pose = torch.randn(b, 9, generator=g)
    wrench = torch.randn(b, 6, 6, generator=g).requires_grad_(requires_grad)
    return img, pose, wrench


@pytest.mark.parametrize("kind", ["vision-force", "foar"])
def test_shapes_and_the_force_input_reaches_the_chunk(kind):
    net = _net(kind)
    img, pose, wrench = _inputs(requires_grad=True)
    out, phi, logit = net(img, pose, wrench)
    assert out.shape == (3, 5, 6) and phi.shape == (3, 32)
    assert (logit is None) == (kind == "vision-force") and (logit is None or logit.shape == (3,))
    out.sum().backward()
    assert wrench.grad is not None and float(wrench.grad.abs().sum()) > 0
    with torch.no_grad():
        moved = net(img, pose, wrench + 3.0)[0]
    assert float((moved - out.detach()).abs().max()) > 1e-4


def test_foar_gate_closes_the_force_path_when_contact_is_predicted_off():
    net = _net("foar")
    img, pose, wrench = _inputs(requires_grad=True)
    with torch.no_grad():
        net.contact[-1].bias.fill_(-60.0)  # predicted contact probability ~1e-26
    out, _, logit = net(img, pose, wrench)
    assert float(torch.sigmoid(logit.detach()).max()) < 1e-20
    with torch.no_grad():
        moved = net(img, pose, wrench * 10.0 + 5.0)[0]
    assert torch.allclose(moved, out, atol=1e-6)
    net.gate_override = 0.0
    out, _, _ = net(img, pose, wrench)
    out.sum().backward()
    assert float(wrench.grad.abs().max()) == 0.0
    net.gate_override = 1.0  # the same weights with the gate open do use the force
    with torch.no_grad():
        assert float((net(img, pose, wrench * 10.0 + 5.0)[0] - net(img, pose, wrench)[0])
                     .abs().max()) > 1e-4


# -- training, checkpoints, plug-ins --------------------------------------------------------------
def test_tiny_training_per_baseline_and_checkpoint_round_trip(checkpoints, demos):
    obs = demo_observations(list_episodes(demos), every=10)
    for kind in ("vision-force", "foar"):
        ck = checkpoints[kind]
        assert {p.name for p in ck.iterdir()} == {"model.pt", "config.json", "loss.png"}
        cfg, fcfg, model, conf = load_force_checkpoint(ck)
        assert conf["format"] == CHECKPOINT_FORMAT and fcfg.kind == kind
        assert (fcfg.window, fcfg.bin_s, cfg.horizon, cfg.image_size) == (10, 0.1, 5, SIZE)
        assert conf["action_targets"] == "commanded"
        assert np.all(np.asarray(fcfg.wrench_std) > 0)
        a, b = ForceGlobalPolicy.from_checkpoint(ck), ForceGlobalPolicy.from_checkpoint(ck)
        ra, rb = a(obs[-1]), b(obs[-1])
        assert ra["poses"].shape == (5, 7) and np.array_equal(ra["poses"], rb["poses"])
        assert np.allclose(np.linalg.norm(ra["poses"][:, 3:], axis=1), 1.0)
        assert ra["phi"].shape == (128,) and np.all(np.isfinite(ra["phi"]))
        assert (a.last_contact_prob is None) == (kind == "vision-force")
        assert a.train_seeds == [0, 1]


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_checkpoint_checks_name_file_and_field(checkpoints, tmp_path):
    ck = checkpoints["foar"]
    bad = _copy(ck, tmp_path / "win")
    c = json.loads((bad / "config.json").read_text())
    c["force"]["window"] = 12
    (bad / "config.json").write_text(json.dumps(c))
    with pytest.raises(CheckpointError, match=r"win/config.json: checkpoint_sha256"):
        load_force_checkpoint(bad)
    rehash_checkpoint(bad)
    with pytest.raises(CheckpointError, match=r"model.pt: state_dict.force.1.weight: shape"):
        load_force_checkpoint(bad)
    for key, value, match in (("kind", "rdp", "force.kind: expected one of"),
                              ("window", 10**6, "force.window: 1000000 exceeds the limit"),
                              ("wrench_std", [1, 1, 0, 1, 1, 1], "force.wrench_std: values "
                                                                 "must be > 0")):
        bad = _copy(ck, tmp_path / key)
        c = json.loads((bad / "config.json").read_text())
        c["force"][key] = value
        (bad / "config.json").write_text(json.dumps(c))
        rehash_checkpoint(bad)
        with pytest.raises(CheckpointError, match=match):
            load_force_checkpoint(bad)
    with pytest.raises(CheckpointError, match="format: expected 'fp_adapter.force_global', got "
                                              "'fp_adapter.vision_global'"):
        load_force_checkpoint(checkpoints["vision"])
    with pytest.raises(CheckpointError, match="force.kind: is 'foar': a checkpoint of "
                                              "foar-global, not of vision-force-global"):
        ForceGlobalPolicy.from_checkpoint(ck, kind="vision-force")


def test_plugin_factory_options_and_observation_checks(checkpoints, demos):
    obs = demo_observations(list_episodes(demos), every=10)[-1]

    def ctx(**options):
        return PolicyContext(task="push-and-flip", backend="pybullet", options=options)

    pol = make_plugin_policy(ctx(checkpoint=str(checkpoints["foar"]), zero_force="true"), "foar",
                             "foar_global", "FP_ADAPTER_TEST_UNSET", ROOT / "plugins")
    assert pol.zero_force is True
    plain = ForceGlobalPolicy.from_checkpoint(checkpoints["foar"])
    assert np.array_equal(pol(obs)["poses"], plain(zero_force_observation(obs))["poses"])
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['noise_mm'\]"):
        make_plugin_policy(ctx(checkpoint="x", noise_mm="3"), "foar", "foar_global",
                           "FP_ADAPTER_TEST_UNSET", ROOT / "plugins")
    with pytest.raises(ValueError, match="zero_force='maybe': expected true or false"):
        make_plugin_policy(ctx(checkpoint="x", zero_force="maybe"), "foar", "foar_global",
                           "FP_ADAPTER_TEST_UNSET", ROOT / "plugins")
    with pytest.raises(ValueError, match="no checkpoint for task 'plug'"):
        make_plugin_policy(PolicyContext(task="plug", backend="pybullet"), "foar",
                           "foar_global", "FP_ADAPTER_TEST_UNSET", ROOT / "plugins")
    with pytest.raises(ValueError, match="observation has no wrench_history"):
        plain({k: v for k, v in obs.items() if k != "wrench_history"})
    late = {**obs, "wrench_history": {"t": obs["wrench_history"]["t"][-50:],
                                      "wrench": obs["wrench_history"]["wrench"][-50:]}}
    with pytest.raises(ValueError, match="wrench_history starts at .* after the start of the "
                                         "policy's 1 s window"):
        plain(late)


def test_train_global_command_per_baseline(demos, tmp_path, capsys):
    for kind in ("vision-force", "foar"):
        out = tmp_path / kind
        assert main(["train-global", str(demos), "--model", kind, "--out", str(out), "--epochs",
                     "1", "--horizon", "3", "--image-size", str(SIZE), "--threads", "1",
                     "--wrench-window", "4", "--json"]) == 0
        rep = json.loads(capsys.readouterr().out)
        assert rep["model"] == f"{kind}-global" and rep["wrench_window_s"] == pytest.approx(0.4)
        assert 0.3 < rep["contact_fraction"] < 0.9 and Path(rep["loss_png"]).exists()
        assert ("val_contact_accuracy" in rep) == (kind == "foar")
        assert load_force_checkpoint(out)[1].window == 4
    assert main(["train-global", str(demos), "--out", str(tmp_path / "v"),
                 "--wrench-window", "4"]) == 2
    assert "--wrench-window needs --model vision-force or foar" in capsys.readouterr().err
    assert main(["train-global", str(demos), "--model", "foar", "--out", str(tmp_path / "s"),
                 "--select-every", "1"]) == 2
    assert "--select-every is not supported with --model foar" in capsys.readouterr().err


# -- the zero-force ablation ----------------------------------------------------------------------
def _script():
    spec = importlib.util.spec_from_file_location("zero_force_ablation",
                                                  ROOT / "scripts" / "zero_force_ablation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_zero_force_ablation_is_positive_with_a_force_pathway_and_zero_without(
        checkpoints, demos, tmp_path, capsys):
    obs = demo_observations(list_episodes(demos), every=5)
    assert len(obs) == 2 * 7 and obs[3]["wrench_history"]["t"][-1] <= obs[3]["t"]
    zeroed = zero_force_observation(obs[-1])
    assert not zeroed["wrench"].any() and not zeroed["wrench_history"]["wrench"].any()
    assert obs[-1]["wrench_history"]["wrench"].any()  # the original is untouched
    vf = zero_force_ablation(load_global_checkpoint(checkpoints["vision-force"]), obs)
    assert vf["mean_l2_m"] > 0 and vf["changed_fraction"] > 0 and vf["observations"] == 14
    vis = zero_force_ablation(load_global_checkpoint(checkpoints["vision"]), obs)
    assert vis["mean_l2_m"] == 0.0 and vis["max_l2_m"] == 0.0 and vis["changed_fraction"] == 0.0
    out = tmp_path / "abl.json"
    rc = _script().main([str(demos), str(checkpoints["vision"]), str(checkpoints["foar"]),
                         "--every", "5", "--json", "--out", str(out)])
    printed = json.loads(capsys.readouterr().out)
    assert rc == 0 and json.loads(out.read_text()) == printed
    rows = printed["checkpoints"]
    assert rows[str(checkpoints["vision"])]["mean_l2_m"] == 0.0
    assert rows[str(checkpoints["vision"])]["model"] == "vision"
    assert rows[str(checkpoints["foar"])]["mean_l2_m"] > 0
    assert _script().main([str(tmp_path), str(checkpoints["foar"])]) == 2
    assert "no episode files" in capsys.readouterr().err


# -- the simulator's wrench history and the plug-in under wrap ------------------------------------
def test_sim_observation_carries_the_1khz_wrench_history():
    from fp_adapter_sims.plugin import make_sim_robot

    robot = make_sim_robot("push-and-flip", image_size=32)
    try:
        first = robot.observation()["wrench_history"]
        assert first["t"].tolist() == [0.0] and first["wrench"].shape == (1, 6)
        for _ in range(2500):  # past the 2 s the ring buffer keeps
            robot.wait()
        obs = robot.observation()
        h = obs["wrench_history"]
        assert np.all(np.diff(h["t"]) > 0) and h["t"].shape == (2001,)
        assert np.isclose(h["t"][-1], obs["t"]) and np.isclose(h["t"][0], obs["t"] - 2.0)
        assert np.array_equal(h["wrench"][-1], obs["wrench"])
    finally:
        robot.close()


def test_force_plugin_files_run_under_wrap(checkpoints, capsys):
    rc = main(["wrap", str(ROOT / "plugins" / "foar_global.py"), "--task", "flip", "--option",
               f"checkpoint={checkpoints['foar']}", "--max-seconds", "0.5", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    res = json.loads(out.out)
    assert res["policy"] == "foar-global" and res["privileged"] is False
    assert res["validation"]["phi_dim"] == 128 and res["validation"]["waypoints"] == 5
    rc = main(["wrap", str(ROOT / "plugins" / "vision_force_global.py"), "--task", "flip",
               "--option", f"checkpoint={checkpoints['foar']}", "--max-seconds", "0.2"])
    err = capsys.readouterr().err
    assert rc == 2 and "not of vision-force-global" in err


def test_zero_force_evaluations_are_filed_apart():
    from fp_adapter.evaluation.eval_runs import REFERENCE_POLICIES, EvalSpec, result_name

    assert REFERENCE_POLICIES["foar-global"].is_file()
    assert REFERENCE_POLICIES["vision-force-global"].is_file()
    plain = EvalSpec(task="flip", policy="foar-global", method="global+scheduler")
    ablated = EvalSpec(task="flip", policy="foar-global", method="global+scheduler",
                       options={"zero_force": "true"})
    assert result_name(plain, "foar-global", None) == \
        "push-and-flip__pybullet__global+scheduler__foar-global"
    assert result_name(ablated, "foar-global", None) == \
        "push-and-flip__pybullet__global+scheduler__foar-global__zero-force"


def test_a_zero_force_result_records_its_options_and_is_written_apart(tmp_path):
    """The result of `eval --option zero_force=true` says so (``policy_options``) and is filed
    under its own name, beside the plain result, never over it."""
    import json

    from fp_adapter.evaluation.eval_runs import write_results
    from fp_adapter.evaluation.results import EvalResult, TrialResult

    src = ROOT / "docs" / "results" / "v4" / "scrape-hard__pybullet__global__foar-global.json"
    plain = json.loads(src.read_text())
    plain.pop("name"), plain.pop("command")

    def in_memory(res: dict) -> dict:  # a result as run_eval returns it: typed trials
        return {**res, "per_trial": [TrialResult.from_json(t) for t in res["per_trial"]]}

    ablated = {**plain, "policy_options": {"checkpoint": "CK", "zero_force": "true"}}
    w1 = write_results(in_memory(plain), tmp_path, plot=False)
    w2 = write_results(in_memory(ablated), tmp_path, plot=False)
    names = sorted(p.name for p in tmp_path.glob("*.json"))
    assert names == ["scrape-hard__pybullet__global__foar-global.json",
                     "scrape-hard__pybullet__global__foar-global__zero-force.json"], (w1, w2)
    back = json.loads((tmp_path / names[1]).read_text())
    assert back["policy_options"]["zero_force"] == "true"
    assert EvalResult.from_json(back, names[1]).to_json()["policy_options"] == back["policy_options"]
