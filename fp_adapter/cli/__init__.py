"""The ``fp-adapter`` command line (click).

Every command that scripts read takes ``--json`` and then prints exactly one JSON object on stdout.
Errors the user can fix exit with code 2 and a one-line message (a traceback only with ``--debug``).
"""

from __future__ import annotations

import json
import os
import sys
import traceback

import click

from fp_adapter import __version__
from fp_adapter.methods import FRAME_METHODS, RUN_METHODS

BACKENDS = click.Choice(["pybullet", "sapien"])
RUN_METHOD_CHOICE = click.Choice(RUN_METHODS)
TARGETS = click.Choice(["commanded", "measured"])  # fp_adapter.learning.local_dataset.TARGETS
TARGETS_HELP = ("Learn the motion targets from the demonstrations' commanded poses (their "
                "command stream; an episode without one is an error) or their measured TCP poses.")


class PluginCommandsGroup(click.Group):
    """The root group: commands of plug-ins (hook ``fp_register_commands``) are added the first
    time a command is not found among the built-in ones or the commands are listed, so a broken
    plug-in never gets in the way of a built-in command."""

    _plugin_commands_loaded = False
    plugin_commands: tuple[str, ...] = ()

    def _load_plugin_commands(self) -> None:
        if not self._plugin_commands_loaded:
            from fp_adapter.plugins.manager import register_plugin_commands

            self.plugin_commands = tuple(register_plugin_commands(self))
            self._plugin_commands_loaded = True

    def list_commands(self, ctx: click.Context) -> list[str]:
        self._load_plugin_commands()
        return super().list_commands(ctx)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands:
            self._load_plugin_commands()
        return super().get_command(ctx, cmd_name)


def _emit(result: dict, as_json: bool) -> None:
    """Print ``result``: one JSON object with ``as_json``, else one ``key: value`` per line."""
    if as_json:
        click.echo(json.dumps(result))
        return
    width = max((len(k) for k in result), default=0)
    for k, v in result.items():
        click.echo(f"{k:>{width}}: {v}")


# Called first in every command that writes, before any expensive work (fp_adapter.output_paths).
def _check_output_dir(path: str | os.PathLike, what: str = "--out") -> None:
    from fp_adapter.output_paths import ensure_writable_dir

    ensure_writable_dir(path, what)


def _check_output_file(path: str | os.PathLike, what: str = "--out") -> None:
    from fp_adapter.output_paths import ensure_writable_file

    ensure_writable_file(path, what)


def _check_new_dir(path: str | os.PathLike, what: str) -> None:
    from fp_adapter.output_paths import ensure_new_dir

    ensure_new_dir(path, what)


