"""The commands on demonstrations: ``tasks``, ``inspect``, ``plot``, ``label``, ``plot-frames`` and
``export lerobot`` (``collect``, which runs a simulated task's scripted expert, is the simulator
plug-in's: ``fp_adapter_sims.plugin``)."""

from __future__ import annotations

import json
import sys

import click

from fp_adapter.cli.group import (
    _check_new_dir,
    _check_output_dir,
    _check_output_file,
    _emit,
    cli,
)
from fp_adapter.methods import FRAME_METHODS


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def tasks(as_json: bool) -> None:
    """List the tasks, their stages, tools, force bands, object variants (`eval --variant`) and
    aliases (accepted by every command that takes a task).

    JSON: {task: {stages, half_credit, tool, force_band_n, duration_s, variants: {name:
    overrides}, aliases}}."""
    from fp_adapter.plugins.manager import registrations

    regs = registrations("tasks")
    classes = {name: reg.factory for name, reg in regs.items()}
    aliases = {name: sorted(reg.extra.get("aliases", ())) for name, reg in regs.items()}
    if as_json:
        click.echo(json.dumps({name: {
            "stages": list(cls.stages), "half_credit": list(cls.half_credit),
            "tool": cls.tool.name, "force_band_n": list(cls.force_band_n),
            "duration_s": cls.duration_s, "variants": cls.variants, "aliases": aliases[name]}
            for name, cls in sorted(classes.items())}, default=str))
        return
    for name, cls in sorted(classes.items()):
        extra = sorted(set(cls.variants) - {"default"})
        click.echo(f"{name:>14}: stages {', '.join(cls.stages)}; tool {cls.tool.name}; "
                   f"force band {cls.force_band_n[0]:g}-{cls.force_band_n[1]:g} N"
                   + (f"; variants {', '.join(extra)}" if extra else "")
                   + (f"; alias {', '.join(aliases[name])}" if aliases[name] else ""))


@cli.command("inspect")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--verify", is_flag=True,
              help="Also read every dataset, check every checksum and decode every image; exit "
                   "2 naming file and field when anything is wrong.")
@click.option("--clean", is_flag=True,
              help="First remove stale temp files and claims (their writer is gone, or they are "
                   "older than --stale-after).")
