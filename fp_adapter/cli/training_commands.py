"""The training commands: ``train`` (the local force policy) and ``train-global`` (the reference
global policies), with the closed-loop model selection they share, and ``bench local-policy``."""

from __future__ import annotations

import json
import os

import click

from fp_adapter.cli.group import _check_output_dir, _emit, bench, cli

TARGETS = click.Choice(["commanded", "measured", "hybrid"])  # local_dataset.TARGETS
TARGETS_HELP = ("Learn the motion targets from the demonstrations' commanded poses (their "
                "command stream; an episode without one is an error), their measured TCP poses, "
                "or hybrid: commanded, but measured along the command's force-controlled axes.")
EPISODE_END = click.Choice(["hold", "extend"])  # local_dataset.EPISODE_ENDS
EPISODE_END_HELP = ("What an action chunk that reaches past an episode's last sample holds: the "
                    "last target (hold), or the target's final velocity continued, orientation "
                    "held (extend; for episodes that end in mid-motion, such as a scrape stroke "
                    "the task's success cuts off).")


def _policy_file_or_spec(value: str | None) -> str | None:
    """``--global-policy``: an existing file or a policy spec (fp_adapter.serving.policy_specs)."""
    from fp_adapter.serving.policy_specs import is_policy_spec

    if value is None or is_policy_spec(value) or os.path.isfile(value):
        return value
    raise click.BadParameter(f"{value!r}: no such file (nor ws://HOST:PORT, lerobot:PATH)",
                             param_hint="--global-policy")


# -- closed-loop model selection (fp_adapter.learning.model_selection) of train, train-global --
SELECT_OPTIONS = ("select_trials", "select_seed", "select_workers", "select_latency",
                  "select_local_latency", "select_max_seconds", "select_backend")


def _selection_options(f):
    """The ``--select-*`` options of ``train`` and ``train-global``."""
    for decorator in reversed((
            click.option("--select-every", type=click.IntRange(0, 100000), default=0,
                         show_default=True,
                         help="Choose the checkpoint by closed-loop success: every K epochs (and "
                              "after the last) a candidate goes to OUT/candidates/epoch_NNN; "
                              "after training each runs on validation seeds and the best "
                              "becomes the checkpoint in --out (0: no selection)."),
            click.option("--select-trials", type=click.IntRange(1, 10000), default=10,
                         show_default=True, help="Closed-loop trials per candidate."),
            click.option("--select-seed", type=int, default=10000, show_default=True,
                         help="Trial k of every candidate uses layout seed SEED + k; the seeds "
                              "must lie in the validation range 10000-19999 and miss the "
                              "demonstrations' seeds."),
            click.option("--select-workers", type=click.IntRange(1, 256), default=2,
                         show_default=True, help="Parallel trial processes per candidate."),
            click.option("--select-latency", type=click.FloatRange(0.0, 10.0), default=0.1,
                         show_default=True, help="Injected global inference latency (s)."),
            click.option("--select-local-latency", type=click.FloatRange(0.0, 1.0), default=0.005,
                         show_default=True, help="Injected local inference latency (s)."),
            click.option("--select-max-seconds", type=click.FloatRange(0.1, 600.0), default=None,
                         help="Cap on simulated seconds per trial [default: the task's "
                              "duration]."),
            click.option("--select-backend", default="pybullet", show_default=True,
                         help="Simulation backend of the selection trials."))):
        f = decorator(f)
    return f


