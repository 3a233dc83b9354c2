"""Evaluation report: the paper's CI numbers, result validation, tables and pooling."""

from __future__ import annotations

import json
import math

import pytest

from fp_adapter.evaluation.report import (
    build_report,
    ci95,
    ci95_halfwidth,
    group_results,
    load_results,
    write_report,
)

FLIP_STAGES = ["push", "flip"]
PLUG_STAGES = ["contact", "match", "plug_in"]


def _trials(finals: list[float], stages: list[str], seed0: int = 0, distances=None,
            in_band=None) -> list[dict]:
    """Trials whose earlier stages are complete and whose last stage scores ``finals``."""
    out = []
    for k, f in enumerate(finals):
        tr = {"seed": seed0 + k, "stages": {**dict.fromkeys(stages[:-1], 1.0), stages[-1]: f},
              "success": f == 1.0, "max_contact_force_n": 10.0 + k, "controller_fault": None}
        if distances is not None:
            tr["pushed_distance_cm"] = distances[k]
        if in_band is not None:
            tr["in_band_fraction"] = in_band[k]
        out.append(tr)
    return out


def _result(finals: list[float], task: str = "push-and-flip", method: str = "force-policy",
            policy: str = "vision-global", labels: str | None = "adaptive", seed0: int = 0,
            variant: str = "default", disturbance: dict | None = None, backend: str = "pybullet",
            train_backend: str | None = "pybullet", command: str = "fp-adapter eval",
            distances=None, in_band=None) -> dict:
    stages = FLIP_STAGES if task == "push-and-flip" else PLUG_STAGES
    if task == "push-and-flip" and distances is None:
        distances = [0.0] * len(finals)
    trials = _trials(finals, stages, seed0, distances, in_band)
    means = {s: sum(t["stages"][s] for t in trials) / len(trials) for s in stages}
    r = {"task": task, "backend": backend, "method": method, "policy": policy,
         "privileged": False, "local": None if method != "force-policy" else "ckpt/local",
         "local_labels": labels if method == "force-policy" else None,
         "local_train_backend": train_backend if method == "force-policy" else None,
         "variant": variant, "disturbance": disturbance, "trials": len(trials), "seed": seed0,
         "stage_names": stages, "stages": means, "final": means[stages[-1]],
         "ci95": {s: list(ci95([t["stages"][s] for t in trials])) for s in stages},
         "success_rate": sum(t["success"] for t in trials) / len(trials),
         "max_contact_force_n": max(t["max_contact_force_n"] for t in trials), "faults": 0,
         "command": command, "wall_s": 12.0, "per_trial": trials}
    if task == "push-and-flip":
        r.update(pushed_distance_cm=sum(distances) / len(distances), pushed_distance_cm_std=0.0,
                 pushed_distance_cm_max=max(distances))
    return r


def _section(md: str, title: str) -> str:
    """Text of the ``## title`` section (up to the next ``## ``)."""
    start = md.index(f"## {title}")
    end = md.find("\n## ", start + 3)
    return md[start:] if end < 0 else md[start:end]


def _row(section: str, *first_cells: str) -> list[str]:
    """Cells of the table row whose leading cells are ``first_cells``."""
    prefix = "| " + " | ".join(first_cells) + " |"
    lines = [ln for ln in section.splitlines() if ln.startswith(prefix)]
    assert len(lines) == 1, f"{prefix!r} in:\n{section}"
    return [c.strip() for c in lines[0].strip("|").split(" | ")]


