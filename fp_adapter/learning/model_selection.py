"""Closed-loop model selection: choose a training run's checkpoint by its success in simulation.

Validation losses do not predict closed-loop success (the 10-epoch flip policy had the better
validation metrics and flipped 37.5%, the 6-epoch one 70%), so ``fp-adapter train`` and
``fp-adapter train-global`` can choose their checkpoint by running it (``--select-every K``):

* **Candidates**: every ``K`` epochs, and after the last epoch whatever ``K`` is, the trainer writes
  a complete, loadable checkpoint of the weights *at that epoch* to ``OUT/candidates/epoch_NNN/``
  (:func:`candidate_epochs`, :func:`candidate_dir`; the usual atomic checkpoint writers).
* **Evaluation** (:func:`select_checkpoint`): each candidate runs ``trials`` closed-loop trials of
  the demonstrations' task (:func:`fp_adapter.evaluation.eval_runs.run_eval`, ``workers`` processes) on
  the validation layouts ``seed .. seed + trials - 1``, which must lie in
  :data:`~fp_adapter.data.seeds.VALIDATION_SEEDS` and miss every seed the demonstrations record
  (:func:`check_seed_range`): selection never sees a test layout (>= 20000) nor a trained one. A
  local policy (``train``) runs as method ``force-policy`` with a global policy: the plug-in whose
  phi it was trained on (``--global-policy``; no other one can feed it), else ``--select-policy``,
  by default ``scripted-privileged`` (any task, fast, reaches contact: the local policy is what
  differs);
  a global policy (``train-global``) runs ``plugins/vision_global.py`` with
  ``checkpoint=<candidate>``, method ``global`` (or ``global+scheduler``). The latencies are
  injected (0.1 s global, 0.005 s local by default, as the evaluations in ``docs/evaluation.md``),
  so the outcome does not depend on the machine or on the number of workers.
* **Rule** (:func:`score`): the highest final-stage success rate; ties go to the higher mean number
  of stages reached per trial (the trial's stage values summed, half credit counting half: a
  global policy alone fails the last stage, so it is ranked by how far it gets), then to the later
  epoch.
* **Result**: the chosen candidate's weights and config become the checkpoint in ``OUT`` (weights
  first, then the config, each atomically, as the checkpoint writers do); its config gains a
  ``selection`` record (:func:`select_checkpoint`: the rule, the seeds, method, policy,
  latencies, workers and every candidate's result) and a fresh ``checkpoint_sha256``, so it loads
  with the normal loader. ``OUT/selection.json`` holds the same record. The candidates stay.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fp_adapter.atomic_io import atomic_write
from fp_adapter.data.seeds import TEST_SEED_START, VALIDATION_SEEDS, overlap
from fp_adapter.learning.local_checkpoint import (
    CONFIG_FILE,
    HASH_FIELD,
    checkpoint_digest,
    config_bytes,
)
from fp_adapter.methods import GLOBAL_RUN_METHODS

__all__ = [
    "CANDIDATES_DIR",
    "SELECTION_FILE",
    "RULE",
    "KINDS",
    "DEFAULT_LOCAL_POLICY",
    "SelectionSpec",
    "candidate_epochs",
    "candidate_dir",
    "check_seed_range",
    "check_no_candidates",
    "check_resumed_candidates",
    "demo_task",
    "local_selection_policy",
    "prepare",
    "candidate_entry",
    "score",
    "choose",
    "select_checkpoint",
    "install_candidate",
    "summary",
]

CANDIDATES_DIR = "candidates"
SELECTION_FILE = "selection.json"
KINDS = ("local", "global")
#: The global policy a local policy trained on derived phi is selected with.
DEFAULT_LOCAL_POLICY = "scripted-privileged"
RULE = ("highest final-stage success rate on the validation seeds; ties: the higher mean number "
        "of stages reached per trial (stage values summed, half credit counting half), then the "
        "later epoch")


@dataclass(frozen=True)
class SelectionSpec:
    """How candidates are evaluated. ``kind``: ``"local"`` (local force policy, method
    ``force-policy``) or ``"global"`` (vision global policy, ``method`` ``global`` or
    ``global+scheduler``); ``every``: epochs between candidates (>= 1); ``trials`` per candidate
    on layout seeds ``seed .. seed + trials - 1``; ``workers`` processes; ``latency_s`` /
    ``local_latency_s``: injected global / local inference latency (s; None: measured, which
    makes results machine-dependent); ``backend``; ``max_seconds``: cap on simulated seconds per
    trial (None: the task's duration); ``policy`` / ``options``: the global policy of a local
    selection and its factory options (a global selection always runs the vision plug-in with
    ``checkpoint=<candidate>``; ``options`` are added to that)."""

    kind: str
    every: int
    trials: int = 10
    seed: int = VALIDATION_SEEDS.start
    workers: int = 2
    latency_s: float | None = 0.1
    local_latency_s: float | None = 0.005
    backend: str = "pybullet"
    max_seconds: float | None = None
    method: str | None = None
    policy: str | None = None
    options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"selection kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("every", "trials", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--select-{name} must be an int >= 1, got {v!r}")
        for name in ("latency_s", "local_latency_s"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise ValueError(f"selection {name} must be >= 0 s or None, got {v!r}")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"--select-max-seconds must be > 0, got {self.max_seconds!r}")
        want = ("force-policy",) if self.kind == "local" else GLOBAL_RUN_METHODS
        if self.method is not None and self.method not in want:
            raise ValueError(f"--select-method {self.method!r}: a {self.kind} policy is selected "
                             f"with method {' or '.join(want)}")
        if self.kind == "local" and not self.policy:
            raise ValueError("a local-policy selection needs its global policy (--select-policy)")

    @property
    def eval_method(self) -> str:
        """The evaluation method: ``force-policy`` (local) or ``method`` (default ``global``)."""
        return "force-policy" if self.kind == "local" else (self.method or "global")

    @property
    def eval_policy(self) -> str:
        """The ``EvalSpec.policy`` of every candidate (a global selection: the reference plug-in
        ``vision-global``, ``plugins/vision_global.py``)."""
        return str(self.policy) if self.kind == "local" else "vision-global"

    def seeds(self) -> range:
        """The validation layout seeds every candidate runs."""
        return range(self.seed, self.seed + self.trials)


# -- candidates ---------------------------------------------------------------------------------
def candidate_epochs(epochs: int, every: int) -> list[int]:
    """The (1-based) epochs after which a candidate is written: every ``every``-th and the last
    (so that the checkpoint training would end with is always among them)."""
    if every < 1 or epochs < 1:
        raise ValueError(f"epochs and every must be >= 1, got {epochs}, {every}")
    return sorted({e for e in range(every, epochs + 1, every)} | {epochs})


def candidate_dir(out_dir: str | os.PathLike, epoch: int) -> Path:
    """``OUT/candidates/epoch_NNN``: the candidate checkpoint of ``epoch`` (1-based)."""
    return Path(out_dir) / CANDIDATES_DIR / f"epoch_{int(epoch):03d}"


def check_no_candidates(out_dir: str | os.PathLike) -> None:
    """``ValueError`` when ``OUT/candidates`` holds anything: a fresh run must not mix its
    candidates with an earlier run's."""
    d = Path(out_dir) / CANDIDATES_DIR
    if d.is_dir() and any(d.iterdir()):
        raise ValueError(f"{d}: holds candidates of an earlier run; choose another --out or "
                         f"remove that directory")


def check_resumed_candidates(out_dir: str | os.PathLike, epochs: int, every: int) -> None:
    """Before resuming a local-policy run in ``out_dir`` to ``epochs`` with candidates every
    ``every`` epochs: ``ValueError`` when a candidate of an epoch already trained (its
    ``train_state.json``) is missing, since the selection after training would need it."""
    from fp_adapter.learning.training import STATE_JSON

    state = Path(out_dir) / STATE_JSON
    if not state.is_file():
        return  # training reports the missing state
    done = int(json.loads(state.read_text())["epoch"])
    missing = [e for e in candidate_epochs(epochs, every)
               if e <= done and not (candidate_dir(out_dir, e) / CONFIG_FILE).is_file()]
    if missing:
        raise ValueError(f"{candidate_dir(out_dir, missing[0])}: missing: the run resumed from "
                         f"epoch {done} wrote no candidate of epoch {missing[0]} "
                         f"(--select-every {every} needs one every {every} epochs from the "
                         f"start)")


# -- seeds, task, policy ------------------------------------------------------------------------
def check_seed_range(seed: int, trials: int, demo_seeds: Iterable[int]) -> range:
    """The validation seeds ``seed .. seed + trials - 1``; ``ValueError`` when they leave
    :data:`~fp_adapter.data.seeds.VALIDATION_SEEDS` (test seeds start at 20000, demonstrations live
    below 10000) or include a seed the demonstrations record (``demo_seeds``)."""
    seeds = range(int(seed), int(seed) + int(trials))
    v = VALIDATION_SEEDS
    if seeds.start < v.start or seeds.stop > v.stop:
        raise ValueError(
            f"--select-seed {seed} with --select-trials {trials}: seeds {seeds.start}-"
            f"{seeds.stop - 1} leave the validation range {v.start}-{v.stop - 1} (demonstrations "
            f"use lower seeds, reported test figures seeds >= {TEST_SEED_START}); choose "
            f"--select-seed >= {v.start} and --select-seed + --select-trials <= {v.stop}")
    common = overlap(seeds, demo_seeds)
    if common:
        shown = ", ".join(str(s) for s in common[:5]) + (" ..." if len(common) > 5 else "")
        raise ValueError(f"--select-seed {seed} with --select-trials {trials}: {len(common)} "
                         f"seed(s) are layouts of the demonstrations ({shown}); selection must "
                         f"run held-out layouts: choose another --select-seed")
    return seeds


def demo_task(paths: Sequence[str | os.PathLike]) -> str:
    """The one task (root attribute ``task``) of the episode files ``paths``; ``ValueError`` when
    they hold none or several (a candidate is evaluated on one task)."""
    import h5py

    tasks: dict[str, str] = {}
    for p in paths:
        with h5py.File(p, "r") as f:
            if "task" not in f.attrs:
                raise ValueError(f"{p}: episode has no 'task' attribute")
            tasks.setdefault(str(f.attrs["task"]), str(p))
    if len(tasks) != 1:
        raise ValueError(f"closed-loop selection evaluates one task; the demonstrations hold "
                         f"{len(tasks)}: {', '.join(sorted(tasks)) or 'none'}")
    return next(iter(tasks))


def local_selection_policy(select_policy: str | None, global_file: str | None,
                           global_options: dict[str, str],
                           select_options: dict[str, str]) -> tuple[str, dict[str, str]]:
    """``(policy, options)`` a local policy is selected with. Trained on a plug-in's phi
    (``global_file``): that file with the training's ``global_options`` (``select_policy``, if
    given, must name the same file; ``select_options`` are refused: another configuration would
    feed another phi). Trained on derived phi: ``select_policy`` (default
    :data:`DEFAULT_LOCAL_POLICY`) with ``select_options``."""
    from fp_adapter.evaluation.eval_runs import resolve_policy_file

    if global_file is None:
        return select_policy or DEFAULT_LOCAL_POLICY, dict(select_options)
    if select_options:
        raise ValueError("--select-option: the local policy is trained on the phi of "
                         f"--global-policy {global_file}, so it is selected with that policy and "
                         "its --global-option values; drop --select-option")
    if select_policy is not None:
        file, _ = resolve_policy_file(select_policy)
        if file is None or Path(file).resolve() != Path(global_file).resolve():
            raise ValueError(f"--select-policy {select_policy}: the local policy is trained on "
                             f"the phi of --global-policy {global_file} and only that policy "
                             f"can feed it; drop --select-policy or name that file")
    return str(Path(global_file)), dict(global_options)


def prepare(spec: SelectionSpec, demo_paths: Sequence[str | os.PathLike]) -> str:
    """Check a selection before any training (so that a bad option costs no epoch): the
    demonstrations' single task (returned, its registered name), the backend, the global policy
    (for a local selection), and the seed range against :data:`~fp_adapter.data.seeds.VALIDATION_SEEDS`
    and the seeds the episodes ``demo_paths`` record."""
    from fp_adapter.data.seeds import episode_seeds
    from fp_adapter.evaluation.eval_runs import resolve_policy_file
    from fp_adapter.evaluation.rollout import resolve_task
    from fp_adapter.evaluation.wrap import find_policy
    from fp_adapter.plugins.manager import make_plugin_manager, registrations

    check_seed_range(spec.seed, spec.trials, episode_seeds(demo_paths))
    pm = make_plugin_manager()
    task = resolve_task(demo_task(demo_paths), pm)
    backends = registrations("backends", pm)
    if spec.backend not in backends:
        raise ValueError(f"--select-backend {spec.backend!r}: unknown backend; registered: "
                         f"{', '.join(sorted(backends))}")
    file, installed = resolve_policy_file(spec.eval_policy)
    find_policy(file, None if file else installed, pm)  # raises for an unknown policy
    return task


# -- scoring ------------------------------------------------------------------------------------
def candidate_entry(epoch: int, res: dict, wall_s: float) -> dict[str, Any]:
    """A candidate's line of the selection record from its evaluation result ``res``
    (:func:`fp_adapter.evaluation.eval_runs.run_eval`): ``epoch``, ``final`` (final-stage success rate),
    ``mean_stages`` (mean over trials of the trial's stage values summed), ``stages`` (per-stage
    rates), ``faults``, ``free_space_engagements`` (None when the method records none),
    ``seed_warning`` and ``wall_s`` (s, the evaluation's wall time)."""
    trials = res["per_trial"]
    names = list(res["stage_names"])
    if not trials or not names:
        raise ValueError(f"epoch {epoch}: the evaluation returned no trials or no stages")
    final = sum(float(tr.stages[names[-1]]) for tr in trials) / len(trials)
    mean_stages = sum(sum(float(tr.stages[n]) for n in names) for tr in trials) / len(trials)
    return {"epoch": int(epoch), "final": round(final, 6), "mean_stages": round(mean_stages, 6),
            "stages": {n: float(v) for n, v in res["stages"].items()},
            "faults": int(res["faults"]),
            "free_space_engagements": res.get("free_space_engagements"),
            "seed_warning": res.get("seed_warning"), "wall_s": round(float(wall_s), 1)}


def score(entry: dict) -> tuple[float, float, int]:
    """The ranking key of a candidate entry (:func:`candidate_entry`), larger is better:
    ``(final-stage success rate, mean stages reached per trial, epoch)``: success first, then how
    far the trials get, then the later epoch (:data:`RULE`)."""
    return (float(entry["final"]), float(entry["mean_stages"]), int(entry["epoch"]))


def choose(entries: Sequence[dict]) -> dict:
    """The best entry by :func:`score`; ``ValueError`` when there is none."""
    if not entries:
        raise ValueError("no candidates to choose from")
    return max(entries, key=score)


# -- the selection ------------------------------------------------------------------------------
def _load_candidate(kind: str, path: Path) -> dict:
    """Load ``path`` with the normal loader of its kind (every check, the hash included); its
    config as read from the file."""
    if kind == "local":
        from fp_adapter.learning.local_checkpoint import load_checkpoint
    else:
        from fp_adapter.learning.vision_policy import load_checkpoint
    load_checkpoint(path)
    return json.loads((path / CONFIG_FILE).read_text())


def _demo_seeds_of(conf: dict, path: Path) -> list[int]:
    seeds = conf.get("training", {}).get("demo_seeds")
    if seeds is None:
        raise ValueError(f"{path / CONFIG_FILE}: training.demo_seeds missing: cannot check that "
                         f"the selection seeds are held out")
    return [int(s) for s in seeds]


def _eval_spec(spec: SelectionSpec, task: str, cand: Path):
    from fp_adapter.evaluation.eval_runs import EvalSpec

    local = spec.kind == "local"
    options = dict(spec.options)
    if not local:
        options["checkpoint"] = str(cand.resolve())
    return EvalSpec(task=task, policy=spec.eval_policy, method=spec.eval_method,
                    backend=spec.backend, local=str(cand.resolve()) if local else None,
                    trials=spec.trials, seed=spec.seed, workers=spec.workers, options=options,
                    latency_s=spec.latency_s, local_latency_s=spec.local_latency_s,
                    max_seconds=spec.max_seconds)


def select_checkpoint(out_dir: str | os.PathLike, spec: SelectionSpec, epochs: int, task: str,
                      progress: bool = True,
                      on_candidate: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Evaluate the candidates of a finished run in ``out_dir`` (epochs
    :func:`candidate_epochs` of ``epochs`` and ``spec.every``) on ``task``, install the best
    (:func:`install_candidate`) and return the selection record: ``rule``, ``seeds``
    (``first``, ``count``), ``task``, ``backend``, ``method``, ``policy``, ``options``,
    ``latency_s``, ``local_latency_s``, ``max_seconds``, ``workers``, ``every``,
    ``chosen_epoch``, ``chosen`` (the candidate's directory relative to ``out_dir``) and
    ``candidates`` (:func:`candidate_entry` of each, in epoch order). The seeds are checked
    again against the ``training.demo_seeds`` of every candidate. ``progress``: a tqdm bar per
    candidate (stderr); ``on_candidate`` gets each entry as it is done."""
    from fp_adapter.evaluation import eval_runs

    out = Path(out_dir)
    cands = []
    for e in candidate_epochs(epochs, spec.every):
        d = candidate_dir(out, e)
        if not (d / CONFIG_FILE).is_file():
            raise ValueError(f"{d}: candidate of epoch {e} missing (candidates are written "
                             f"every {spec.every} epochs and after the last, with "
                             f"--select-every {spec.every})")
        conf = _load_candidate(spec.kind, d)
        check_seed_range(spec.seed, spec.trials, _demo_seeds_of(conf, d))
        cands.append((e, d))
    entries = []
    for e, d in cands:
        bar = None
        if progress:
            import sys

            from tqdm import tqdm

            bar = tqdm(total=spec.trials, desc=f"select epoch {e}/{epochs}", unit="trial",
                       file=sys.stderr)

        def on_trial(r, bar=bar) -> None:
            if bar is not None:
                bar.update(1)

        t0 = time.perf_counter()
        try:
            res = eval_runs.run_eval(_eval_spec(spec, task, d), on_trial)
        finally:
            if bar is not None:
                bar.close()
        entry = candidate_entry(e, res, time.perf_counter() - t0)
        entries.append(entry)
        if progress:
            import sys

            print(f"select epoch {e}/{epochs}: final {100 * entry['final']:.1f}%, mean stages "
                  f"{entry['mean_stages']:.2f}, faults {entry['faults']}", file=sys.stderr)
        if on_candidate is not None:
            on_candidate(entry)
    best = choose(entries)
    record = {
        "rule": RULE, "seeds": {"first": spec.seed, "count": spec.trials}, "task": task,
        "backend": spec.backend, "method": spec.eval_method, "policy": spec.eval_policy,
        "options": dict(spec.options), "latency_s": spec.latency_s,
        "local_latency_s": spec.local_latency_s, "max_seconds": spec.max_seconds,
        "workers": spec.workers, "every": spec.every, "chosen_epoch": best["epoch"],
        "chosen": str(candidate_dir(out, best["epoch"]).relative_to(out)),
        "candidates": entries}
    install_candidate(out, candidate_dir(out, best["epoch"]), record, spec.kind)
    return record


def install_candidate(out_dir: str | os.PathLike, cand: str | os.PathLike, record: dict,
                      kind: str) -> Path:
    """Make the candidate checkpoint ``cand`` the checkpoint in ``out_dir``: its weights file
    (``config["weights"]``, default ``model.safetensors``), then its ``config.json`` with
    ``selection = record`` and a fresh ``checkpoint_sha256``, each written atomically; then
    ``out_dir/selection.json`` (the record). The candidate is loaded with the normal loader of
    ``kind`` (``"local"`` | ``"global"``) before, and the installed checkpoint after (a
    ``CheckpointError`` if either fails). Returns ``out_dir``."""
    from fp_adapter.learning.local_checkpoint import WEIGHTS_FILE

    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    out, src = Path(out_dir), Path(cand)
    conf = _load_candidate(kind, src)
    weights = str(conf.get("weights", WEIGHTS_FILE))
    if Path(weights).name != weights:
        raise ValueError(f"{src / CONFIG_FILE}: weights: expected a file name, got {weights!r}")
    data = (src / weights).read_bytes()
    conf["selection"] = json.loads(json.dumps(record))
    conf[HASH_FIELD] = checkpoint_digest(conf, data)
    atomic_write(out / weights, data)
    atomic_write(out / CONFIG_FILE, config_bytes(conf))
    atomic_write(out / SELECTION_FILE, (json.dumps(record, indent=2) + "\n").encode())
    _load_candidate(kind, out)
    return out


def summary(record: dict, out_dir: str | os.PathLike) -> dict[str, Any]:
    """The selection in a command's ``--json`` summary: ``chosen_epoch``, ``seeds``, ``method``,
    ``policy``, ``file`` (``OUT/selection.json``) and ``candidates`` (``epoch``, ``final``,
    ``mean_stages`` of each)."""
    return {"chosen_epoch": record["chosen_epoch"], "seeds": record["seeds"],
            "method": record["method"], "policy": record["policy"],
            "file": str(Path(out_dir) / SELECTION_FILE),
            "candidates": [{k: c[k] for k in ("epoch", "final", "mean_stages")}
                           for c in record["candidates"]]}
