"""Does a learned global policy use force at all? The zero-force ablation on demonstrations.

For each checkpoint directory (``vision-global``, ``vision-force-global`` or ``foar-global``;
``fp_adapter.learning.force_global_policy.load_global_checkpoint``) this runs the policy on the same
observations built from the demonstrations in DEMOS (every ``--every``-th global image of the
first ``--episodes`` episodes: image, measured TCP pose, the last 2 s of the 1 kHz wrench), once
as recorded and once with the wrench and its history replaced by zeros, and prints the mean L2
distance between the two chunks' waypoint positions (``mean_l2_m``, m over the (H, 3) chunk;
also ``max_l2_m``, ``mean_waypoint_mm``, ``changed_fraction``). A policy without a force
input (vision-global) gives exactly 0::

    python scripts/zero_force_ablation.py demos/flip64 \\
        plugins/checkpoints/vision_global_push-and-flip runs/vision_force_flip runs/foar_flip \\
        --every 5 --episodes 4 --json

Use held-out demonstrations (e.g. collected from seed 10000) for a reported figure. ``--out F``
writes the JSON atomically as well. Exit status 2 with one line on stderr on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demos", type=Path, help="directory of episode files")
    ap.add_argument("checkpoints", type=Path, nargs="+", help="checkpoint directories")
    ap.add_argument("--every", type=int, default=5, help="every K-th global image [5]")
    ap.add_argument("--episodes", type=int, default=4, help="first N episodes [4]")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    from fp_adapter.atomic_io import atomic_write
    from fp_adapter.data.reader import list_episodes
    from fp_adapter.learning.force_global_policy import (
        demo_observations,
        load_global_checkpoint,
        zero_force_ablation,
    )

    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        paths = list_episodes(args.demos)[:args.episodes]
        if not paths:
            raise ValueError(f"{args.demos}: no episode files")
        rows = {}
        obs_by_camera: dict[str, list] = {}
        for ck in args.checkpoints:
            pol = load_global_checkpoint(ck)
            cam = pol.cfg.camera
            if cam not in obs_by_camera:
                obs_by_camera[cam] = demo_observations(paths, cam, args.every)
            rows[str(ck)] = zero_force_ablation(pol, obs_by_camera[cam])
            rows[str(ck)]["model"] = getattr(getattr(pol, "fcfg", None), "kind", "vision")
    except (OSError, ValueError, KeyError) as exc:
        print(f"zero_force_ablation: error: {exc}", file=sys.stderr)
        return 2
    res = {"demos": str(args.demos), "episodes": [p.name for p in paths], "every": args.every,
           "checkpoints": rows}
    text = json.dumps(res, indent=2)
    if args.out is not None:
        atomic_write(args.out, (text + "\n").encode())
    if args.json:
        print(text)
    else:
        for ck, r in rows.items():
            print(f"{ck} ({r['model']}): mean L2 {r['mean_l2_m'] * 1e3:.3f} mm over "
                  f"{r['observations']} observations (max {r['max_l2_m'] * 1e3:.3f} mm, "
                  f"changed {100 * r['changed_fraction']:.0f}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