def _selection_spec(ctx: click.Context, kind: str, params: dict, only: tuple[str, ...] = (),
                    **extra: object):
    """The :class:`~fp_adapter.learning.model_selection.SelectionSpec` of the ``--select-*`` options
    ``params`` (plus ``extra`` fields), or None without ``--select-every``; then any other
    ``--select-*`` option given (those of :data:`SELECT_OPTIONS` and ``only``) is a usage
    error rather than silently ignored."""
    from click.core import ParameterSource

    if not params["select_every"]:
        given = [name for name in (*SELECT_OPTIONS, *only)
                 if ctx.get_parameter_source(name) not in (ParameterSource.DEFAULT, None)]
        if given:
            raise click.UsageError(f"--{given[0].replace('_', '-')} needs --select-every K")
        return None
    from fp_adapter.learning.model_selection import SelectionSpec

    return SelectionSpec(kind=kind, every=params["select_every"], trials=params["select_trials"],
                         seed=params["select_seed"], workers=params["select_workers"],
                         latency_s=params["select_latency"],
                         local_latency_s=params["select_local_latency"],
                         backend=params["select_backend"],
                         max_seconds=params["select_max_seconds"], **extra)


def _run_selection(spec, out_dir: str, epochs: int, task: str, as_json: bool) -> dict:
    """Evaluate the candidates, install the best; the ``selection`` entry of the summary."""
    from fp_adapter.learning.model_selection import select_checkpoint, summary

    record = select_checkpoint(out_dir, spec, epochs, task, progress=not as_json)
    for c in record["candidates"]:
        if c["seed_warning"]:
            click.echo(f"fp-adapter: warning: selection, epoch {c['epoch']}: "
                       f"{c['seed_warning']}", err=True)
    return summary(record, out_dir)


def _selection_line(sel: dict) -> str:
    return (f"epoch {sel['chosen_epoch']} of " + ", ".join(
        f"{c['epoch']} (final {100 * c['final']:.1f}%, stages {c['mean_stages']:.2f})"
        for c in sel["candidates"]) + f"; {sel['file']}")


