"""The commands that run and report trials: ``wrap``, ``eval`` and ``report``, with the run
options they share (:class:`fp_adapter.evaluation.run_spec.RunSpec`)."""

from __future__ import annotations

import json
import sys

import click

from fp_adapter.cli.group import (
    _check_new_dir,
    _check_output_dir,
    _check_output_file,
    cli,
)
from fp_adapter.evaluation.results import TrialResult, json_default
from fp_adapter.methods import RUN_METHODS
from fp_adapter.runtime.router import ROUTERS

RUN_METHOD_CHOICE = click.Choice(RUN_METHODS)


# -- the options of a run (fp_adapter.evaluation.run_spec.RunSpec), shared by wrap and eval ----
def _run_options(f):
    """The options of ``wrap`` and ``eval`` that describe the run itself (every field of
    :class:`~fp_adapter.evaluation.run_spec.RunSpec` but the policy, the trial count and the
    executor)."""
    for decorator in reversed((
            click.option("--task", default="push-and-flip", show_default=True,
                         help="Task name (see `fp-adapter tasks`); 'flip' = push-and-flip."),
            click.option("--backend", default="pybullet", show_default=True,
                         help="Simulation backend (pybullet, sapien, or a plug-in's)."),
            click.option("--option", "options", multiple=True, metavar="KEY=VALUE",
                         help="Passed to the policy's factory (PolicyContext.options); "
                              "repeatable."),
            click.option("--local", "local_ckpt", default=None, metavar="CKPT",
                         help="Local force policy checkpoint (`fp-adapter train`): method "
                              "force-policy."),
            click.option("--method", type=RUN_METHOD_CHOICE, default=None,
                         help="global: the global policy alone, sequential execution; "
                              "global+scheduler; force-policy [default: force-policy with "
                              "--local, else global+scheduler]."),
            click.option("--seed", type=int, default=20000, show_default=True,
                         help="Trial k uses layout seed SEED + k (held-out test seeds by "
                              "default; a warning when they overlap the demonstrations of a "
                              "trained component in use)."),
            click.option("--variant", default="default", show_default=True,
                         help="Object variant of the task (generalisation; see `fp-adapter "
                              "tasks --json`)."),
            click.option("--push", "push_force", default=None, metavar="FX,FY,FZ",
                         help="Scripted external push on the arm during contact (N, world "
                              "axes)."),
            click.option("--push-duration", type=click.FloatRange(0.001, 60.0), default=0.5,
                         show_default=True, help="s"),
            click.option("--push-delay", type=click.FloatRange(0.0, 60.0), default=0.5,
                         show_default=True, help="s after the trigger"),
            click.option("--push-trigger", default="contact", show_default=True,
                         help="contact, phase:<name> or time"),
            click.option("--push-link", default=None,
                         help="Robot link pushed [default: a forearm link]."),
            click.option("--latency", "latency_s", type=click.FloatRange(0.0, 10.0), default=None,
                         help="Inject the global inference latency (s) on the simulated clock "
                              "[default: the measured wall time of each call]."),
            click.option("--local-latency", "local_latency_s", type=click.FloatRange(0.0, 1.0),
                         default=None, help="Inject the local inference latency (s) [default: "
                                            "measured]."),
            click.option("--deadline", "deadline_s",
                         type=click.FloatRange(0.0, 600.0, min_open=True), default=1.0,
                         show_default=True,
                         help="Validation deadline (s) of the first inference."),
            click.option("--image-size", type=click.IntRange(16, 1024), default=None,
                         help="Square camera renders in px [default: the policy's image_size, "
                              "else 128]."),
            click.option("--max-seconds", type=click.FloatRange(0.1, 600.0), default=None,
                         help="Cap on simulated seconds per trial [default: the task's "
                              "duration]."),
            click.option("--demos", type=click.Path(exists=True, file_okay=False), default=None,
                         help="Demonstrations whose contact-force band the plots and "
                              "in_band_fraction use."),
            click.option("--router", type=click.Choice(list(ROUTERS)),
                         default="contact-gated", show_default=True,
                         help="contact-gated: no force axes while the measured contact force is "
                              "below the gate (a departure from the paper, see "
                              "docs/evaluation.md); paper: the mask alone (the ablation); "
                              "global-motion: contact-gated, and under local authority the "
                              "global policy's chunks keep the motion axes (the local policy "
                              "sets frame, mask and wrench)."),
            click.option("--contact-gate", "contact_gate_n",
                         type=click.FloatRange(0.0, 500.0, min_open=True), default=None,
                         help="Gate of the contact-gated router (N) [default: 1]."),
            click.option("--stiffness", default=None, metavar="K1,...,K6",
                         help="Override the task's Cartesian impedance (N/m x3, N*m/rad x3, TCP "
                              "axes)."),
            click.option("--max-contact-wrench", default=None, metavar="W1,...,W6",
                         help="Override the task's max contact wrench (N x3, N*m x3, "
                              "force-frame axes)."),
            click.option("--force-axis-speed", default=None, metavar="V,W",
                         help="Override the task's force-axis speed cap (m/s, rad/s)."),
            click.option("--video", is_flag=True, help="Save an annotated mp4 per trial."))):
        f = decorator(f)
    return f


