"""A LeRobot ACT policy as Force Policy's global plug-in, end to end, with no glue code.

Every step is a command a user would type; this script only runs them in order and reads their
``--json`` output:

1. collect push-and-flip demonstrations with the scripted expert and label their interaction
   frames (``fp-adapter collect``, ``fp-adapter label``);
2. export them as a LeRobotDataset v3 (``fp-adapter export lerobot``);
3. train LeRobot's ACT on the CPU for a few minutes with LeRobot's own ``lerobot-train``, in
   LeRobot's own environment (LeRobot 0.4.4 needs torch < 2.11; fp_adapter's has 2.13), which the
   script creates on first use (``--lerobot-env``, about 7 GB: PyPI's torch is a CUDA build);
4. serve the checkpoint over openpi's websocket protocol from that environment
   (``fp-adapter serve lerobot:PATH``);
5. run ACT alone as the global policy (``fp-adapter wrap --policy ws://...``);
6. train a local force policy on ACT's own φ, the decoder output its action head reads
   (``fp-adapter train --global-policy ws://...``: each global policy gets its own local one);
7. run ACT with that local force policy (``fp-adapter wrap ... --local``).

    python examples/lerobot_act/run.py                       # ~1 h on 2 cores; prints both rows
    python examples/lerobot_act/run.py --work /tmp/act --trials 10 --act-steps 3000 --json

It prints the stage-wise results of both rows and writes them to ``WORK/summary.json`` (each
row's whole ``wrap`` result in ``WORK/act.json`` and ``WORK/act+local.json``). Collection,
export and the two trainings are skipped when their output exists in ``--work`` (a rerun resumes;
the trials always run). Seeds: demonstrations from
``--demo-seed`` (default 4000), trials from ``--seed`` (default 20000, held out). Success is not the
point of a few CPU minutes of ACT training; the path is.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from fp_adapter.serving.serve import spawn_serve

ROOT = Path(__file__).resolve().parents[2]
LEROBOT = "lerobot==0.4.4"
DEFAULT_ENV = Path(os.environ.get("FP_LEROBOT_ENV",
                                  Path.home() / ".cache" / "fp-adapter" / "lerobot-0.4.4"))
TASK = "push-and-flip"


def log(msg: str) -> None:
    print(f"[lerobot_act {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run(cmd: list[str], env: dict | None = None, capture: bool = False) -> str:
    """Run ``cmd`` (its progress on stderr); its stdout when ``capture``. A failure stops the
    script with the command that failed."""
    log(" ".join(str(c) for c in cmd))
    res = subprocess.run([str(c) for c in cmd], env=env, text=True,
                         stdout=subprocess.PIPE if capture else sys.stderr)
    if res.returncode != 0:
        raise SystemExit(f"lerobot_act: this step failed (exit {res.returncode}): "
                         f"{' '.join(str(c) for c in cmd)}")
    return res.stdout if capture else ""


def json_of(stdout: str) -> dict:
    """The last JSON object a ``--json`` command printed."""
    for line in reversed(stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return json.loads(stdout)


def lerobot_env(path: Path) -> Path:
    """The python of LeRobot's environment at ``path``, created when missing: LeRobot 0.4.4 (with
    the torch it pins) and this checkout's fp_adapter with the ``serve`` extra (for ``export`` and
    ``serve``)."""
    py = path / "bin" / "python"
    ready = path / ".fp-adapter-ready"  # LeRobot's pin, then the checkout fp_adapter comes from
    have = ready.read_text().split("\n") if ready.is_file() else []
    if have[:1] != [LEROBOT]:
        log(f"creating LeRobot's environment in {path} (once; several GB)")
        if not py.is_file():
            run([sys.executable, "-m", "venv", path])
        run([py, "-m", "pip", "install", "--upgrade", "pip"])
        run([py, "-m", "pip", "install", LEROBOT])
    if have[1:2] != [str(ROOT)]:  # new, or made by another checkout: use this one's fp_adapter
        run([py, "-m", "pip", "install", "-e", f"{ROOT}[serve]"])
    ready.write_text(f"{LEROBOT}\n{ROOT}\n")
    return py


# ACT smaller than LeRobot's default (16 M parameters instead of 52 M: 3x faster steps on the CPU)
# and a 10x learning rate, for a run of minutes; every other setting is LeRobot's.
ACT_OPTIONS = ("--policy.dim_model=256", "--policy.dim_feedforward=1024",
               "--policy.n_encoder_layers=2", "--policy.n_vae_encoder_layers=2",
               "--policy.optimizer_lr=1e-4")


def train_act(lpy: Path, dataset: Path, out: Path, steps: int, batch: int, chunk: int) -> Path:
    """``lerobot-train`` of ACT on the export, on the CPU, offline (no hub, no wandb, no
    pretrained backbone download); returns the checkpoint's ``pretrained_model`` directory."""
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    if (ckpt / "model.safetensors").is_file():
        return ckpt
    if out.exists():
        shutil.rmtree(out)  # an interrupted run: lerobot-train refuses an existing directory
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled")
    run([lpy, "-m", "lerobot.scripts.lerobot_train", "--policy.type=act", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
         f"--policy.chunk_size={chunk}", f"--policy.n_action_steps={chunk}", *ACT_OPTIONS,
         "--dataset.repo_id=fp_adapter/demos", f"--dataset.root={dataset}",
         f"--output_dir={out}", f"--steps={steps}", f"--batch_size={batch}",
         f"--save_freq={steps}", "--num_workers=0", "--log_freq=100", "--wandb.enable=false"],
        env=env)
    return ckpt


