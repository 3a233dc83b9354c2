"""examples/lerobot_act/run.py end to end at toy size (4 demos, 50 ACT steps, one trial per row):
collect, export, LeRobot's own ACT training in LeRobot's environment, serve, wrap alone, a local
policy on ACT's φ, wrap with it. Slow (about 6 min) and only where LeRobot's environment exists
(the script creates it: ``python examples/lerobot_act/run.py`` once, or FP_LEROBOT_ENV)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "lerobot_act" / "run.py"
_spec = importlib.util.spec_from_file_location("lerobot_act_example", SCRIPT)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)

pytestmark = pytest.mark.slow


@pytest.mark.skipif(not (example.DEFAULT_ENV / ".fp-adapter-ready").is_file(),
                    reason=f"no LeRobot environment at {example.DEFAULT_ENV} (the example "
                           f"creates it; FP_LEROBOT_ENV names another)")
def test_lerobot_act_example_runs_every_step_and_reports_both_rows(tmp_path):
    work = tmp_path / "act"
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--work", str(work),
         "--episodes", "4", "--act-steps", "50", "--trials", "1", "--local-epochs", "1",
         "--json"], capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout)  # stdout holds the JSON object only
    assert summary == json.loads((work / "summary.json").read_text())
    assert (work / "lerobot" / "meta" / "info.json").is_file()  # LeRobot's own layout
    assert (Path(summary["act"]["checkpoint"]) / "model.safetensors").is_file()
    act, both = summary["rows"]["act"], summary["rows"]["act+local"]
    assert act["method"] == "global+scheduler" and both["method"] == "force-policy"
    for row in (act, both):
        assert row["trials"] == 1 and row["seed"] == 20000 and set(row["stages"]) == {"push",
                                                                                       "flip"}
        assert np.isfinite(row["max_contact_force_n"]) and row["global_inference_failures"] == 0
    # the local policy was trained on ACT's own φ (the decoder output), served over the socket
    cfg = json.loads((work / "local_force_act" / "config.json").read_text())
    assert cfg["phi"]["source"] == "policy" and cfg["phi"]["dim"] == 256, cfg["phi"]
