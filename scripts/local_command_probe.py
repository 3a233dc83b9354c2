"""What the local policy commands while it has authority (issue 12 diagnosis).

Per trial: the force-axis patterns of the commanded selection mask (``F`` force, ``p`` position,
the six axes of the interaction frame), and over the steps that engage a force axis the mean
reference force (N, in the frame's axes, zero off the force axes), the mean |speed| of the
commanded target's feed-forward twist and of the measured TCP (mm/s), both along the frame's
axes, and the mean contact force (N)::

    python scripts/local_command_probe.py --task scrape-easy \\
        --local plugins/checkpoints/local_force_scrape-easy --seeds 10000,10001,10006,10009

Use validation seeds (10000-19999), never test seeds, when the result steers a change. The run is
built with the evaluation's own builder (``fp_adapter.evaluation.run_spec``), the task's
``vision-global`` checkpoint, latencies 0.1 s / 5 ms as in Table II; one JSON object per trial.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np

from fp_adapter.evaluation.rollout import run_trial
from fp_adapter.evaluation.run_spec import RunSpec, build_run
from fp_adapter.spatial import quat_to_matrix


def trial(run, seed: int) -> dict:
    """One trial of ``run`` at layout ``seed`` with the commands probed at 50 Hz."""
    rows: list[tuple] = []

    def probe(robot, r, out) -> None:
        c = out.command
        R = quat_to_matrix(c.force_frame)  # columns: the interaction frame's axes in the world
        # the wrench is in the frame's axes already; the twists are in world axes
        rows.append((out.authority == "local", tuple(bool(a) for a in c.force_axes),
                     c.wrench[:3].copy(), R.T @ c.twist[:3], R.T @ r.tcp_twist[:3],
                     float(np.linalg.norm(r.wrench[:3]))))

    run.rebuild_policy(seed)
    res = run_trial(run.policy, run.robot, seed, run.config, run.feed, run.local, on_step=probe)
    local = [x for x in rows if x[0]]
    engaged = [x for x in local if any(x[1])]
    out = {"seed": seed, "stages": res.stages, "local_steps": len(local),
           "mask_patterns": dict(Counter("".join("F" if a else "p" for a in x[1])
                                         for x in local))}
    if engaged:
        col = lambda i: np.array([x[i] for x in engaged])  # noqa: E731
        out.update({"ref_force_n": np.round(col(2).mean(0), 2).tolist(),
                    "cmd_speed_mm_s": np.round(1e3 * np.abs(col(3)).mean(0), 1).tolist(),
                    "tcp_speed_mm_s": np.round(1e3 * np.abs(col(4)).mean(0), 1).tolist(),
                    "contact_force_n": round(float(col(5).mean()), 1)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="scrape-easy")
    ap.add_argument("--local", required=True, help="local force policy checkpoint")
    ap.add_argument("--router", default="contact-gated")
    ap.add_argument("--seeds", default="10000,10001,10006,10009")
    args = ap.parse_args()
    spec = RunSpec(task=args.task, policy="vision-global", local=args.local, router=args.router,
                   latency_s=0.1, local_latency_s=0.005)
    run = build_run(spec)
    try:
        run.validate()
        for s in (int(x) for x in args.seeds.split(",")):
            print(json.dumps(trial(run, s)), flush=True)
    finally:
        run.close()


if __name__ == "__main__":
    main()