@cli.command("train-global")
@click.argument("demos", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Checkpoint directory (model.pt + config.json, written atomically; a "
                   "loss-curve PNG beside them).")
@click.option("--epochs", type=click.IntRange(1, 10000), default=30, show_default=True)
@click.option("--batch-size", type=click.IntRange(1, 4096), default=64, show_default=True)
@click.option("--lr", type=click.FloatRange(0.0, 1.0, min_open=True), default=1e-3,
              show_default=True)
@click.option("--horizon", type=click.IntRange(1, 100), default=10, show_default=True,
              help="Waypoints per chunk.")
@click.option("--action-dt", type=click.FloatRange(0.01, 1.0), default=0.1, show_default=True,
              help="Seconds between waypoints (horizon x action-dt = the chunk's span).")
@click.option("--image-size", type=click.IntRange(16, 256), default=64, show_default=True,
              help="Square input resolution (images are resized to it).")
@click.option("--camera", default="global", show_default=True,
              help="Input camera(s) of the demos, several joined by '+' (e.g. global+wrist: "
                   "one convolution tower each).")
@click.option("--threads", type=click.IntRange(1, 64), default=2, show_default=True,
              help="Torch CPU threads.")
@click.option("--val-fraction", type=click.FloatRange(0.0, 0.5), default=0.1, show_default=True,
              help="Fraction of episodes held out for the validation loss.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--targets", type=TARGETS, default="commanded", show_default=True, help=TARGETS_HELP)
@click.option("--episode-end", type=EPISODE_END, default="hold", show_default=True,
              help=EPISODE_END_HELP)
@click.option("--model", "model_kind", type=click.Choice(["vision", "vision-force", "foar"]),
              default="vision", show_default=True,
              help="vision: vision-global; vision-force: vision-force-global (+ wrench history); "
                   "foar: foar-global (wrench history gated by a contact predictor); "
                   "fp_adapter/learning/force_global_policy.py.")
@click.option("--wrench-window", type=click.IntRange(1, 1000), default=10, show_default=True,
              help="vision-force / foar: wrench-history bins, each ACTION_DT s (10 x 0.1 s: "
                   "the last 1 s at 10 Hz).")
@click.option("--contact-threshold", type=click.FloatRange(0.0, 1000.0, min_open=True),
              default=1.0, show_default=True,
              help="foar: contact label where the force norm exceeds this (N) between one bin "
                   "before the image and the chunk's end.")
@_selection_options
@click.option("--select-method", type=click.Choice(["global", "global+scheduler"]),
              default="global", show_default=True,
              help="How the candidates run: the vision policy alone (sequential) or with the "
                   "scheduler.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object.")
@click.pass_context
def train_global_cmd(ctx: click.Context, demos: str, out: str, epochs: int, batch_size: int,
                     lr: float, horizon: int, action_dt: float, image_size: int, camera: str,
                     threads: int, val_fraction: float, seed: int, targets: str,
                     episode_end: str, model_kind: str,
                     wrench_window: int, contact_threshold: float, select_method: str,
                     as_json: bool, **select: object) -> None:
    """Train the reference vision-only global policy on the demonstrations in DEMOS.

    Global camera image + TCP pose -> a chunk of HORIZON absolute TCP poses ACTION_DT s apart
    (position control only); its penultimate feature is the global feature phi. Run it with
    `fp-adapter wrap plugins/vision_global.py --option checkpoint=OUT`. Without --select-every
    OUT holds the weights of the best validation loss; with it, the candidate with the best
    closed-loop success on validation seeds (fp_adapter/learning/model_selection.py; the record is in
    OUT/config.json's `selection` and OUT/selection.json). JSON keys: out, episodes, samples,
    epochs, train_loss, val_loss, wall_s, loss_png, params, targets, selection (with
    --select-every: chosen_epoch, seeds, method, policy, file, candidates [{epoch, final,
    mean_stages}]). --model vision-force / foar train the force-aware baselines (plug-ins
    vision-force-global / foar-global; extra JSON keys model, wrench_window_s, contact_fraction,
    val_contact_accuracy); they have no --select-every yet.
    """
    from click.core import ParameterSource

    from fp_adapter.learning.vision_policy import TrainSettings, train_vision_policy

    _check_output_dir(out)
    if model_kind == "vision":
        given = [n for n in ("wrench_window", "contact_threshold")
                 if ctx.get_parameter_source(n) not in (ParameterSource.DEFAULT, None)]
        if given:
            raise click.UsageError(f"--{given[0].replace('_', '-')} needs --model vision-force "
                                   f"or foar")
    elif select["select_every"]:
        raise click.UsageError(f"--select-every is not supported with --model {model_kind} "
                               f"(closed-loop selection runs vision-global only)")
    else:
        from fp_adapter.learning.force_global_policy import ForceSettings, train_force_policy

        _emit(train_force_policy(demos, out, TrainSettings(
            epochs=epochs, batch_size=batch_size, lr=lr, horizon=horizon, action_dt=action_dt,
            image_size=image_size, camera=camera, threads=threads, val_fraction=val_fraction,
            seed=seed, targets=targets, episode_end=episode_end),
            ForceSettings(kind=model_kind, window=wrench_window, contact_n=contact_threshold),
            progress=not as_json), as_json)
        return
    sel = _selection_spec(ctx, "global", select, ("select_method",), method=select_method)
    if sel is not None:
        from fp_adapter.data.reader import list_episodes
        from fp_adapter.learning.model_selection import prepare

        paths = list_episodes(demos, required=True)
        sel_task = prepare(sel, paths)
    rep = train_vision_policy(demos, out, TrainSettings(
        epochs=epochs, batch_size=batch_size, lr=lr, horizon=horizon, action_dt=action_dt,
        image_size=image_size, camera=camera, threads=threads, val_fraction=val_fraction,
        seed=seed, targets=targets, episode_end=episode_end),
        progress=not as_json, candidate_every=0 if sel is None else sel.every)
    if sel is not None:
        rep["selection"] = _run_selection(sel, out, epochs, sel_task, as_json)
        if not as_json:
            rep["selection"] = _selection_line(rep["selection"])
    _emit(rep, as_json)


@cli.command("train")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Checkpoint directory: config.json, model.safetensors, train_state.*, "
                   "metrics.json, loss_curves.png.")
@click.option("--epochs", type=click.IntRange(1, 100000), default=10, show_default=True)
@click.option("--batch-size", type=click.IntRange(1, 65536), default=64, show_default=True,
              help="Samples per optimiser step (per process under torchrun).")