# ---------------------------------------------------------------------------------------------
# ci95 against the paper's supplementary table
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("scores", "half_pct"), [
    ([1.0] * 18 + [0.5] * 2, 7.2),             # Force Policy, flip: 95.0 +- 7.2 (20 trials)
    ([1.0] * 8 + [0.0] * 2, 30.2),             # RISE-2, scrape easy: 80.0 +- 30.2
    ([1.0] + [0.0] * 9, 22.6),                 # RISE-2, scrape hard: 10.0 +- 22.6
    ([1.0] * 7 + [0.0] * 3, 34.6),             # pi_0.5, scrape easy: 70.0 +- 34.6
    ([1.0] * 4 + [0.0] * 6, 36.9),             # FoAR, scrape easy: 40.0 +- 36.9
    ([1.0] * 5 + [0.0] * 5, 37.7),             # TA-VLA, scrape easy: 50.0 +- 37.7
    ([0.5] + [0.0] * 9, 11.3),                 # RDP, charger: 5.0 +- 11.3 (one half credit)
    ([1.0] * 4 + [0.5] * 5 + [0.0], 24.1),     # Force Policy, charger: 65.0 +- 24.1
])
def test_ci95_reproduces_the_papers_intervals(scores, half_pct):
    assert round(100 * ci95_halfwidth(scores), 1) == half_pct
    m = sum(scores) / len(scores)
    lo, hi = ci95(scores)
    assert lo == pytest.approx(max(0.0, m - half_pct / 100), abs=6e-4)
    assert hi == pytest.approx(min(1.0, m + half_pct / 100), abs=6e-4)


def test_ci95_clips_to_the_unit_interval():
    assert ci95([1.0] * 18 + [0.5] * 2) == (pytest.approx(0.95 - 0.0720, abs=1e-4), 1.0)
    assert ci95([1.0] + [0.0] * 9)[0] == 0.0


def test_ci95_degenerate_cases():
    assert ci95([1.0] * 10) == (1.0, 1.0)
    assert ci95([0.5, 0.5]) == (0.5, 0.5)
    assert ci95_halfwidth([0.0] * 5) == 0.0
    assert ci95([0.7]) == (0.0, 1.0)  # one trial: no spread estimate, the whole range
    assert math.isnan(ci95_halfwidth([0.7]))
    with pytest.raises(ValueError, match="at least one"):
        ci95([])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ci95([1.5, 0.0])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ci95([float("nan"), 0.0])


# ---------------------------------------------------------------------------------------------
# load_results
# ---------------------------------------------------------------------------------------------
def _write(d, name: str, obj) -> None:
    (d / name).write_text(obj if isinstance(obj, str) else json.dumps(obj))


def test_load_results_reads_valid_files_in_name_order(tmp_path):
    _write(tmp_path, "b.json", _result([1.0, 0.5]))
    _write(tmp_path, "a.json", _result([1.0], task="plug"))
    _write(tmp_path, ".hidden.json", "not json")
    (tmp_path / "traces").mkdir()
    res = load_results(tmp_path)
    assert [r["task"] for r in res] == ["plug", "push-and-flip"]
    assert res[0]["_source"].endswith("a.json")
    assert load_results(tmp_path / "traces") == []
    with pytest.raises(FileNotFoundError):
        load_results(tmp_path / "missing")


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda r: r.pop("command"), r"bad\.json: command: missing"),
    (lambda r: r.update(trials="ten"), r"bad\.json: trials: must be int"),
    (lambda r: r.update(privileged=1), r"bad\.json: privileged: must be bool"),
    (lambda r: r.update(method="rdp"), r"bad\.json: method: 'rdp' is not one of"),
    (lambda r: r.update(final=float("inf")), r"bad\.json: final: must be number"),
    (lambda r: r["stages"].update(flip=1.2), r"bad\.json: stages\.flip: must be a score"),
    (lambda r: r.update(trials=3), r"bad\.json: per_trial: 2 entries but trials = 3"),
    (lambda r: r["per_trial"][1]["stages"].pop("flip"), r"bad\.json: per_trial\[1\]\.stages"),
    (lambda r: r["per_trial"][0].pop("pushed_distance_cm"),
     r"bad\.json: per_trial\[0\]\.pushed_distance_cm: missing"),
    (lambda r: r["per_trial"][0].update(success="yes"),
     r"bad\.json: per_trial\[0\]\.success: must be bool"),
    (lambda r: r.pop("pushed_distance_cm_max"), r"bad\.json: pushed_distance_cm_max: missing"),
    (lambda r: r.update(disturbance={"force": [1, 2], "duration_s": 1, "link": "tool",
                                     "trigger": "contact", "delay_s": 0}),
     r"bad\.json: disturbance\.force: must be \[fx, fy, fz\]"),
    (lambda r: r.update(disturbance={"force": [1, 2, 3]}),
     r"bad\.json: disturbance\.duration_s: missing"),
    (lambda r: r["ci95"].pop("push"), r"bad\.json: ci95: stages"),
])
def test_load_results_names_the_file_and_the_field(tmp_path, mutate, message):
    r = _result([1.0, 0.5])
    mutate(r)
    _write(tmp_path, "bad.json", r)
    with pytest.raises(ValueError, match=message):
        load_results(tmp_path)