@click.group(cls=PluginCommandsGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="fp-adapter")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """fp_adapter: make an existing visuomotor policy good at contact-rich manipulation.

    Implements "Force Policy" (hybrid force-position control under an interaction frame) on top
    of your policy, with PyBullet and SAPIEN stand-ins for a Flexiv arm and its F/T sensor.
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


@cli.group()
def bench() -> None:
    """Timing benchmarks; every figure is a ratio measured within one run."""


@bench.command("controller")
@click.option("--backend", type=BACKENDS, default="pybullet", show_default=True,
              help="Simulation backend to close the loop on.")
@click.option("--ticks", type=click.IntRange(100, 10**6), default=3000, show_default=True,
              help="1 kHz ticks per timing block.")
@click.option("--blocks", type=click.IntRange(1, 100), default=5, show_default=True,
              help="Blocks; the median block is reported.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_controller_cmd(backend: str, ticks: int, blocks: int, as_json: bool) -> None:
    """Cost of a 1 kHz tick (sensing + controller + physics) while pressing 15 N on a surface.

    Prints physics_step_us (torque check + engine step), full_step_us (sensing + pinocchio +
    hybrid law + physics) and ratio = full / physics, all from the same ticks.
    """
    from fp_adapter.evaluation.benchmarks import bench_controller

    _emit(bench_controller(backend, ticks=ticks, blocks=blocks), as_json)


@bench.command("dtw")
@click.option("--calls", type=click.IntRange(10, 10**5), default=100, show_default=True,
              help="Alignments per timing block.")
@click.option("--blocks", type=click.IntRange(1, 100), default=21, show_default=True,
              help="Blocks, alternating ours and dtaidistance; medians are reported.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_dtw_cmd(calls: int, blocks: int, as_json: bool) -> None:
    """DTW chunk alignment against dtaidistance's C DTW (20x100 and 50x50), side by side.

    Prints ours_us, dtaidistance_us (us per call, summed over the sizes) and ratio = ours /
    dtaidistance (median of paired blocks; goal <= 1.0); per size under keys suffixed .20x100
    and .50x50. Needs the [test] extra (dtaidistance).
    """
    from fp_adapter.evaluation.benchmarks import bench_dtw

    _emit(bench_dtw(calls=calls, blocks=blocks), as_json)


@bench.command("scheduler")
@click.option("--backend", type=click.Choice(["pybullet", "kinematic"]), default="pybullet",
              show_default=True, help="pybullet: the 1 kHz hybrid controller in PyBullet; "
                                      "kinematic: an ideal robot (fast).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the replay (latencies and chunk errors).")
@click.option("--duration", type=click.FloatRange(1.0, 120.0), default=None,
              help="Simulated seconds per mode [default: 10.6].")
@click.option("--no-ablations", is_flag=True, help="Run only the five main modes.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_scheduler_cmd(backend: str, seed: int, duration: float | None, no_ablations: bool,
                        as_json: bool) -> None:
    """One seeded replay (10 Hz chunks, 50-400 ms latency, inconsistent chunks) under each mode.

    Prints sparc.<mode>, jerk.<mode>, max_step_jump_mm.<mode> (and force jerk, path error,
    retreat, tick cost) for sequential, latest, temporal_ensemble, weighted_average and dtw,
    tick_overhead_ms_p99 (dtw, CPU time per control tick) and the goals met.
    """
    from fp_adapter.evaluation.benchmarks import bench_scheduler

    _emit(bench_scheduler(seed=seed, backend=backend, duration_s=duration,
                          ablations=not no_ablations), as_json)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def doctor(as_json: bool) -> None:
    """Check the installation: versions, the headless cv2, SAPIEN's render device.

    Exits 1 when cv2 is not the headless build (see scripts/install.sh).
    """
    from fp_adapter.doctor import report

    rep = report()
    if as_json:
        click.echo(json.dumps(rep))
    else:
        for k, v in rep["versions"].items():
            click.echo(f"{k:>12}: {v}")
        c = rep["cv2"]
        click.echo(f"{'cv2':>12}: {c.get('version')} gui={c.get('gui')} ok={c['ok']}")
        r = rep["sapien_render"]
        click.echo(f"{'sapien gpu':>12}: {r['available']} {r.get('reason', '')}")
    if not rep["cv2"]["ok"]:
        sys.exit(1)


@cli.command()
@click.option("--task", required=True, help="Task name or alias (see `fp-adapter tasks`).")
@click.option("--backend", type=BACKENDS, default="pybullet", show_default=True)
@click.option("--episodes", type=click.IntRange(1, 100000), required=True)
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Directory for episode_*.h5 files (each episode takes the lowest free index; "
                   "nothing is overwritten, other collects may write there at the same time).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="The episode of index I uses layout seed SEED + I (no seed is recorded twice).")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Parallel processes.")
@click.option("--image-size", type=click.IntRange(16, 1024), default=128, show_default=True,
              help="Square camera resolution in px.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object.")
def collect(task: str, backend: str, episodes: int, out: str, seed: int, workers: int,
            image_size: int, as_json: bool) -> None:
    """Record demonstrations of TASK with its scripted expert (force-feedback stand-in).

    Each episode is one HDF5 file (1 kHz state, 15 Hz global and wrist images with per-frame
    checksums, ground-truth interaction frames, stages), written atomically and created
    exclusively: an interrupted run keeps every finished one, concurrent collects into one
    directory interleave their indices, and a resumed one fills gaps and continues. Stale temp
    files and claims of crashed writers are removed first. JSON keys: task, backend, episodes,
    out, files, seeds, success_rate, wall_s_per_episode, sim_s_per_episode, failed_seeds,
    removed_stale.
    """
    from pathlib import Path

    from fp_adapter.data.recording_safety import clean_stale
    from sims.collect import collect as run_collect
    from sims.tasks import resolve_task_name

    task = resolve_task_name(task)
    _check_output_dir(out)
    removed = clean_stale(out) if Path(out).is_dir() else []
    res = run_collect(task, backend, episodes, out, seed=seed, workers=workers,
                      image_size=image_size, progress=not as_json)
    summary = {"task": task, "backend": backend, "episodes": len(res), "out": out,
               "files": [Path(r["path"]).name for r in res], "seeds": [r["seed"] for r in res],
               "success_rate": sum(r["success"] for r in res) / len(res),
               "wall_s_per_episode": round(sum(r["wall_s"] for r in res) / len(res), 3),
               "sim_s_per_episode": round(sum(r["sim_s"] for r in res) / len(res), 3),
               "failed_seeds": [r["seed"] for r in res if not r["success"]],
               "removed_stale": removed}
    _emit(summary, as_json)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def tasks(as_json: bool) -> None:
    """List the tasks, their stages, tools, force bands, object variants (`eval --variant`) and
    aliases (accepted by every command that takes a task).

    JSON: {task: {stages, half_credit, tool, force_band_n, duration_s, variants: {name:
    overrides}, aliases}}."""
    from sims.tasks import TASK_ALIASES, TASKS

    aliases = {name: sorted(a for a, c in TASK_ALIASES.items() if c == name) for name in TASKS}
    if as_json:
        click.echo(json.dumps({name: {
            "stages": list(cls.stages), "half_credit": list(cls.half_credit),
            "tool": cls.tool.name, "force_band_n": list(cls.force_band_n),
            "duration_s": cls.duration_s, "variants": cls.variants, "aliases": aliases[name]}
            for name, cls in sorted(TASKS.items())}, default=str))
        return
    for name, cls in sorted(TASKS.items()):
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


@cli.command("plugins")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def plugins_cmd(as_json: bool) -> None:
    """List every plug-in: origin (built-in, entry point, file), version and hooks; then what
    each registration hook provides (global policies, backends, tasks, robots) and the CLI
    commands plug-ins add.

    Entry points of the group "fp_adapter" and the files in FP_ADAPTER_PLUGINS load unless
    FP_ADAPTER_DISABLE_PLUGIN_AUTOLOAD=1; FP_ADAPTER_BLOCK_PLUGINS=a,b skips plug-ins by name.
    JSON keys: plugins (name, origin, version, source, path, distribution, hooks), registered
    (kind -> name -> {plugin, description}), commands.
    """
    from fp_adapter.plugins.manager import (
        REGISTER_HOOKS,
        get_plugin_manager,
        list_plugins,
        registrations,
    )

    pm = get_plugin_manager()
    cli._load_plugin_commands()
    plugs = list_plugins(pm)
    regs = {kind: {n: {"plugin": r.plugin, "description": r.description,
                       **({"privileged": bool(r.extra.get("privileged"))}
                          if kind == "global_policies" else {})}
                   for n, r in sorted(registrations(kind, pm).items())}
            for kind in REGISTER_HOOKS}
    plugin_cmds = sorted(cli.plugin_commands)
    if as_json:
        click.echo(json.dumps({"plugins": plugs, "registered": regs, "commands": plugin_cmds}))
        return
    for p in plugs:
        click.echo(f"{p['name']} ({p['origin']}, version {p['version'] or '-'}): {p['source']}")
        click.echo(f"    hooks: {', '.join(p['hooks']) or '-'}")
    for kind, entries in regs.items():
        click.echo(f"{kind}: " + (", ".join(f"{n} [{e['plugin']}]" for n, e in entries.items())
                                  or "-"))
    click.echo(f"plug-in commands: {', '.join(plugin_cmds) or '-'}")


# -- the options of a run (fp_adapter.evaluation.run_spec.RunSpec), shared by wrap and eval
# ---------------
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
            click.option("--router", type=click.Choice(["contact-gated", "paper"]),
                         default="contact-gated", show_default=True,
                         help="contact-gated: no force axes while the measured contact force is "
                              "below the gate (a departure from the paper, see "
                              "docs/evaluation.md); paper: the mask alone (the ablation)."),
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

    def on_trial(r: dict) -> None:
        done[0] += 1
        if not as_json:
            st = ", ".join(f"{n} {v:g}" for n, v in r["stages"].items())
            click.echo(f"trial {done[0]}/{trials} (seed {r['seed']}): {st}; "
                       f"{r['sim_s']:.1f} s simulated in {r['wall_s']:.1f} s", err=True)

    res = wrap(spec, save_plugin=save_plugin, on_trial=on_trial)
    if "package" not in res:
        if out_dir is not None:
            res["files"] = _write_eval(res, out_dir, overwrite=False)
        else:
            drop_arrays(res)
    if res.get("seed_warning"):
        click.echo(f"fp-adapter: warning: {res['seed_warning']}", err=True)
    if as_json:
        click.echo(json.dumps(res))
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


def _policy_file_or_spec(value: str | None) -> str | None:
    """``--global-policy``: an existing file or a policy spec (fp_adapter.serving.policy_specs)."""
    from fp_adapter.serving.policy_specs import is_policy_spec

    if value is None or is_policy_spec(value) or os.path.isfile(value):
        return value
    raise click.BadParameter(f"{value!r}: no such file (nor ws://HOST:PORT, lerobot:PATH)",
                             param_hint="--global-policy")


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


@cli.command("serve")
@click.argument("policy")
@click.option("--policy-name", default=None, help="Which policy of the file, when it has several.")
@click.option("--option", "options", multiple=True, metavar="KEY=VALUE",
              help="Passed to the policy's factory; repeatable.")
@click.option("--task", default="push-and-flip", show_default=True,
              help="Task the policy's factory is told (PolicyContext.task).")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True,
              help="0: any free port (printed).")
def serve_cmd(policy: str, policy_name: str | None, options: tuple[str, ...], task: str,
              host: str, port: int) -> None:
    """Serve POLICY (a plug-in file, an installed name or lerobot:PATH) over openpi's websocket
    protocol until interrupted; call it with --policy ws://HOST:PORT or openpi's client.
    Needs pip install 'fp-adapter[serve]'. Prints `serving ... on ws://HOST:PORT` on stderr."""
    from pathlib import Path

    from fp_adapter.evaluation.eval_runs import resolve_policy_file
    from fp_adapter.evaluation.rollout import resolve_task
    from fp_adapter.evaluation.wrap import find_policy, parse_options
    from fp_adapter.plugins.global_policy import PolicyContext
    from fp_adapter.plugins.manager import make_plugin_manager
    from fp_adapter.serving.serve import PolicyServer

    pm = make_plugin_manager()
    file, installed = resolve_policy_file(policy)
    cand, _, info = find_policy(file, policy_name if file else installed, pm)
    plugin_path = Path(info.path) if info is not None and info.path else None
    adapter = cand.build(PolicyContext(resolve_task(task, pm), "remote", parse_options(options),
                                       None, plugin_path, 0))
    server = PolicyServer(adapter, host, port)
    server.start()
    click.echo(f"serving {cand.describe()} on {server.uri} (Ctrl-C stops)", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.shutdown()


@bench.command("serve")
@click.option("--policy", "policy_file", default=None,
              help="Policy file to serve [default: one that holds the pose for 1 s].")
@click.option("--calls", type=click.IntRange(10, 10**6), default=500, show_default=True)
@click.option("--image-size", type=click.IntRange(16, 1024), default=128, show_default=True,
              help="Square images of the two cameras in each observation (px).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_serve_cmd(policy_file: str | None, calls: int, image_size: int,
                    as_json: bool) -> None:
    """Loopback round trip of the openpi protocol: `fp-adapter serve` in its own process,
    our client, CALLS inferences of one observation with two IMAGE_SIZE cameras. Prints
    p50_ms, p95_ms, mean_ms, message_bytes, calls."""
    from fp_adapter.serving.serve import bench_serve

    _emit(bench_serve(policy_file, calls=calls, image_size=image_size), as_json)


# -- closed-loop model selection (fp_adapter.learning.model_selection), shared by train and train-global
# ---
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
                     threads: int, val_fraction: float, seed: int, targets: str, model_kind: str,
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
            seed=seed, targets=targets), ForceSettings(kind=model_kind, window=wrench_window,
                                            contact_n=contact_threshold),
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
        seed=seed, targets=targets),
        progress=not as_json, candidate_every=0 if sel is None else sel.every)
    if sel is not None:
        rep["selection"] = _run_selection(sel, out, epochs, sel_task, as_json)
        if not as_json:
            rep["selection"] = _selection_line(rep["selection"])
    _emit(rep, as_json)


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
@click.option("--targets", type=TARGETS, default="commanded", show_default=True, help=TARGETS_HELP)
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
              targets: str, select_policy: str | None, select_options: tuple[str, ...],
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
                      seed=seed, threads=threads, label_method=label_method, targets=targets)
    res = train(directory, out_dir, cfg, resume=resume, progress=not as_json,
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


@bench.command("robot-loop")
@click.option("--seconds", type=click.FloatRange(0.2, 600.0), default=3.0, show_default=True,
              help="Robot time per case (s).")
@click.option("--inference", "inference_s", type=click.FloatRange(0.0, 5.0), default=0.08,
              show_default=True, help="Wall time (s) of each global inference.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_robot_loop_cmd(seconds: float, inference_s: float, as_json: bool) -> None:
    """Jitter of the 1 kHz control loop against a robot in another process.

    A realtime sims.robot_server ticks at 1 kHz on its wall clock; run_trial drives it over the
    loopback socket with the threaded runner and a slow global policy (INFERENCE s per call)
    that sleeps or computes in Python, in a thread or in its own process. Per case: the loop's
    tick period p50 / p99 / max (ms) and the server ticks that ran without a new command.
    """
    from fp_adapter.evaluation.benchmarks import bench_robot_loop

    _emit(bench_robot_loop(seconds=seconds, inference_s=inference_s), as_json)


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

    def on_trial(r: dict) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"seed {r['seed']}: " + " ".join(
                f"{n} {v:g}" for n, v in r["stages"].items()))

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


# Errors the user can fix (bad input, a missing or unwritable file, a policy that fails its
# checks): exit 2 with one line. Anything else is a bug: traceback, exit 1.
USER_ERRORS = (ValueError, OSError, RuntimeError, KeyError)


def error_message(exc: BaseException) -> str:
    """The one-line message of a user error: an ``OSError`` names its path(s) and reason (errno
    text), a ``KeyError`` its key, anything else its text."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        paths = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{paths}: {exc.strerror}"
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, click.ClickException):
        return exc.format_message()
    return str(exc) or type(exc).__name__