@click.option("--stale-after", "stale_after_s", type=click.FloatRange(1.0, min_open=False),
              default=3600.0, show_default=True, help="s; with --clean.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def inspect_cmd(directory: str, verify: bool, clean: bool, stale_after_s: float,
                as_json: bool) -> None:
    """Summarise the demonstration episodes in DIRECTORY.

    Episode count, success rate, per-stream rates measured from the timestamps (median over
    episodes of (n - 1) / duration) and durations, parameter ranges, mean stage values, invalid
    files (each with its error, naming file and field), duplicate seeds (the same demonstration
    twice) and temp files of interrupted writes. JSON keys include episodes, success_rate,
    streams (each with rate_hz), duplicate_seeds, temp_files, cleaned (with --clean) and verify
    (with --verify: ok, problems [{file, field, error}], unchecked [{file, reason}] for files of
    schema 1, which record no checksums).
    """
    from pathlib import Path

    from fp_adapter.data.inspection import inspect_dir
    from fp_adapter.data.recording_safety import clean_stale, verify_dir

    cleaned = clean_stale(directory, stale_after_s) if clean else None
    rep = inspect_dir(directory)
    if cleaned is not None:
        rep["cleaned"] = cleaned
    if verify:
        rep["verify"] = verify_dir(directory)
    failed = verify and not rep["verify"]["ok"]
    if as_json:
        click.echo(json.dumps(rep))
        if failed:
            sys.exit(2)  # like doctor: the exit status is the verdict
        return
    sr = rep["success_rate"]
    click.echo(f"episodes: {rep['episodes']} valid of {rep['files']} files, success rate "
               f"{'-' if sr is None else f'{100 * sr:.1f}%'}")
    click.echo("tasks: " + ", ".join(f"{k} x{v}" for k, v in rep["tasks"].items())
               + "; backends: " + ", ".join(f"{k} x{v}" for k, v in rep["backends"].items()))
    click.echo(f"{'stream':<24}{'rate_hz':>10}{'duration_s min/med/max':>28}{'max_gap_s':>11}")
    for name, st in rep["streams"].items():
        d = st["duration_s"]
        rate = "-" if st["rate_hz"] is None else f"{st['rate_hz']:.3f}"
        gap = "-" if st["max_gap_s"] is None else f"{st['max_gap_s']:.4f}"
        click.echo(f"{name:<24}{rate:>10}{d['min']:>10.3f}{d['median']:>9.3f}{d['max']:>9.3f}"
                   f"{gap:>11}")
    for name, p in rep["parameters"].items():
        rng = f"{p['min']:g} .. {p['max']:g}" if "min" in p else ", ".join(p["values"])
        click.echo(f"  parameter {name}: {rng}")
    if rep["stages"]:
        click.echo("stages (mean): " + ", ".join(f"{k} {v:.2f}" for k, v in rep["stages"].items()))
    for bad in rep["invalid"]:
        click.echo(f"invalid: {bad['error']}")
    for dup in rep["duplicate_seeds"]:
        click.echo(f"duplicate seed: {dup['task']} seed {dup['seed']} in {', '.join(dup['files'])}")
    for name in rep.get("cleaned") or []:
        click.echo(f"removed stale file: {name}")
    for tmp in rep["temp_files"]:
        click.echo(f"temp file (being written, or of an interrupted write): {tmp}")
    if verify:
        v = rep["verify"]
        for note in v["unchecked"]:
            click.echo(f"no checksums: {note['file']}: {note['reason']}")
        for pr in v["problems"]:
            click.echo(f"problem: {Path(directory) / pr['file']}: {pr['field']}: {pr['error']}")
        verdict = "ok" if v["ok"] else f"{len(v['problems'])} problems"
        click.echo(f"verify: {v['verified']} of {v['files']} files verified, {v['frames']} frames "
                   f"decoded: {verdict}")
        if failed:
            sys.exit(2)  # like doctor: the exit status is the verdict
    for old in rep["without_command_stream"]:
        click.echo(f"note: {old['file']}: {old['note']}")


@cli.command("plot")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--episode", "index", type=click.IntRange(min=0), required=True,
              help="0-based index K in the sorted episode list of DIRECTORY.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="PNG file to write.")
def plot_cmd(directory: str, index: int, out: str) -> None:
    """Plot force, TCP twist and the stage timeline of one episode of DIRECTORY to a PNG."""
    _check_output_file(out)
    from fp_adapter.data.plots import plot_episode
    from fp_adapter.data.reader import list_episodes

    episodes = list_episodes(directory)
    if index >= len(episodes):
        raise click.BadParameter(f"{directory} has {len(episodes)} episode files",
                                 param_hint="--episode")
    click.echo(str(plot_episode(episodes[index], out)))


@cli.group("export")
def export_group() -> None:
    """Write demonstrations in other ecosystems' formats."""


@export_group.command("lerobot")
@click.argument("demos", type=click.Path(exists=True, file_okay=False))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--fps", type=click.IntRange(1, 1000), default=10, show_default=True,
              help="Frames per s (LeRobot has one rate for every feature).")
@click.option("--action-dt", type=click.FloatRange(0.0, 10.0, min_open=True), default=0.1,
              show_default=True, help="s from a frame to its action (a multiple of 1/fps).")
@click.option("--labels", default="auto", show_default=True,
              help="Label method exported as fp.if.* (auto: adaptive when every episode has "
                   "it; none: no labels).")
@click.option("--repo-id", default="fp_adapter/demos", show_default=True,
              help="The dataset's repo_id in its metadata.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def export_lerobot_cmd(demos: str, out: str, fps: int, action_dt: float, labels: str,
                       repo_id: str, as_json: bool) -> None:
    """Export the episodes in DEMOS as a LeRobotDataset v3 in OUT (new), with LeRobot's own
    dataset library (pip install 'fp-adapter[lerobot]').

    observation.state = TCP pose [x, y, z, qw, qx, qy, qz] (one quaternion hemisphere) +
    gripper; observation.environment_state = the wrench; observation.images.<camera>; action =
    the commanded TCP pose at t + ACTION_DT (absolute) + gripper; fp.wrench_window = the 1 kHz
    wrench of each frame's interval; fp.camera.*, fp.if.* (labels), fp.t; episode metadata
    (seed, success, stages) and the conventions in OUT/meta/fp_adapter.json. JSON keys: out,
    episodes, frames, fps, action_dt, labels, cameras, features.
    """
    from fp_adapter.data.lerobot_export import ExportSettings, export_lerobot

    _check_new_dir(out, "OUT")
    settings = ExportSettings(fps=fps, action_dt=action_dt, repo_id=repo_id,
                              labels=None if labels == "none" else labels)
    _emit(export_lerobot(demos, out, settings, progress=not as_json), as_json)