def test_load_results_rejects_unreadable_json(tmp_path):
    _write(tmp_path, "broken.json", '{"task": ')
    with pytest.raises(ValueError, match=r"broken\.json: <file>: not readable JSON"):
        load_results(tmp_path)
    _write(tmp_path, "broken.json", "[1, 2]")
    with pytest.raises(ValueError, match=r"broken\.json: <file>: must hold a JSON object"):
        load_results(tmp_path)


# ---------------------------------------------------------------------------------------------
# build_report
# ---------------------------------------------------------------------------------------------
PUSH = {"force": [0.0, 20.0, 0.0], "duration_s": 0.5, "link": "tcp", "trigger": "contact",
        "delay_s": 1.0}


@pytest.fixture
def results() -> list[dict]:
    """R1+R2: one Force Policy configuration in two runs (18 full + 2 half flips when pooled)."""
    return [
        {**_result([1.0] * 9 + [0.5], seed0=0, command="fp-adapter eval --seed 0 | tee a",
                   distances=[0.0] * 9 + [1.0], in_band=[0.8] * 10), "force_band_n": [5.0, 20.0]},
        _result([1.0] * 9 + [0.5], seed0=10, command="fp-adapter eval --seed 10",
                distances=[0.0] * 9 + [3.0], in_band=[0.6] * 10),
        _result([1.0, 0.5, 0.0, 0.5], method="global", command="eval global"),       # R3
        _result([1.0, 1.0, 0.5, 0.5], method="global+scheduler", command="eval sched"),  # R4
        _result([1.0, 0.0, 0.0, 0.0], labels="wrench", command="eval wrench"),       # R5
        _result([1.0, 0.5], disturbance=PUSH, command="eval disturbed"),             # R6
        _result([1.0, 1.0, 1.0, 1.0, 0.5], variant="cylinder", command="eval cyl"),  # R7
        _result([0.5, 0.0], train_backend="sapien", command="eval sim2sim"),         # R8
        _result([1.0, 0.5], task="plug", command="eval plug"),                       # R9
    ]


def test_group_results_pools_per_trial_lists(results):
    groups = group_results(results)
    g = groups[0]
    assert g.runs == [1, 2] and g.n == 20
    assert g.mean() == pytest.approx(0.95) and g.mean("push") == 1.0
    assert g.successes == 18
    assert g.distance_cm() == (pytest.approx(0.2), pytest.approx(0.6959, abs=1e-4), 3.0)
    assert g.in_band() == pytest.approx(0.7)
    assert len(groups) == len(results) - 1


def test_report_sections_present(results):
    md = build_report(results)
    titles = [ln[3:] for ln in md.splitlines() if ln.startswith("## ")]
    assert titles == [
        "Stage-wise success (Table II)", "Final-stage success with 95% CI",
        "Force regulation on Push and Flip", "Scheduler for vision-only policies (Push and Flip)",
        "IF-recovery ablation (label methods)", "Contact robustness under disturbances",
        "Generalisation to unseen objects (Push and Flip)",
        "Cross-simulator transfer of the local policy", "Run index"]