def _json_error(exc: BaseException, as_json: bool) -> None:
    """With ``--json``, stdout still gets exactly one object: ``{"error", "type"}``."""
    if as_json:
        click.echo(json.dumps({"error": error_message(exc), "type": type(exc).__name__}))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fp-adapter`` console script: 0 on success, 2 on a user error (also
    with ``--debug``, which prints the traceback first), 1 on an abort or an internal error
    (traceback). With ``--json`` anywhere in the arguments an error also prints one JSON object
    ``{"error": message, "type": exception class}`` on stdout."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    as_json = "--json" in args
    try:
        # Without standalone mode click returns a command's ctx.exit(n) code instead of exiting.
        rc = cli.main(args=args, prog_name="fp-adapter", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.Abort as exc:
        _json_error(exc, as_json)
        click.echo("aborted", err=True)
        return 1
    except click.ClickException as exc:
        if debug:
            traceback.print_exc()
        _json_error(exc, as_json)
        exc.show()
        return 2
    except USER_ERRORS as exc:
        if debug:
            traceback.print_exc()
        _json_error(exc, as_json)
        click.echo(f"fp-adapter: error: {error_message(exc)}", err=True)
        return 2
    except Exception as exc:
        _json_error(exc, as_json)
        raise
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0


if __name__ == "__main__":
    raise SystemExit(main())
