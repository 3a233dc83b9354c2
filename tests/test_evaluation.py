"""``fp-adapter eval`` / the rollout's methods: the execution layer per method, the local force
policy inside the rollout, parallel trials that agree with serial ones, the result files, and
clear errors for what cannot run."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fp_adapter.cli import cli, main
from fp_adapter.evaluation.results import TrialResult
from fp_adapter.evaluation.rollout import RolloutConfig, run_trial, scheduler_config
from fp_adapter.learning.local_checkpoint import save_checkpoint
from fp_adapter.learning.local_dataset import DerivedPhi
from fp_adapter.learning.local_network import LocalPolicyConfig, LocalPolicyNet
from fp_adapter.methods import FRAME_METHODS, RUN_METHODS

TINY = LocalPolicyConfig(image_size=16, widths=(4, 8, 8, 8), embed_dim=16, history=8, horizon=4,
                         gru_hidden=16, head_hidden=(16, 8), mip_hidden=32,
                         phi_dim=DerivedPhi().dim)
FAST = ["--latency", "0.05", "--local-latency", "0.005", "--max-seconds", "1.2"]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    """A randomly initialised local policy (untrained: the tests check plumbing, not skill)."""
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("tiny_local") / "ck"
    save_checkpoint(d, LocalPolicyNet(TINY), DerivedPhi().describe(),
                    {"demo_backend": "pybullet", "demo_task": "push-and-flip"})
    return d


def _eval(args: list[str], capsys) -> tuple[int, dict | str]:
    code = main(["eval", *args])
    out = capsys.readouterr()
    if code != 0:
        return code, out.err
    return code, json.loads(out.out)


def test_methods_and_their_execution_layers():
    assert RUN_METHODS == ("global", "global+scheduler", "force-policy")
    for command, names in (("eval", RUN_METHODS), ("wrap", RUN_METHODS), ("label", FRAME_METHODS),
                           ("plot-frames", FRAME_METHODS)):
        opt = next(p for p in cli.commands[command].params if p.name == "method")
        assert tuple(opt.type.choices) == names, command  # the CLI's choices are the one list
    seq = scheduler_config("global")
    assert (seq.mode, seq.interpolation) == ("sequential", "linear")
    for m in ("global+scheduler", "force-policy"):
        c = scheduler_config(m)
        assert (c.mode, c.interpolation) == ("dtw", "ruckig")
    assert RolloutConfig(method="global").scheduler.mode == "sequential"
    with pytest.raises(ValueError, match="unknown method 'vision'"):
        RolloutConfig(method="vision")
    with pytest.raises(ValueError, match="local_latency_s"):
        RolloutConfig(local_latency_s=-1.0)


def test_run_trial_checks_that_the_method_matches_the_local_policy():
    with pytest.raises(ValueError, match="needs a local force policy"):
        run_trial(None, None, 0, RolloutConfig(method="force-policy"))
    with pytest.raises(ValueError, match="no local policy expected"):
        run_trial(None, None, 0, RolloutConfig(method="global"), local=object())


def test_eval_force_policy_parallel_equals_serial_and_writes_everything(tiny_ckpt, tmp_path,
                                                                         capsys):
    common = ["--task", "flip", "--policy", "scripted-privileged", "--local", str(tiny_ckpt),
              "--trials", "2", "--seed", "20000", *FAST, "--json"]
    code, par = _eval([*common, "--workers", "2", "--out", str(tmp_path / "par")], capsys)
    assert code == 0, par
    code, ser = _eval([*common, "--workers", "1", "--out", str(tmp_path / "ser")], capsys)
    assert code == 0, ser
    for key in ("task", "backend", "method", "trials", "stages", "final", "ci95",
                "pushed_distance_cm", "max_contact_force_n", "faults", "stage_names",
                "local_authority_fraction", "local_labels", "local_train_backend", "command"):
        assert key in par, key
    assert par["task"] == "push-and-flip" and par["method"] == "force-policy"
    assert par["local_labels"] == "adaptive" and par["local_train_backend"] == "pybullet"
    assert set(par["ci95"]) == {"push", "flip"} and par["stage_names"] == ["push", "flip"]
    # injected latencies: the trials do not depend on which process ran them
    for a, b in zip(par["per_trial"], ser["per_trial"], strict=True):
        assert a["seed"] == b["seed"]
        assert a["max_contact_force_n"] == pytest.approx(b["max_contact_force_n"], abs=1e-9)
        assert a["pushed_distance_cm"] == b["pushed_distance_cm"]
    files = par["files"]
    res = json.loads(Path(files["result"]).read_text())
    assert res["name"] == "push-and-flip__pybullet__force-policy__scripted-privileged"
    assert "trace" not in res["per_trial"][0]
    tr = np.load(files["traces"][0])
    assert tr["wrench"].shape[1] == 6 and tr["t"].shape == tr["authority"].shape
    assert np.allclose(np.diff(tr["t"]), 0.02)
    assert Path(files["plot"]).stat().st_size > 1000


@pytest.mark.slow
def test_demos_band_gives_in_band_fractions(tmp_path, capsys):
    from fp_adapter_sims.collect import collect

    demos = tmp_path / "demos"
    collect("push-and-flip", "pybullet", 3, demos, seed=7, image_size=16, progress=False)
    code, res = _eval(["--task", "flip", "--policy", "scripted-privileged", "--method",
                       "global+scheduler", "--trials", "1", "--latency", "0.05",
                       "--max-seconds", "6", "--demos", str(demos), "--out",
                       str(tmp_path / "r"), "--json"], capsys)
    assert code == 0, res
    lo, hi = res["force_band_n"]
    assert 0 < lo < hi < 60
    trial = res["per_trial"][0]
    assert trial["stages"]["push"] == 1.0  # the pusher was in contact: the fraction is defined
    assert trial["in_band_fraction"] is not None and 0.0 < trial["in_band_fraction"] <= 1.0


def test_router_and_gate_are_recorded_and_named(tiny_ckpt, tmp_path, capsys):
    common = ["--task", "flip", "--policy", "scripted-privileged", "--local", str(tiny_ckpt),
              "--trials", "1", "--latency", "0.05", "--max-seconds", "0.6", "--json"]
    code, res = _eval([*common, "--out", str(tmp_path / "d")], capsys)
    assert code == 0, res
    assert (res["router"], res["contact_gate_n"]) == ("contact-gated", 1.0)  # the default
    assert Path(res["files"]["result"]).name == \
        "push-and-flip__pybullet__force-policy__scripted-privileged.json"
    # in free space the gate keeps every force axis off, whatever the untrained mask says
    assert res["local_authority_fraction"] == 0.0 and res["free_space_engagements"] == 0
    assert res["controller_limits"]["source"] == "task:push-and-flip"
    code, res = _eval([*common, "--contact-gate", "2", "--out", str(tmp_path / "g")], capsys)
    assert code == 0 and res["contact_gate_n"] == 2.0
    assert Path(res["files"]["result"]).name.endswith("__gate2N.json")
    code, res = _eval([*common, "--router", "paper", "--max-contact-wrench", "40,40,40,20,20,20",
                       "--out", str(tmp_path / "p")], capsys)
    assert code == 0, res
    assert (res["router"], res["contact_gate_n"]) == ("paper", None)
    assert res["controller_limits"]["source"] == "override"
    assert res["controller_limits"]["max_contact_wrench"] == [40.0] * 3 + [20.0] * 3
    assert Path(res["files"]["result"]).name.endswith("__paper-router__limits-override.json")


def test_wrap_runs_the_local_policy(tiny_ckpt, capsys):
    """wrap is a one-worker eval with eval's options: here the contact gate and a push."""
    code = main(["wrap", "plugins/scripted_global.py", "--task", "flip", "--local",
                 str(tiny_ckpt), "--max-seconds", "0.6", "--latency", "0.05", "--local-latency",
                 "0.005", "--contact-gate", "2", "--push", "0,5,0", "--push-trigger", "time",
                 "--push-delay", "0.1", "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    res = json.loads(out.out)
    assert res["method"] == "force-policy" and res["local"] == str(tiny_ckpt)
    assert res["per_trial"][0]["local"]["calls"] >= 25  # 50 Hz over 0.6 s
    assert (res["router"], res["contact_gate_n"]) == ("contact-gated", 2.0)
    assert res["disturbance"]["force"] == [0.0, 5.0, 0.0]
    assert res["per_trial"][0]["disturbance_window"] == [0.1, 0.6]
    assert "trace" not in res["per_trial"][0], "arrays are dropped when nothing is written"


def test_wrap_video_needs_out_and_eval_takes_the_deadline(tmp_path, capsys):
    assert main(["wrap", "plugins/scripted_global.py", "--video"]) == 2
    assert "--video needs --out DIR" in capsys.readouterr().err
    code, err = _eval(["--task", "flip", "--policy", "tests/bad_plugins/too_slow.py",
                       "--trials", "1", "--deadline", "0.3", "--out", str(tmp_path), "--json"],
                      capsys)
    assert code == 2 and "validation deadline of 0.30 s" in err, err


def test_global_method_runs_sequentially_and_video_is_written(tmp_path, capsys):
    code, res = _eval(["--task", "flip", "--policy", "scripted-privileged", "--method",
                       "global", "--trials", "1", "--latency", "0.05", "--max-seconds", "0.8",
                       "--video", "--out", str(tmp_path), "--json"], capsys)
    assert code == 0, res
    assert res["method"] == "global" and "local_authority_fraction" not in res
    cap = cv2.VideoCapture(res["files"]["videos"][0])
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and n >= 10 and frame.shape[:2] == (240, 320)


@pytest.mark.parametrize(("args", "message"), [
    (["--method", "force-policy"], "method force-policy needs --local"),
    (["--local", "/nonexistent/ck"], "no such checkpoint directory"),
    (["--method", "global", "--executor", "ray"], None),
    (["--method", "global", "--variant", "no-such-variant"], "no-such-variant"),
    (["--method", "global", "--variant", "no-such-variant", "--workers", "2", "--trials", "2"],
     "no-such-variant"),
    (["--method", "global", "--push", "1,2"], None),
    (["--method", "global", "--router", "paper", "--contact-gate", "1"], "no contact gate"),
    (["--method", "global", "--stiffness", "1,2,3"], "stiffness must be 6 finite numbers"),
    (["--method", "global", "--max-contact-wrench", "a,b"], "comma-separated numbers"),
    (["--method", "global", "--max-contact-wrench", "300,50,50,30,30,30", "--max-seconds", "0.1"],
     r"max_contact_wrench \[300.0"),
])
def test_eval_errors_are_one_line_exit_2(args, message, capsys, tmp_path):
    code, err = _eval(["--task", "flip", "--policy", "scripted-privileged", "--trials", "1",
                       "--max-seconds", "0.2", "--out", str(tmp_path), "--json", *args], capsys)
    if "--executor" in args:
        try:
            import ray  # noqa: F401
            pytest.skip("ray is installed")
        except ImportError:
            message = "needs Ray: pip install 'fp-adapter\\[ray\\]'"
    if "--push" in args:
        message = "force"
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert message is not None and __import__("re").search(message, err), err
    assert not list(tmp_path.glob("*.json"))


@pytest.mark.slow
def test_ray_executor_gives_the_local_results(tmp_path, capsys):
    pytest.importorskip("ray")
    common = ["--task", "flip", "--policy", "scripted-privileged", "--method", "global",
              "--trials", "2", "--workers", "2", "--latency", "0.05", "--max-seconds", "1.0",
              "--json"]
    code, a = _eval([*common, "--executor", "ray", "--out", str(tmp_path / "ray")], capsys)
    assert code == 0, a
    code, b = _eval([*common, "--out", str(tmp_path / "local")], capsys)
    assert code == 0, b
    assert a["executor"] == "ray" and [t["seed"] for t in a["per_trial"]] == [20000, 20001]
    for x, y in zip(a["per_trial"], b["per_trial"], strict=True):
        assert x["max_contact_force_n"] == y["max_contact_force_n"]


def test_results_are_named_from_the_file_stem_and_never_overwritten(tmp_path):
    """Two different plug-in files that both call their object `policy` get different result
    names; a second result of the same name is written beside the first, not over it."""
    from fp_adapter.evaluation.eval_runs import REFERENCE_POLICIES, policy_label, write_results

    assert policy_label("/a/pusher_v1.py") == "pusher_v1"
    assert policy_label("/b/pusher_v2.py") == "pusher_v2"
    assert policy_label("/b/two.py", "down") == "two-down"
    assert policy_label(str(REFERENCE_POLICIES["vision-global"])) == "vision-global"
    assert policy_label("vision-global") == "vision-global"

    def res(label: str, phi: str) -> dict:
        trial = {"seed": 20000, "stages": {"push": 0.0, "flip": 0.0}, "success": False,
                 "max_contact_force_n": 1.0, "pushed_distance_cm": 0.0}
        return {"task": "push-and-flip", "backend": "pybullet", "method": "force-policy",
                "variant": "default", "policy": "policy", "policy_label": label,
                "phi_source": phi, "local_phi": "vision-global", "local_labels": "adaptive",
                "privileged": False, "trials": 1, "seed": 20000, "stages": trial["stages"],
                "final": 0.0, "success_rate": 0.0, "max_contact_force_n": 1.0, "faults": 0,
                "wall_s": 1.0, "stage_names": ["push", "flip"],
                "ci95": {"push": [0.0, 1.0], "flip": [0.0, 1.0]}, "local": "ck",
                "local_train_backend": None, "disturbance": None, "pushed_distance_cm": 0.0,
                "pushed_distance_cm_std": 0.0, "pushed_distance_cm_max": 0.0,
                "per_trial": [TrialResult.from_json(trial)]}

    a = write_results(res("pusher_v1", "derived"), tmp_path, command="x", plot=False)
    b = write_results(res("pusher_v2", "pusher_v2"), tmp_path, command="x", plot=False)
    assert Path(a["result"]).name == "push-and-flip__pybullet__force-policy__pusher-v1.json"
    assert Path(b["result"]).name == ("push-and-flip__pybullet__force-policy__pusher-v2__"
                                      "phi-pusher-v2.json"), "the phi it was really fed"
    c = write_results(res("pusher_v1", "derived"), tmp_path, command="y", plot=False)
    assert Path(c["result"]).name.endswith("__pusher-v1__run2.json")
    assert c["renamed_from"] == a["result"]
    assert json.loads(Path(a["result"]).read_text())["command"] == "x", "first one kept"
    d = write_results(res("pusher_v1", "derived"), tmp_path, command="z", plot=False,
                      overwrite=True)
    assert d["result"] == a["result"] and "renamed_from" not in d
    assert json.loads(Path(a["result"]).read_text())["command"] == "z"


def test_eval_json_carries_the_in_rollout_local_latency_and_error_counts(tiny_ckpt, tmp_path,
                                                                         capsys):
    code, res = _eval(["--task", "flip", "--policy", "scripted-privileged", "--local",
                       str(tiny_ckpt), "--trials", "1", "--latency", "0.05", "--local-latency",
                       "0.005", "--max-seconds", "0.6", "--out", str(tmp_path), "--json"], capsys)
    assert code == 0, res
    lat = res["local_latency_ms"]  # the wall time measured, whatever the simulated clock used
    assert lat["calls"] >= 25 and 0 < lat["p50"] <= lat["p95"]
    assert res["local_inference_errors"] == 0 and res["global_inference_failures"] == 0
    assert res["local_fallback_trials"] == 0 and res["seed_warning"] is None
    assert res["phi_source"] == "derived" and res["validation"]["local"]["phi_dim"] == 96


def test_local_phi_names_the_frozen_policy_of_the_checkpoint():
    from fp_adapter.evaluation.run_spec import _phi_name

    assert _phi_name({"source": "derived"}) == "derived"
    assert _phi_name({"policy": "plugins/vision_global.py: vision-global (learned; policy "
                                "'vision-global')"}) == "vision-global"
    served = "ws://127.0.0.1:8000: openpi-127.0.0.1-8000 (openpi server ws://127.0.0.1:8000)"
    assert _phi_name({"policy": served, "source": "policy"}) == "openpi-127.0.0.1-8000"
    ckpt = "lerobot:/r/act/checkpoints/last/pretrained_model: lerobot-act-last (LeRobot ...)"
    assert _phi_name({"policy": ckpt}) == "lerobot-act-last"