@click.option("--resume", is_flag=True,
              help="Continue the run in --out from its last finished epoch.")
@click.option("--labels", "label_method", default="adaptive", show_default=True,
              help="Label method to learn from (/labels/<method> of every episode).")
@click.option("--val-fraction", type=click.FloatRange(0.0, 0.9), default=0.2, show_default=True,
              help="Fraction of the episodes held out for validation (seeded split).")
@click.option("--lr", type=click.FloatRange(min=0.0, min_open=True), default=1e-4,
              show_default=True, help="AdamW peak learning rate (cosine to 0).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(1, 256), default=2, show_default=True,
              help="CPU threads (ignored on CUDA).")
@click.option("--global-policy", "global_file", callback=lambda c, p, v: _policy_file_or_spec(v),
              default=None,
              help="Global-policy plug-in file (or ws://HOST:PORT, lerobot:PATH) whose phi "
                   "conditions the local policy (frozen; run on every global frame of the "
                   "demos). Default: the adapter's derived phi.")
@click.option("--global-option", "global_options", multiple=True, metavar="KEY=VALUE",
              help="Option for the global policy's factory (repeatable), as in `wrap --option`.")
@click.option("--history", type=click.IntRange(1, 500), default=32, show_default=True,
              help="Proprioception and wrench history of the network, in 20 ms steps (32: the "
                   "last 0.64 s).")
@click.option("--targets", type=TARGETS, default="commanded", show_default=True, help=TARGETS_HELP)
@click.option("--episode-end", type=EPISODE_END, default="hold", show_default=True,
              help=EPISODE_END_HELP)
@_selection_options
@click.option("--select-policy", default=None,
              help="Global policy the candidates run with (method force-policy): a plug-in "
                   "FILE.py, an installed name or a reference plug-in [default: the "
                   "--global-policy file with its --global-option values, whose phi the local "
                   "policy needs; else scripted-privileged].")
@click.option("--select-option", "select_options", multiple=True, metavar="KEY=VALUE",
              help="Option for --select-policy's factory (repeatable; not with "
                   "--global-policy).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (no progress bar).")