def _run_spec(policy: str | None, policy_name: str | None, trials: int, run: dict,
              workers: int = 1, executor: str = "local"):
    """The :class:`~fp_adapter.evaluation.run_spec.RunSpec` of the :func:`_run_options` values
    ``run``."""
    from fp_adapter.evaluation.run_spec import RunSpec, parse_options

    disturbance = None
    if run["push_force"] is not None:
        try:
            force = tuple(float(x) for x in run["push_force"].split(","))
        except ValueError:
            raise click.BadParameter(f"{run['push_force']!r}: expected FX,FY,FZ in N",
                                     param_hint="--push") from None
        disturbance = {"force": force, "duration_s": run["push_duration"],
                       "delay_s": run["push_delay"], "trigger": run["push_trigger"]}
        if run["push_link"]:
            disturbance["link"] = run["push_link"]
    return RunSpec(
        task=run["task"], policy=policy, policy_name=policy_name, method=run["method"],
        backend=run["backend"], local=run["local_ckpt"], trials=trials, seed=run["seed"],
        workers=workers, executor=executor, variant=run["variant"],
        options=parse_options(run["options"]), latency_s=run["latency_s"],
        local_latency_s=run["local_latency_s"], deadline_s=run["deadline_s"],
        image_size=run["image_size"], max_seconds=run["max_seconds"], disturbance=disturbance,
        demos=run["demos"], video=run["video"], contact_gate_n=run["contact_gate_n"],
        router=run["router"],
        controller_limits=_limit_overrides(run["stiffness"], run["max_contact_wrench"],
                                           run["force_axis_speed"]))


def _write_eval(res: dict, out_dir: str, overwrite: bool) -> dict:
    """Write an evaluation's files (:func:`fp_adapter.evaluation.eval_runs.write_results`) and warn on
    stderr about overlapping seeds and a renamed result."""
    from fp_adapter.evaluation.eval_runs import write_results

    written = write_results(res, out_dir, overwrite=overwrite)
    if "renamed_from" in written:
        click.echo(f"fp-adapter: warning: {written['renamed_from']} exists: wrote "
                   f"{written['result']} instead (--overwrite replaces it)", err=True)
    return written


@cli.command("wrap")
@click.argument("file", required=False)
@click.option("--policy", "policy_name", default=None,
              help="Which policy of FILE to run (when it has several), or, without FILE, the "
                   "name of an installed policy.")
