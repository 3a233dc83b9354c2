"""Per-component breakdown of a cProfile file of an evaluation trial (issue 12, item 7).

Make the profile with the evaluation command itself, then group it::

    PYTHONPATH=$PWD python -m cProfile -o /tmp/flip.prof -m fp_adapter eval --task flip \\
        --backend pybullet --policy vision-global \\
        --local plugins/checkpoints/local_force_push-and-flip --trials 1 --seed 20000 \\
        --latency 0.1 --local-latency 0.005 --json --out /tmp/flip_run
    python scripts/profile_trial.py /tmp/flip.prof [/tmp/other.prof ...]

Each component is the inclusive (cumulative) time of the functions that implement it, inside
``run_trial`` (the trial loop; the worker's start-up and the result writing are outside it):

* ``physics``: the backend's ``step`` and ``read`` (PyBullet stepping, joint/link state, F/T
  conversion and noise) and the task's per-tick hook;
* ``controller``: ``HybridForcePositionController.compute`` (pinocchio model update + compiled law)
  and ``set_command`` (checks and install of the command of the tick);
* ``command``: building and validating the ``MotionForceCommand`` of each tick (its constructor's
  checks and ``with_motion``);
* ``scheduler``: ``Scheduler.tick`` (50 Hz execution step, DTW, router) without the command it
  builds and the planner, and ``SimulatedRunner.poll`` without the policy calls (the posting of
  results: chunk validation, resampling);
* ``planner``: the acceleration-continuous planner (``step`` per tick, ``set_targets`` and
  ``project`` per execution step);
* ``local inference`` / ``global inference``: the policies' calls;
* ``rendering``: the camera renders;
* ``other``: the rest of the loop (robot reading, stage flags, privileged samples, trace).

Times are seconds of the profiled run (cProfile inflates Python-heavy code more than C calls); compare
shares and ratios between profiles taken the same way.
"""

from __future__ import annotations

import argparse
import pstats
import sys

# component -> [(path suffix, function name)]; inclusive times are summed
COMPONENTS: dict[str, list[tuple[str, str]]] = {
    "physics": [("sims/pybullet_backend.py", "step"), ("sims/pybullet_backend.py", "read"),
                ("sims/sapien_backend.py", "step"), ("sims/sapien_backend.py", "read")],
    "controller": [("fp_adapter/runtime/hybrid_controller.py", "compute"),
                   ("fp_adapter/runtime/hybrid_controller.py", "set_command")],
    "command": [("fp_adapter/runtime/controller_types.py", "__post_init__"),
                ("fp_adapter/runtime/controller_types.py", "with_motion")],
    "scheduler": [("fp_adapter/runtime/scheduler.py", "tick"),
                  ("fp_adapter/runtime/runners.py", "poll")],
    "planner": [("fp_adapter/runtime/planning.py", "step"),
                ("fp_adapter/runtime/planning.py", "set_targets"),
                ("fp_adapter/runtime/planning.py", "project")],
    "local inference": [("fp_adapter/learning/local_inference.py", "__call__")],
    "global inference": [("fp_adapter/evaluation/rollout.py", "__call__")],  # _Timed: both policies
    "rendering": [("sims/env.py", "_render_if_due")],
}
TOTAL = ("fp_adapter/evaluation/rollout.py", "run_trial")
TASK_HOOK = "on_tick"


def _find(stats: dict, suffix: str, name: str) -> list:
    return [k for k in stats if k[0].endswith(suffix) and k[2] == name]


def _cum(stats: dict, keys: list) -> float:
    return sum(stats[k][3] for k in keys)


def _cum_from(stats: dict, callee_keys: list, caller_keys: list) -> float:
    """Inclusive time of ``callee_keys`` spent in calls made directly by ``caller_keys``."""
    callers = set(caller_keys)
    total = 0.0
    for k in callee_keys:
        for caller, row in stats[k][4].items():
            if caller in callers:
                total += row[3]
    return total


def breakdown(path: str) -> tuple[float, dict[str, float]]:
    """``(trial seconds, {component: seconds})`` of the profile at ``path``."""
    stats = pstats.Stats(path).stats
    total_keys = _find(stats, *TOTAL)
    if not total_keys:
        raise SystemExit(f"{path}: no {TOTAL[1]} in the profile (not a trial profile?)")
    keys = {c: [k for s, n in fns for k in _find(stats, s, n)] for c, fns in COMPONENTS.items()}
    # MotionForceCommand's __post_init__ is the module's first (the limits' classes follow it)
    posts = [k for k in keys["command"] if k[2] == "__post_init__"]
    keys["command"] = [k for k in keys["command"] if k[2] == "with_motion"] + (
        [min(posts, key=lambda k: k[1])] if posts else [])
    out = {c: _cum(stats, ks) for c, ks in keys.items()}
    hook = [k for k in stats if "/sims/tasks/" in k[0] and k[2] == TASK_HOOK]
    out["physics"] += _cum(stats, hook)
    # nearly every command is built by Scheduler.tick (the controller's hold commands are rare);
    # the planner runs inside it too
    out["scheduler"] -= out["command"] + out["planner"]
    policies = _cum_from(stats, keys["global inference"], keys["scheduler"])
    out["scheduler"] -= policies
    out["global inference"] = policies - out["local inference"]
    total = _cum(stats, total_keys)
    out["other"] = total - sum(out.values())
    return total, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("profiles", nargs="+", help="cProfile output files (python -m cProfile -o)")
    args = ap.parse_args(argv)
    rows = [breakdown(p) for p in args.profiles]
    names = list(rows[0][1])
    head = "component".ljust(18) + "".join(f"{p[-28:]:>32}" for p in args.profiles)
    print(head)
    for n in names:
        cells = "".join(f"{r[1][n]:>22.2f} s {100 * r[1][n] / r[0]:5.1f} %" for r in rows)
        print(n.ljust(18) + cells)
    print("trial (run_trial)".ljust(18) + "".join(f"{r[0]:>22.2f} s {100.0:5.1f} %" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