@click.pass_context
def train_cmd(ctx: click.Context, directory: str, out_dir: str, epochs: int, batch_size: int,
              resume: bool, label_method: str, val_fraction: float, lr: float, seed: int,
              threads: int, global_file: str | None, global_options: tuple[str, ...],
              history: int, targets: str, episode_end: str, select_policy: str | None,
              select_options: tuple[str, ...],
              as_json: bool, **select: object) -> None:
    """Train the local force policy on the labelled demonstrations in DIRECTORY.

    Episodes are split by episode into training and validation; normalisation statistics come
    from the training split and are saved with the weights. Every epoch writes the checkpoint
    (safetensors + config.json), the validation metrics and loss_curves.png into --out. Runs on
    the CPU by default; under `torchrun --nproc_per_node N` it trains with DDP (one GPU each
    when there are GPUs). Prints the validation metrics of the last epoch (mask accuracy per
    axis, force-axis angle error, reference-force error, action error) and the wall time.
    With --select-every K the checkpoint in --out is instead the candidate (every K epochs and
    the last) with the best closed-loop success on validation seeds
    (fp_adapter/learning/model_selection.py; the record is in config.json's `selection` and
    --out/selection.json; JSON key selection: chosen_epoch, seeds, method, policy, file,
    candidates [{epoch, final, mean_stages}]).
    """
    import os

    # Idle OpenMP threads sleep instead of spinning: with the other core busy, spinning threads
    # slow training ~3x (measured). Only effective before torch is first imported.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from fp_adapter.evaluation.wrap import parse_options
    from fp_adapter.learning.training import TrainConfig, dist_env, train

    _check_output_dir(out_dir)
    sel = None
    if select["select_every"]:
        from fp_adapter.data.reader import list_episodes
        from fp_adapter.learning.model_selection import (
            check_resumed_candidates,
            local_selection_policy,
            prepare,
        )

        policy, opts = local_selection_policy(
            select_policy, global_file, parse_options(global_options),
            parse_options(select_options))
        sel = _selection_spec(ctx, "local", select, policy=policy, options=opts)
        sel_task = prepare(sel, list_episodes(directory, required=True))
        if resume:
            check_resumed_candidates(out_dir, epochs, sel.every)
    else:
        _selection_spec(ctx, "local", select, ("select_policy", "select_options"))
    phi_source = None
    if global_file is not None:
        from fp_adapter.data.reader import list_episodes, load_episode
        from fp_adapter.evaluation.run_spec import RunSpec, build_policy
        from fp_adapter.learning.local_dataset import PolicyPhi

        eps = list_episodes(directory, required=True)
        first = load_episode(eps[0])
        cand, _, _, _, adapter = build_policy(RunSpec(
            task=first.task, backend=first.backend, policy=global_file,
            options=parse_options(global_options), seed=seed))
        phi_source = PolicyPhi(adapter, f"{global_file}: {cand.describe()}")
    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, val_fraction=val_fraction,
                      seed=seed, threads=threads, label_method=label_method, targets=targets,
                      episode_end=episode_end)
    from fp_adapter.learning.local_network import LocalPolicyConfig

    res = train(directory, out_dir, cfg, LocalPolicyConfig(history=history), resume=resume,
                progress=not as_json,
                phi_source=phi_source, candidate_every=0 if sel is None else sel.every)
    if sel is not None and dist_env()[1] == 0:  # one selection: on rank 0 under torchrun
        res["selection"] = _run_selection(sel, out_dir, epochs, sel_task, as_json)
    if as_json:
        click.echo(json.dumps(res))
        return
    v = res["final_val"]
    summary = {k: res[k] for k in ("out", "epochs", "steps", "params", "train_episodes",
                                   "val_episodes", "train_samples", "val_samples", "wall_s")}
    for k in ("mask_acc", "mask_acc_min", "force_axis_err_deg_median", "force_err_rel",
              "action_pos_err_mm"):
        if k in v:
            summary[f"val.{k}"] = v[k]
    if "selection" in res:
        summary["selection"] = _selection_line(res["selection"])
    _emit(summary, False)


@bench.command("local-policy")
@click.option("--ckpt", type=click.Path(exists=True, file_okay=False), default=None,
              help="Checkpoint directory [default: an untrained network of the default size, "
                   "which costs the same].")
@click.option("--steps", type=click.IntRange(50, 10**6), default=1500, show_default=True,
              help="Timed 50 Hz steps (after 50 warm-up steps).")
@click.option("--threads", type=click.IntRange(1, 256), default=1, show_default=True,
              help="torch intra-op threads (the default of wrap / eval).")
@click.option("--loaded", is_flag=True,
              help="Also measure 1 and 2 threads on a quiet machine and with a PyBullet rollout "
                   "running in another process (key 'load'; adds about a minute).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_local_policy_cmd(ckpt: str | None, steps: int, threads: int, loaded: bool,
                           as_json: bool) -> None:
    """Per-step latency of the local force policy at 50 Hz, batch 1, on THREADS CPU threads.

    Each step is a whole LocalPolicy call; the wrist CNN runs only when a new 15 Hz frame (or a
    new phi, every 0.5 s) arrives. Prints step_ms_p50, step_ms_p95, period_ms (20) and
    ratio = p95 / period (goal <= 0.25), with the CNN / non-CNN step medians and the load average.
    With --loaded, 'load' holds p50 / p95 for 1 and 2 threads, idle and beside a rollout, and
    best_loaded_threads (what the default thread count was chosen from).
    """
    from fp_adapter.evaluation.benchmarks import bench_local_policy, bench_local_policy_load

    res = bench_local_policy(ckpt, steps=steps, threads=threads)
    if loaded:
        res["load"] = bench_local_policy_load(ckpt, steps=steps)
    _emit(res, as_json)
