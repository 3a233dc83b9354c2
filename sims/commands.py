"""The commands of the simulator's plug-in (:mod:`fp_adapter_sims.plugin` adds them when the
command line first looks for a plug-in command): ``collect``, ``bench controller`` and ``bench
robot-loop``."""

from __future__ import annotations

import click

from fp_adapter.cli.group import BACKENDS

__all__ = ["collect", "bench_controller_cmd", "bench_robot_loop_cmd"]


@click.command("collect")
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
@click.option("--expert-option", "expert_options", multiple=True, metavar="KEY=VALUE",
              help="Option of the task's scripted expert (repeatable; recorded in each "
                   "episode's meta), e.g. recovery_fraction=0.6 (plug, scrape): that share "
                   "of the episodes errs as a learned policy does (plug: touches beside the "
                   "hole; scrape: a short or late stroke) and recovers; learning imitates "
                   "only the recovery.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object.")
def collect(task: str, backend: str, episodes: int, out: str, seed: int, workers: int,
            image_size: int, expert_options: tuple[str, ...], as_json: bool) -> None:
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

    from fp_adapter.cli.group import _check_output_dir, _emit
    from fp_adapter.data.recording_safety import clean_stale
    from fp_adapter.evaluation.run_spec import parse_options
    from fp_adapter_sims.collect import collect as run_collect
    from fp_adapter_sims.tasks import resolve_task_name as resolve_sim_task

    task = resolve_sim_task(task)  # a task with a scripted expert: the simulator's own
    _check_output_dir(out)
    removed = clean_stale(out) if Path(out).is_dir() else []
    res = run_collect(task, backend, episodes, out, seed=seed, workers=workers,
                      image_size=image_size, progress=not as_json,
                      expert_options=parse_options(expert_options, "--expert-option"))
    summary = {"task": task, "backend": backend, "episodes": len(res), "out": out,
               "files": [Path(r["path"]).name for r in res], "seeds": [r["seed"] for r in res],
               "success_rate": sum(r["success"] for r in res) / len(res),
               "wall_s_per_episode": round(sum(r["wall_s"] for r in res) / len(res), 3),
               "sim_s_per_episode": round(sum(r["sim_s"] for r in res) / len(res), 3),
               "failed_seeds": [r["seed"] for r in res if not r["success"]],
               "removed_stale": removed}
    _emit(summary, as_json)


@click.command("controller")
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
    from fp_adapter.cli.group import _emit
    from fp_adapter_sims.benchmarks import bench_controller

    _emit(bench_controller(backend, ticks=ticks, blocks=blocks), as_json)


@click.command("robot-loop")
@click.option("--seconds", type=click.FloatRange(0.2, 600.0), default=3.0, show_default=True,
              help="Robot time per case (s).")
@click.option("--inference", "inference_s", type=click.FloatRange(0.0, 5.0), default=0.08,
              show_default=True, help="Wall time (s) of each global inference.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_robot_loop_cmd(seconds: float, inference_s: float, as_json: bool) -> None:
    """Jitter of the 1 kHz control loop against a robot in another process.

    A realtime fp_adapter_sims.robot_server ticks at 1 kHz on its wall clock; run_trial drives it over
    the loopback socket with the threaded runner and a slow global policy (INFERENCE s per call)
    that sleeps or computes in Python, in a thread or in its own process. Per case: the loop's
    tick period p50 / p99 / max (ms) and the server ticks that ran without a new command.
    """
    from fp_adapter.cli.group import _emit
    from fp_adapter_sims.benchmarks import bench_robot_loop

    _emit(bench_robot_loop(seconds=seconds, inference_s=inference_s), as_json)