@click.option("--trials", type=click.IntRange(1, 10000), default=1, show_default=True)
@_run_options
@click.option("--save-plugin", type=click.Path(file_okay=False), default=None,
              help="Validate FILE, then write an installable plug-in package (pyproject with the "
                   "fp_adapter entry point) into this directory instead of running trials.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Also write the result files as `fp-adapter eval` does (JSON, traces, plots, "
                   "videos) [default: none; --video needs it].")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def wrap_cmd(file: str | None, policy_name: str | None, trials: int, save_plugin: str | None,
             out_dir: str | None, as_json: bool, **run: object) -> None:
    """Run the policy in FILE as the global plug-in of TASK and print stage-wise results.

    FILE is a plug-in file: it implements the hook fp_register_global_policies, or holds one
    object of a supported shape (reset() + __call__(obs); LeRobot-style select_action /
    predict_action_chunk; an infer(obs) client; a function of obs). The policy is validated on
    one observation first (deadline, chunk shape, finite values, increasing time stamps), then
    runs at 1 kHz through the scheduler and the hybrid controller; with --local the local force
    policy joins it (method force-policy). The trials are a one-worker `fp-adapter eval` with the
    same options; JSON keys those of the evaluation's result (fp_adapter.evaluation.results.EvalResult).
    """
    if save_plugin is not None:
        _check_new_dir(save_plugin, "--save-plugin")
    if out_dir is not None:
        _check_output_dir(out_dir)
    elif run["video"]:
        raise click.UsageError("--video needs --out DIR (where the mp4 files go)")
    from fp_adapter.evaluation.eval_runs import drop_arrays
    from fp_adapter.evaluation.wrap import wrap

    spec = _run_spec(file if file is not None else policy_name,
                     policy_name if file is not None else None, trials, run)
    done = [0]

    def on_trial(r: TrialResult) -> None:
        done[0] += 1
        if not as_json:
            st = ", ".join(f"{n} {v:g}" for n, v in r.stages.items())
            click.echo(f"trial {done[0]}/{trials} (seed {r.seed}): {st}; "
                       f"{r.sim_s:.1f} s simulated in {r.wall_s:.1f} s", err=True)

    res = wrap(spec, save_plugin=save_plugin, on_trial=on_trial)
    if "package" not in res:
        if out_dir is not None:
            res["files"] = _write_eval(res, out_dir, overwrite=False)
        else:
            drop_arrays(res)
    if res.get("seed_warning"):
        click.echo(f"fp-adapter: warning: {res['seed_warning']}", err=True)
    if as_json:
        click.echo(json.dumps(res, default=json_default))
        return
    if "package" in res:
        click.echo(f"validated {res['policy']} ({res['plugin']}): {res['validation']}")
        click.echo(f"wrote {res['package']}; install with: {res['install']}")
        return
    priv = " (PRIVILEGED: reads simulator state)" if res["privileged"] else ""
    click.echo(f"policy: {res['policy']}{priv} from {res['plugin']}")
    click.echo(f"method: {res['method']} ({res['note']})")
    click.echo(f"task: {res['task']} on {res['backend']}, {res['trials']} trial(s) from seed "
               f"{res['seed']}")
    click.echo("stages: " + ", ".join(f"{n} {v:.2f}" for n, v in res["stages"].items())
               + f"; final {res['final']:.2f}; success rate {res['success_rate']:.2f}")
    skip = {"task", "backend", "method", "policy", "privileged", "trials", "seed", "stages",
            "final", "success_rate", "per_trial", "note", "plugin", "validation",
            "seed_warning"}
    for k, v in res.items():
        if k not in skip:
            click.echo(f"{k}: {v}")


@cli.command("eval")
@click.option("--policy", required=True,
              help="Global policy: a plug-in FILE.py, an installed policy's name, or a reference "
                   "plug-in: scripted-privileged, vision-global, vision-force-global, "
                   "foar-global.")
@click.option("--policy-name", default=None, help="Which policy of the file, when it has several.")
@click.option("--trials", type=click.IntRange(1, 10000), default=10, show_default=True)
@click.option("--workers", type=click.IntRange(1, 256), default=1, show_default=True,
              help="Parallel trial processes (or Ray actors).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local",
              show_default=True, help="local: processes on this machine; ray: a Ray cluster "
                                      "(pip install 'fp-adapter[ray]'; RAY_ADDRESS).")
