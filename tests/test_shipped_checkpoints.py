"""Each shipped checkpoint pair reaches its documented closed-loop success on the first held-out
seeds (slow: a few trials per task).

The pair of a task is ``plugins/checkpoints/vision_global_<task>`` (the learned vision-only
global policy, picked by ``--policy vision-global``) and ``plugins/checkpoints/local_force_<task>``;
the documented figure is the 20-trial force-policy row in ``docs/results`` (the command of every
row is in ``docs/evaluation.md``). Trials are seeded and the latencies injected, so a rerun
reproduces the documented outcome of each seed on the machine that produced it; one trial of
slack covers floating-point differences between machines.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = ROOT / "plugins" / "checkpoints"
RESULTS = ROOT / "docs" / "results"
SEEDS = 4  # the first held-out layouts, 20000-20003
#: task -> the documented force-policy row (20 trials from seed 20000)
DOCUMENTED = {
    "push-and-flip": "v2/push-and-flip__pybullet__force-policy__vision-global__phi-vision-global",
    "plug": "v6/plug__pybullet__force-policy__vision-global__phi-vision-global",
    "scrape-easy": "v6/scrape-easy__pybullet__force-policy__vision-global__phi-vision-global",
    "scrape-hard": "v4/scrape-hard__pybullet__force-policy__vision-global__phi-vision-global",
}


def _documented(task: str) -> dict:
    path = RESULTS / f"{DOCUMENTED[task]}.json"
    if not path.is_file():
        pytest.skip(f"{path.relative_to(ROOT)}: no documented row for {task}")
    return json.loads(path.read_text())


def test_every_shipped_local_policy_has_its_global_policy_and_a_documented_row():
    shipped = sorted(p.name.removeprefix("local_force_") for p in CHECKPOINTS.glob("local_force_*"))
    assert shipped, "no local force policy shipped"
    for task in shipped:
        assert (CHECKPOINTS / f"vision_global_{task}" / "config.json").is_file(), task
        conf = json.loads((CHECKPOINTS / f"local_force_{task}" / "config.json").read_text())
        assert conf["phi"]["source"] == "policy", f"{task}: trained on a derived phi"
        assert task in DOCUMENTED and (RESULTS / f"{DOCUMENTED[task]}.json").is_file(), task


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(DOCUMENTED))
def test_shipped_pair_reaches_its_documented_success(task):
    from fp_adapter.evaluation.eval_runs import EvalSpec, run_eval

    local = CHECKPOINTS / f"local_force_{task}"
    if not local.is_dir():
        pytest.skip(f"no shipped local force policy for {task}")
    doc = _documented(task)
    final = doc["stage_names"][-1]
    seeds = range(doc["seed"], doc["seed"] + SEEDS)
    by_seed = {tr["seed"]: tr["stages"][final] for tr in doc["per_trial"]}
    expected = sum(by_seed[s] for s in seeds)
    res = run_eval(EvalSpec(task=task, policy="vision-global", local=str(local), trials=SEEDS,
                            seed=doc["seed"], workers=2, latency_s=doc["latency"],
                            local_latency_s=0.005))
    got = sum(tr.stages[final] for tr in res["per_trial"])
    assert got >= expected - 1.0, (task, got, expected)
    # A controller fault is a safety stop: no more of them than the documented row has there.
    faulted = {tr["seed"] for tr in doc["per_trial"] if tr["controller_fault"]}
    assert sum(bool(tr.controller_fault) for tr in res["per_trial"]) <= len(faulted & set(seeds))
    assert res["free_space_engagements"] == 0
    assert res["local_authority_fraction"] > 0.0


#: shipped force-aware baseline checkpoint -> the documented 20-trial row it produced
BASELINE_ROWS = {
    "vision_force_global_push-and-flip": "v5/push-and-flip__pybullet__global__vision-force-global",
    "foar_global_push-and-flip": "v5/push-and-flip__pybullet__global__foar-global",
    "vision_force_global_plug": "v6/plug__pybullet__global__vision-force-global",
    "foar_global_plug": "v6/plug__pybullet__global__foar-global",
    "vision_force_global_scrape-easy": "v5/scrape-easy__pybullet__global__vision-force-global",
    "foar_global_scrape-easy": "v5/scrape-easy__pybullet__global__foar-global",
}


@pytest.mark.parametrize("name", sorted(BASELINE_ROWS))
def test_shipped_baselines_load_from_the_plugin_and_have_their_documented_row(name):
    """Each shipped force-aware baseline is what `--policy vision-force-global|foar-global
    --task T` finds with no option, loads (and with zero force), was trained on demonstration
    seeds only, and has the documented row that it produced."""
    from fp_adapter.data.seeds import VALIDATION_SEEDS
    from fp_adapter.learning.force_global_policy import (
        ForceGlobalPolicy,
        checkpoint_for,
        load_global_checkpoint,
    )
    from fp_adapter_plugins import foar_global, vision_force_global

    prefix, task = name.rsplit("_", 1)
    module = {"vision_force_global": vision_force_global, "foar_global": foar_global}[prefix]
    kind = {"vision_force_global": "vision-force", "foar_global": "foar"}[prefix]
    path = checkpoint_for(task, {}, prefix, module.ENV_CHECKPOINT, module.SHIPPED)
    assert path == CHECKPOINTS / name
    for zero in (False, True):
        assert isinstance(load_global_checkpoint(path, zero_force=zero), ForceGlobalPolicy)
    conf = json.loads((path / "config.json").read_text())
    assert conf["training"]["force_kind"] == kind
    assert max(conf["training"]["demo_seeds"]) < VALIDATION_SEEDS.start
    row = json.loads((RESULTS / f"{BASELINE_ROWS[name]}.json").read_text())
    assert row["task"] == task and row["trials"] == 20 and row["seed"] == 20000
    assert row["policy"] == prefix.replace("_", "-")