FRAME_METHOD_CHOICE = click.Choice(FRAME_METHODS)


@cli.command("label")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--method", type=FRAME_METHOD_CHOICE, default="adaptive", show_default=True,
              help="Interaction-frame recovery: the paper's adaptive method or a baseline.")
@click.option("--patch-samples", type=click.IntRange(1, 10000), default=None,
              help="1 kHz samples per patch [default: per task; 10, scrape 50].")
@click.option("--evaluate", is_flag=True,
              help="Compare all five methods with the ground-truth frames (writes nothing).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def label_cmd(directory: str, method: str, patch_samples: int | None, evaluate: bool,
              as_json: bool) -> None:
    """Label every episode of DIRECTORY with interaction frames and control structure (50 Hz).

    Writes /labels/METHOD into each episode, replacing it atomically: the frame relative to the
    TCP (R, rot6d; R_world in the world), selection mask, reference wrench, task mode, power
    source, phase, with every parameter as attributes. The power source comes from the
    fp_classify_power_source hook (default: the task's per-phase prior). With --evaluate, prints
    per method, task and phase the median error of the force-control axis (deg), the failure
    rate (error > 20 deg) and the agreement of the modes with the scripted phases, over the
    ground truth's contact patches; JSON keys methods.<name>.median_deg / .failure_rate /
    .phases["<task>/<phase>"].
    """
    from fp_adapter.frames.labelling import LabelParams, dumps, evaluate_dir, label_dir

    params = LabelParams(patch_samples=patch_samples)
    if not evaluate:
        _check_output_dir(directory, "DIRECTORY")  # labels go into its episode files
        res = label_dir(directory, method, params)
        if as_json:
            click.echo(dumps(res))
        else:
            _emit({k: v for k, v in res.items() if k != "files"}, False)
        return
    res = evaluate_dir(directory, params=params)
    if as_json:
        click.echo(dumps(res))
        return
    click.echo(f"{res['episodes']} episodes, {res['contact_patches']} contact patches; failure: "
               f"force-control-axis error > {res['failure_deg']:g} deg")
    click.echo(f"{'method / phase':<30}{'median_deg':>11}{'failure':>9}{'modes':>8}{'patches':>9}")
    for name, m in res["methods"].items():
        for key, st in [(name, m)] + [(f"  {k}", v) for k, v in m["phases"].items()]:
            cells = [("-" if st[k] is None else f"{st[k]:.{d}f}")
                     for k, d in (("median_deg", 2), ("failure_rate", 3), ("mode_agreement", 3))]
            click.echo(f"{key:<30}{cells[0]:>11}{cells[1]:>9}{cells[2]:>8}{st['patches']:>9}")


@cli.command("plot-frames")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--episode", "index", type=click.IntRange(min=0), required=True,
              help="0-based index K in the sorted episode list of DIRECTORY.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="PNG file to write.")
@click.option("--method", type=FRAME_METHOD_CHOICE, default="adaptive", show_default=True,
              help="Recovery method (the episode's stored labels of it are used if present).")
def plot_frames_cmd(directory: str, index: int, out: str, method: str) -> None:
    """Plot recovered vs ground-truth interaction-frame axes of one episode, modes as a band."""
    from fp_adapter.data.reader import list_episodes
    from fp_adapter.frames.labelling import plot_frames
    _check_output_file(out)

    episodes = list_episodes(directory)
    if index >= len(episodes):
        raise click.BadParameter(f"{directory} has {len(episodes)} episode files",
                                 param_hint="--episode")
    click.echo(str(plot_frames(episodes[index], out, method)))
