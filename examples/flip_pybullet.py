"""Push and flip in PyBullet with the whole Force Policy stack: global plug-in, local force policy,
router, dual-policy scheduler and the hybrid force-position controller.

The box lies on its side; the robot pushes it against a 9 kg object (the "wall"), then presses
its back face until it stands upright. The push needs ~2 N, the flip ~15 N, and the wall slides
at ~45 N: the pushed distance ``d`` of the wall measures force regulation (the paper's Table III).

    python examples/flip_pybullet.py                     # 1 trial, prints the stages, saves a plot
    python examples/flip_pybullet.py --trials 5 --video  # + an annotated mp4 per trial
    python examples/flip_pybullet.py --train             # train a fresh local policy first

The global plug-in is ``--policy`` (default: the learned vision-only policy shipped in
``plugins/checkpoints/vision_global_push-and-flip``); the local force policy is the checkpoint
shipped in ``plugins/checkpoints/local_force_push-and-flip`` (produced by the commands in
``plugins/checkpoints/README.md``), or, with ``--train``, one trained here in a few minutes on
freshly collected demonstrations (fewer demos and epochs than the shipped one: expect less).
Results go to ``--out`` (JSON, 50 Hz traces, ``plots/*_force.png``, ``videos/``); the figures
printed are those of ``fp-adapter eval``, which this example calls.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# this checkout's fp_adapter first; sims/ imports as fp_adapter_sims once installed (make install)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fp_adapter.evaluation.eval_runs import run_eval, stage_line, summary_view, write_results  # noqa: E402
from fp_adapter.evaluation.run_spec import RunSpec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "plugins" / "checkpoints" / "local_force_push-and-flip"


def train_local(work: Path, episodes: int = 16, epochs: int = 4, workers: int = 2) -> Path:
    """Collect ``episodes`` expert demonstrations (64 px), label them (adaptive interaction
    frames) and train a local force policy for ``epochs``; returns the checkpoint directory."""
    from fp_adapter.frames.labelling import label_dir
    from fp_adapter.learning.training import TrainConfig, train
    from fp_adapter_sims.collect import collect

    demos, ck = work / "demos", work / "local_ck"
    if not any(demos.glob("episode_*.h5")):
        collect("push-and-flip", "pybullet", episodes, demos, seed=500, workers=workers,
                image_size=64)
    label_dir(demos, "adaptive")
    if not (ck / "config.json").is_file():
        train(demos, ck, TrainConfig(epochs=epochs, threads=2))
    return ck


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="vision-global",
                    help="global plug-in: vision-global, scripted-privileged or a FILE.py")
    ap.add_argument("--local", default=None, help=f"local-policy checkpoint [default: {SHIPPED}]")
    ap.add_argument("--train", action="store_true",
                    help="collect demos and train a local policy here first (a few minutes)")
    ap.add_argument("--train-episodes", type=int, default=16, help="demos for --train")
    ap.add_argument("--train-epochs", type=int, default=4, help="epochs for --train")
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--seed", type=int, default=20000, help="held-out layout seeds from here")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--latency", type=float, default=0.1,
                    help="global inference latency injected on the simulated clock (s); the "
                         "evaluation protocol's value, so the result does not depend on the "
                         "machine (-1: the measured wall time)")
    ap.add_argument("--local-latency", type=float, default=0.005,
                    help="local inference latency (s), likewise (-1: measured)")
    ap.add_argument("--video", action="store_true", help="save an annotated mp4 per trial")
    ap.add_argument("--out", default="results/flip_pybullet")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    if args.train:
        local = train_local(Path(args.out) / "train", args.train_episodes, args.train_epochs)
    else:
        local = Path(args.local) if args.local else SHIPPED
    if not (local / "config.json").is_file():
        print(f"no local-policy checkpoint in {local}: run with --train", file=sys.stderr)
        return 2
    spec = RunSpec(task="push-and-flip", policy=args.policy, method="force-policy",
                   backend="pybullet", local=str(local), trials=args.trials, seed=args.seed,
                   workers=args.workers, video=args.video,
                   latency_s=None if args.latency < 0 else args.latency,
                   local_latency_s=None if args.local_latency < 0 else args.local_latency)
    res = run_eval(spec, on_trial=None if args.json else _print_trial)
    written = write_results(res, args.out)
    if args.json:
        print(json.dumps({**summary_view(res), "files": written,
                          "example_wall_s": round(time.perf_counter() - t0, 1)}))
        return 0
    print(stage_line(res))
    print(f"local policy had authority {100 * res['local_authority_fraction']:.0f}% of the time; "
          f"{time.perf_counter() - t0:.0f} s in all")
    print(f"force plot: {written.get('plot')}")
    for v in written["videos"]:
        print(f"video: {v}")
    return 0


def _print_trial(r) -> None:
    """One line per trial (``r``: a ``fp_adapter.evaluation.results.TrialResult``)."""
    st = ", ".join(f"{k} {v:g}" for k, v in r.stages.items())
    print(f"  seed {r.seed}: {st}; d = {r.metrics['pushed_distance_cm']:.3f} cm; max |f| "
          f"{r.max_contact_force_n:.1f} N; {r.wall_s:.0f} s", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
