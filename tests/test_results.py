"""Typed results (fp_adapter.evaluation.results) and the run spec (fp_adapter.evaluation.run_spec):
every shipped result loads and writes back its own keys, the shipped reports regenerate byte for byte,
and bad input is an error naming the field or option."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from fp_adapter.cli import main
from fp_adapter.evaluation.results import EvalResult, TrialResult
from fp_adapter.evaluation.run_spec import RunSpec

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
SHIPPED = sorted(RESULTS.glob("**/*.json"))
#: Keys a result written before they existed gains on loading, with their documented default.
LATER_KEYS = {"router": None, "contact_gate_n": None, "local_phi": None, "seed_warning": None}
LATER_TRIAL_KEYS = {"stop_reason": None}


def test_there_are_shipped_results():
    assert len(SHIPPED) >= 40


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(RESULTS)))
def test_shipped_results_round_trip_through_the_typed_result(path):
    d = json.loads(path.read_text())
    out = EvalResult.from_json(d, str(path)).to_json()
    assert {k: out[k] for k in d if k != "per_trial"} == {k: v for k, v in d.items()
                                                          if k != "per_trial"}
    assert {k: out[k] for k in set(out) - set(d)} == {k: LATER_KEYS[k]
                                                     for k in set(out) - set(d)}
    for a, b in zip(d["per_trial"], out["per_trial"], strict=True):
        assert {k: b[k] for k in a} == a
        assert {k: b[k] for k in set(b) - set(a)} == {k: LATER_TRIAL_KEYS[k]
                                                     for k in set(b) - set(a)}


def test_newest_results_round_trip_exactly():
    newest = [p for p in SHIPPED if "policy_stops" in json.loads(p.read_text())]
    assert newest
    for p in newest:
        d = json.loads(p.read_text())
        assert EvalResult.from_json(d, str(p)).to_json() == d


def test_three_state_keys_keep_their_state():
    base = {"seed": 1, "stages": {"push": 1.0}, "success": True, "max_contact_force_n": 3.0}
    assert "in_band_fraction" not in TrialResult.from_json(base).to_json()
    assert TrialResult.from_json({**base, "in_band_fraction": None}).to_json()[
        "in_band_fraction"] is None
    assert "disturbance_window" not in TrialResult.from_json(base).to_json()
    t = TrialResult.from_json({**base, "disturbance_window": None, "max_tilt_deg": 4.0})
    assert t.metrics == {"max_tilt_deg": 4.0} and t.to_json()["disturbance_window"] is None


def test_bad_fields_are_named():
    base = {"seed": 1, "stages": {"push": 1.0}, "success": True, "max_contact_force_n": 3.0}
    with pytest.raises(ValueError, match=r"f\.json: per_trial\[2\]\.note: unknown field"):
        TrialResult.from_json({**base, "note": "x"}, "f.json", "per_trial[2].")
    with pytest.raises(ValueError, match=r"r: seed: must be int, got 1.5"):
        TrialResult.from_json({**base, "seed": 1.5}, "r")
    with pytest.raises(ValueError, match=r"r: success: missing"):
        TrialResult.from_json({k: v for k, v in base.items() if k != "success"}, "r")


REPORTS = sorted(str(p.parent.relative_to(RESULTS)) for p in RESULTS.glob("**/report.md"))


@pytest.mark.parametrize("sub", REPORTS)
def test_report_regenerates_the_shipped_report_byte_for_byte(sub, tmp_path, capsys):
    """`fp-adapter report docs/results[/vN] --out F --no-plots` gives every shipped report.md."""
    out = tmp_path / "report.md"
    assert main(["report", str(RESULTS / sub), "--out", str(out), "--no-plots"]) == 0
    capsys.readouterr()
    assert out.read_bytes() == (RESULTS / sub / "report.md").read_bytes()


def test_run_spec_resolves_the_method_and_names_bad_options(tmp_path):
    assert RunSpec(policy="p").method == "global+scheduler"
    assert RunSpec(policy="p", local=str(tmp_path)).method == "force-policy"
    cases = [({}, "give a policy FILE"),
             ({"method": "rdp"}, "unknown method 'rdp'"),
             ({"method": "force-policy"}, "method force-policy needs --local CKPT"),
             ({"method": "global", "local": str(tmp_path)}, "--local is only used by"),
             ({"deadline_s": 0.0}, "--deadline must be a finite number > 0 s"),
             ({"latency_s": float("nan")}, "--latency must be a finite number >= 0 s"),
             ({"image_size": 8}, "--image-size must be 16..1024 px"),
             ({"executor": "dask"}, "unknown executor 'dask'"),
             ({"trials": 0}, "trials, workers and threads must be >= 1"),
             ({"router": "paper", "contact_gate_n": 2.0}, "no contact gate"),
             ({"disturbance": {"force": [1, 2], "duration_s": 0.5}}, "force must be 3 finite"),
             ({"controller_limits": {"stifness": [1] * 6}}, "unknown field"),
             ({"local": str(tmp_path / "nope")}, "no such checkpoint directory")]
    for kw, message in cases:
        kw = {"policy": "p", **kw} if kw else {}
        with pytest.raises((ValueError, FileNotFoundError), match=message):
            RunSpec(**kw)
    spec = RunSpec(policy="p", deadline_s=0.3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.deadline_s = 2.0  # type: ignore[misc]