def test_table_ii_cells_and_filters(results):
    sec = _section(build_report(results), "Stage-wise success (Table II)")
    head = next(ln for ln in sec.splitlines() if ln.startswith("| Method"))
    assert "Push and Flip: push | Push and Flip: flip | Plug in EV Charger: contact" in head
    assert _row(sec, "Force Policy", "vision-global", "pybullet")[3:] == [
        "100.0%", "95.0%", "100.0%", "100.0%", "75.0%", "R1, R2, R9"]
    assert _row(sec, "Force Policy (wrench labels)", "vision-global", "pybullet")[3:6] == [
        "100.0%", "25.0%", "–"]
    assert _row(sec, "Global (sequential)", "vision-global", "pybullet")[4] == "50.0%"
    # Disturbed, variant and cross-simulator runs are not in Table II.
    for rid in ("R6", "R7", "R8"):
        assert rid not in sec.split("<details>")[0]


def test_final_stage_ci_uses_the_pooled_trials(results):
    sec = _section(build_report(results), "Final-stage success with 95% CI")
    row = _row(sec, "Force Policy", "vision-global", "pybullet")
    assert row[3] == "95.0 ± 7.2 (n=20)"
    assert row[4] == "75.0 ± 317.7 (n=2)"  # n = 2: t_{1} = 12.7, unclipped half-width
    assert "<code>fp-adapter eval --seed 0 | tee a</code>" in sec
    assert "| R1, R2, R9 |" in sec


def test_force_regulation_scheduler_and_ablation_tables(results):
    md = build_report(results)
    fr = _row(_section(md, "Force regulation"), "Force Policy", "vision-global", "pybullet")
    assert fr[3:] == ["20", "0.20", "0.70", "3.00", "19.0", "70.0", "5.0–20.0", "R1, R2"]
    sch = _section(md, "Scheduler for vision-only policies")
    assert _row(sch, "vision-global", "pybullet", "")[3:5] == ["100.0%", "50.0%"]
    assert _row(sch, "vision-global", "pybullet", "✓")[3:5] == ["100.0%", "75.0%"]
    ab = _section(md, "IF-recovery ablation")
    assert _row(ab, "vision-global", "pybullet", "adaptive")[3] == "95.0 ± 7.2 (n=20)"
    assert _row(ab, "vision-global", "pybullet", "wrench")[3:5] == ["25.0 ± 79.6 (n=4)", "–"]


def test_robustness_generalisation_and_cross_sim_tables(results):
    md = build_report(results)
    rob = _row(_section(md, "Contact robustness"), "Push and Flip", "Force Policy",
               "vision-global", "pybullet", "default")
    assert rob[5] == "20.0 N [0, 20, 0] on tcp, 0.5 s, contact +1 s"
    assert rob[6:] == ["75.0 ± 317.7 (n=2)", "95.0 ± 7.2 (n=20)", "11.0", "19.0", "–", "70.0",
                       "R1, R2, R6"]
    gen = _section(md, "Generalisation to unseen objects (Push and Flip)")
    assert "| Method | Policy | Backend | default | cylinder | Runs |" in gen
    assert _row(gen, "Force Policy", "vision-global", "pybullet")[3:] == [
        "18/20", "4/5", "R1, R2, R7"]
    assert _row(gen, "Global (sequential)", "vision-global", "pybullet")[3:5] == ["1/4", "–"]
    xs = _section(md, "Cross-simulator transfer")
    assert _row(xs, "sapien → pybullet", "Force Policy", "vision-global")[3] == "25.0 ± 317.7 (n=2)"
    assert _row(xs, "pybullet → pybullet", "Force Policy", "vision-global")[3] == (
        "95.0 ± 7.2 (n=20)")


def test_tables_without_data_are_skipped():
    md = build_report([_result([1.0, 0.5], task="plug")])
    titles = [ln[3:] for ln in md.splitlines() if ln.startswith("## ")]
    assert titles == ["Stage-wise success (Table II)", "Final-stage success with 95% CI",
                      "Run index"]
    with pytest.raises(ValueError, match="no results"):
        build_report([])


def test_single_trial_has_no_half_width():
    md = build_report([_result([0.5], task="plug")])
    assert _row(_section(md, "Final-stage"), "Force Policy", "vision-global",
                "pybullet")[3] == "50.0 ± – (n=1)"


