"""Where a plug trial first touches the socket, and what happens after (issue 12 diagnosis).

The plug goes in only when its tip is within the hole's clearance (0.4-0.8 mm per side); this
prints, per trial, the tip's lateral offset from the hole's axis at the first contact (socket
frame x, y, mm; contact = |f| > 1 N with the tip at most 4 mm before the entrance), the offset at
the deepest point, the maximum depth and force, and the stages::

    python scripts/plug_first_touch.py --policy vision-global \\
        --option checkpoint=plugins/checkpoints/vision_global_plug --seeds 10000-10009 [--local CKPT]

Use validation seeds (10000-19999), never test seeds, when the result steers a change. The run is
built with the evaluation's own builder (``fp_adapter.evaluation.run_spec``), latencies 0.1 s /
5 ms as in Table II; one JSON object per trial, then a summary line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from fp_adapter.evaluation.rollout import run_trial
from fp_adapter.evaluation.run_spec import RunSpec, build_run, parse_options


def seed_list(text: str) -> list[int]:
    """``"10000-10009"`` or ``"10000,10003"`` -> seeds."""
    if "-" in text:
        a, b = (int(x) for x in text.split("-"))
        return list(range(a, b + 1))
    return [int(x) for x in text.split(",")]


def trial(run, seed: int) -> dict:
    """One trial of ``run`` at layout ``seed`` with the plug's privileged probes at 50 Hz."""
    rows: list[tuple[float, ...]] = []

    def probe(robot, reading, out) -> None:
        env = robot.env  # a SimRobot: the task's privileged state is the simulator's
        pr = env.task.privileged(env.be)
        s = pr["tip_in_socket"]
        rows.append((s[0] * 1e3, s[1] * 1e3, pr["depth"] * 1e3,
                     float(np.linalg.norm(reading.wrench[:3])), float(out.authority != "global"),
                     (pr["hole_half_width"] - 0.012) * 1e3))

    run.rebuild_policy(seed)
    res = run_trial(run.policy, run.robot, seed, run.config, run.feed, run.local, on_step=probe)
    r = np.array(rows)
    touch = np.flatnonzero((r[:, 3] > 1.0) & (r[:, 2] > -4.0))
    k = int(touch[0]) if len(touch) else len(r) - 1
    deep = int(r[:, 2].argmax())
    return {"seed": seed, "stages": res.stages, "clearance_mm": round(float(r[0, 5]), 2),
            "touched": bool(len(touch)),
            "lateral_at_touch_mm": [round(float(v), 2) for v in r[k, :2]],
            "lateral_at_max_depth_mm": [round(float(v), 2) for v in r[deep, :2]],
            "max_depth_mm": round(float(r[:, 2].max()), 2), "max_f_n": round(float(r[:, 3].max()), 1),
            "local_share": round(float(r[:, 4].mean()), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="vision-global")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--local", default=None, help="local force policy checkpoint (force-policy)")
    ap.add_argument("--seeds", default="10000-10009")
    args = ap.parse_args()
    spec = RunSpec(task="plug", policy=args.policy, options=parse_options(args.option),
                   local=args.local, method=None if args.local else "global",
                   latency_s=0.1, local_latency_s=0.005)
    run = build_run(spec)
    try:
        run.validate()
        out = [trial(run, s) for s in seed_list(args.seeds)]
    finally:
        run.close()
    for o in out:
        print(json.dumps(o))
    touched = [o for o in out if o["touched"]]
    off = [float(np.hypot(*o["lateral_at_touch_mm"])) for o in touched]
    inside = sum(d <= o["clearance_mm"] for d, o in zip(off, touched, strict=True))
    print(json.dumps({"trials": len(out), "touched": len(off),
                      "lateral_at_touch_mm_median": round(float(np.median(off)), 2) if off else None,
                      "within_clearance": inside,
                      "plug_in": sum(o["stages"].get("plug_in", 0.0) >= 1.0 for o in out)}))


if __name__ == "__main__":
    main()