def stage_row(result: dict) -> dict:
    """What the summary keeps of a ``wrap --json`` result."""
    keys = ("method", "trials", "seed", "stages", "final", "ci95", "pushed_distance_cm",
            "max_contact_force_n", "faults", "free_space_engagements", "global_inference_failures",
            "local_authority_fraction", "inference_s_mean", "local_phi", "phi_source")
    return {k: result[k] for k in keys if k in result}


def wrap_row(cmd: list, out: Path) -> dict:
    """Run a ``wrap --json`` command, keep its whole result in ``out``, return its row."""
    result = json_of(run(cmd, capture=True))
    out.write_text(json.dumps(result, indent=1) + "\n")
    return stage_row(result)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("runs/lerobot_act"),
                    help="working directory (demos, export, ACT, local policy, results)")
    ap.add_argument("--lerobot-env", type=Path, default=DEFAULT_ENV,
                    help=f"LeRobot's environment, created when missing [default: {DEFAULT_ENV}; "
                         f"env FP_LEROBOT_ENV]")
    ap.add_argument("--episodes", type=int, default=20, help="demonstrations to collect")
    ap.add_argument("--demo-seed", type=int, default=4000)
    ap.add_argument("--image-size", type=int, default=64, help="camera renders (px)")
    ap.add_argument("--act-steps", type=int, default=1500, help="ACT optimiser steps")
    ap.add_argument("--act-batch", type=int, default=8)
    ap.add_argument("--act-chunk", type=int, default=20, help="ACT chunk (actions at 10 Hz)")
    ap.add_argument("--local-epochs", type=int, default=4)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=20000, help="first held-out trial seed")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--setup-only", action="store_true",
                    help="create LeRobot's environment (if missing) and stop")
    args = ap.parse_args(argv)
    if args.setup_only:
        log(f"LeRobot's environment: {lerobot_env(args.lerobot_env.expanduser())}")
        return 0

    lpy = lerobot_env(args.lerobot_env.expanduser())
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    fp = [sys.executable, "-m", "fp_adapter"]

    demos, export = work / "demos", work / "lerobot"
    if not any(demos.glob("episode_*.h5")):
        run(fp + ["collect", "--task", TASK, "--episodes", args.episodes, "--seed",
                  args.demo_seed, "--workers", args.workers, "--image-size", args.image_size,
                  "--out", demos])
        run(fp + ["label", demos])
    if not (export / "meta" / "info.json").is_file():
        shutil.rmtree(export, ignore_errors=True)
        run([lpy, "-m", "fp_adapter", "export", "lerobot", demos, export, "--json"],
            capture=True)

    ckpt = train_act(lpy, export, work / "act", args.act_steps, args.act_batch, args.act_chunk)

    log(f"serving lerobot:{ckpt} from LeRobot's environment")
    server, uri = spawn_serve([f"lerobot:{ckpt}"], python=str(lpy), echo=True)
    rows: dict[str, dict] = {}
    try:
        trial = ["--task", TASK, "--trials", args.trials, "--seed", args.seed,
                 "--latency", "0.1", "--json"]
        rows["act"] = wrap_row(fp + ["wrap", "--policy", uri] + trial, work / "act.json")
        local = work / "local_force_act"
        if not (local / "config.json").is_file():
            shutil.rmtree(local, ignore_errors=True)
            run(fp + ["train", demos, "--out", local, "--global-policy", uri, "--epochs",
                      args.local_epochs, "--threads", "1"])
        rows["act+local"] = wrap_row(
            fp + ["wrap", "--policy", uri, "--local", local, "--local-latency", "0.005"] + trial,
            work / "act+local.json")
    finally:
        server.terminate()
        server.wait(timeout=30)

    summary = {"task": TASK, "demos": {"episodes": args.episodes, "seed": args.demo_seed},
               "act": {"checkpoint": str(ckpt), "steps": args.act_steps,
                       "chunk": args.act_chunk, "lerobot": LEROBOT},
               "trial_seeds": [args.seed, args.seed + args.trials - 1], "rows": rows}
    (work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
    else:
        for name, row in rows.items():
            stages = ", ".join(f"{k} {100 * v:.0f}%" for k, v in row["stages"].items())
            print(f"{name:10s} final {100 * row['final']:.0f}% ({stages}) over {row['trials']} "
                  f"trials from seed {row['seed']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