@_run_options
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="results",
              show_default=True, help="Results directory (JSON, traces, plots, videos).")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing result of the same name [default: keep it and write this "
                   "one as <name>__run2.json, with a warning].")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def eval_cmd(policy: str, policy_name: str | None, trials: int, workers: int, executor: str,
             out_dir: str, overwrite: bool, as_json: bool, **run: object) -> None:
    """Evaluate METHOD on TASK: stage-wise success over TRIALS held-out seeds, in parallel.

    Writes OUT/<task>__<backend>__<method>__<policy>[...].json (<policy>: the reference or
    installed name, or the plug-in file's stem; never overwritten without --overwrite; keys:
    those of fp_adapter.evaluation.results.EvalResult: task, backend, method, policy, policy_label,
    phi_source, seed_warning, global_inference_failures, local_inference_errors,
    local_latency_ms, trials, seed, stage_names, stages (accumulated stage-wise success, half
    credit as the paper), final, ci95 (95% CI per stage, as the paper's supplementary table),
    success_rate, pushed_distance_cm (+ _std, _max; flip), max_contact_force_n, faults,
    scheduler_faults, free_space_engagements, controller_limits (the task's impedance, max
    contact wrench and speed cap, or the --stiffness / --max-contact-wrench / --force-axis-speed
    overrides), router, contact_gate_n, local_authority_fraction, local, local_labels,
    local_train_backend, variant, disturbance, in_band_fraction (with --demos), per_trial,
    command), a 50 Hz trace per trial, a force-profile plot and, with --video, an mp4 per trial.
    `fp-adapter report OUT` turns a directory of results into the paper's tables.
    """
    from fp_adapter.evaluation.eval_runs import run_eval, stage_line, summary_view

    _check_output_dir(out_dir)
    spec = _run_spec(policy, policy_name, trials, run, workers, executor)
    bar = None
    if not as_json:
        from tqdm import tqdm

        bar = tqdm(total=trials, desc=f"{spec.task} {spec.method}", unit="trial",
                   file=sys.stderr)

    def on_trial(r: TrialResult) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"seed {r.seed}: " + " ".join(
                f"{n} {v:g}" for n, v in r.stages.items()))

    try:
        res = run_eval(spec, on_trial)
    finally:
        if bar is not None:
            bar.close()
    written = _write_eval(res, out_dir, overwrite)
    if res.get("seed_warning"):
        click.echo(f"fp-adapter: warning: {res['seed_warning']}", err=True)
    if as_json:
        click.echo(json.dumps({**summary_view(res), "files": written}))
        return
    click.echo(stage_line(res))
    click.echo(f"wrote {written['result']}" + (f", {written['plot']}" if "plot" in written
                                                 else ""))


def _limit_overrides(stiffness: str | None, max_contact_wrench: str | None,
                     force_axis_speed: str | None) -> dict | None:
    """The ``RunSpec.controller_limits`` of the run options (None: the task's limits)."""
    out = {}
    for opt, key, value in (("--stiffness", "stiffness", stiffness),
                            ("--max-contact-wrench", "max_contact_wrench", max_contact_wrench),
                            ("--force-axis-speed", "max_force_axis_speed", force_axis_speed)):
        if value is None:
            continue
        try:
            out[key] = [float(x) for x in value.split(",")]
        except ValueError:
            raise ValueError(f"{opt} {value!r}: expected comma-separated numbers") from None
    return out or None


@cli.command("report")
@click.argument("results_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="Markdown file [default: RESULTS_DIR/report.md].")
@click.option("--plots/--no-plots", default=True, show_default=True,
              help="Also write RESULTS_DIR/plots/final_success.png.")
def report_cmd(results_dir: str, out_path: str | None, plots: bool) -> None:
    """Turn the `fp-adapter eval` results in RESULTS_DIR into the paper-style tables (Table II,
    final success with 95% CI, pushed distance, scheduler, IF ablation, contact robustness,
    generalisation, cross-simulator) as markdown, each row with the command that produced it."""
    from pathlib import Path

    from fp_adapter.evaluation.report import load_results, write_report

    out = Path(out_path) if out_path else Path(results_dir) / "report.md"
    _check_output_file(out)
    if plots:
        _check_output_dir(Path(results_dir) / "plots", "RESULTS_DIR/plots")
    path = write_report(results_dir, out)
    click.echo(f"wrote {path}")
    if plots:
        from fp_adapter.evaluation.plots import plot_stage_bars

        png = Path(results_dir) / "plots" / "final_success.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        png = plot_stage_bars(load_results(results_dir), png)
        click.echo(f"wrote {png}")