def test_notes_flag_repeated_seeds_and_inconsistent_summaries():
    a = _result([1.0, 1.0], command="first")
    b = _result([1.0, 0.0], command="rerun")  # same seeds 0, 1
    b["stages"]["flip"] = 0.9
    hidden = _result([1.0], variant="large", train_backend="sapien")  # no table applies
    md = build_report([a, b, hidden])
    notes = _section(md, "Notes")
    assert "Runs in no table (no applicable section): R3." in notes
    assert "R1, R2 pool repeated seeds [0, 1]" in notes
    assert "R2: summary disagrees with its trials (flip stored 0.9 vs per_trial 0.5000)" in notes


def test_new_result_keys_name_rows_and_flag_dishonest_runs():
    """A user's plug-in file is named by its stem (policy_label) and grouped by the phi it was
    really fed; trials scored as failures of the method, local errors, stopped trials and seed
    overlaps are noted."""
    a = _result([0.0, 0.0], policy="policy", seed0=20000)
    a.update(policy_label="my_pusher", phi_source="derived", local_inference_errors=280,
             policy_stops=1, seed_warning="evaluation seeds overlap training layouts: 3")
    a["per_trial"][0]["local_fallback"] = "the local policy produced no valid output"
    b = _result([1.0], policy="policy", seed0=20000)
    b.update(policy_label="other_file", phi_source="derived")
    groups = group_results([a, b])
    assert [g.policy for g in groups] == ["my_pusher", "other_file"]
    assert [g.phi for g in groups] == ["derived", "derived"]
    notes = _section(build_report([a, b]), "Notes")
    assert ("R1: 1 trial(s) whose local policy never produced a valid output, scored as failures "
            "of force-policy.") in notes
    assert "R1: 280 local inference error(s)." in notes
    assert "R1: 1 trial(s) stopped by a failing policy." in notes
    assert "R1: evaluation seeds overlap training layouts: 3." in notes
    assert "R2:" not in notes


def test_runs_of_one_task_must_share_stage_names():
    a, b = _result([1.0]), _result([1.0], method="global")
    b["stage_names"] = ["flip", "push"]
    with pytest.raises(ValueError, match=r"result 2: stage_names: .* of run R1"):
        build_report([a, b])


def test_write_report_is_atomic_and_matches_build_report(tmp_path, results):
    for i, r in enumerate(results):
        _write(tmp_path, f"run_{i}.json", r)
    out = write_report(tmp_path, tmp_path / "report.md")
    assert out == tmp_path / "report.md"
    assert out.read_text(encoding="utf-8") == build_report(load_results(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no result files"):
        write_report(empty, tmp_path / "r2.md")
    assert not (tmp_path / "r2.md").exists()


def test_the_zero_force_ablation_is_its_own_row():
    """A run with --option zero_force=true (``policy_options``) never pools with the plain run of
    the same policy; other options (a checkpoint) do not split rows."""
    plain = _result([1.0, 0.0], method="global", policy="foar-global", seed0=20000)
    plain["policy_options"] = {"checkpoint": "CK"}
    ablated = _result([1.0, 1.0], method="global", policy="foar-global", seed0=20000)
    ablated["policy_options"] = {"checkpoint": "CK", "zero_force": "true"}
    other = _result([0.0, 0.0], method="global", policy="foar-global", seed0=20002)
    groups = group_results([plain, ablated, other])
    assert [(g.policy, g.n) for g in groups] == [("foar-global", 4),
                                                 ("foar-global (zero force)", 2)]
    assert "| foar-global (zero force) |" in build_report([plain, ablated])


def test_global_motion_runs_are_pooled_and_titled_apart_from_the_default_router():
    """The router ``global-motion`` shares the default router's contact gate: its runs still get
    rows of their own (docs/results/v7/global-motion-validation)."""
    from pathlib import Path

    d = Path(__file__).resolve().parents[1] / "docs" / "results" / "v7" / "global-motion-validation"
    groups = group_results(load_results(d))
    fp = [g for g in groups if g.method == "force-policy"]
    assert sorted(g.global_motion for g in fp) == [False] * 4 + [True] * 4
    assert {g.gate_n for g in fp} == {1.0}
    text = build_report(load_results(d))
    assert text.count("(contact gate 1 N) (global motion) |") >= 2
