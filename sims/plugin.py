"""The simulator's plug-in: the backends, the paper's tasks, the simulated robot and the
commands that need a simulator (``collect``, ``bench controller``, ``bench robot-loop``).

fp_adapter never imports ``fp_adapter_sims``: it finds the simulator through this module, the
entry point ``fp_adapter_sims`` of the ``fp_adapter`` group (pyproject.toml), which the plug-in
manager loads as a built-in (blocked with ``FP_ADAPTER_BLOCK_PLUGINS=fp_adapter_sims``, it leaves a
project without tasks or backends, for one that brings its own).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any

import click

from fp_adapter.cli.group import BACKENDS
from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter.plugins.manager import make_from_registry, registrations, resolve_task_name
from fp_adapter.runtime.disturbance import Disturbance
from fp_adapter_sims.tasks import TASK_ALIASES, TASKS
from fp_adapter_sims.tasks import resolve_task_name as resolve_sim_task

#: The registered name of this plug-in (its entry point's name).
PLUGIN_NAME = "fp_adapter_sims"

_BACKENDS = {
    "pybullet": "PyBullet 3 (DIRECT client, TinyRenderer cameras); the default",
    "sapien": "SAPIEN 3 (CPU PhysX; cameras through a pose-mirrored PyBullet copy without a GPU)",
}


def _backend_factory(name: str):
    def make(**config: Any):
        """Backend ``name`` with ``fp_adapter_sims.base.BackendConfig(**config)``."""
        from fp_adapter_sims.scenes import make_backend

        return make_backend(name, **config)

    make.__name__ = f"make_{name}_backend"
    return make


@hookimpl
def fp_register_backends(register) -> None:
    for name, doc in _BACKENDS.items():
        register(name, _backend_factory(name), description=doc)


@hookimpl
def fp_register_tasks(register) -> None:
    for name, cls in TASKS.items():
        doc = cls.__dict__.get("__doc__") or getattr(sys.modules.get(cls.__module__), "__doc__", "")
        lines = (doc or "").strip().splitlines()
        register(name, cls, description=lines[0] if lines else f"stages {', '.join(cls.stages)}",
                 aliases=tuple(sorted(a for a, c in TASK_ALIASES.items() if c == name)))


def make_task_env(task: str, backend: str, image_size: int = 128,
                  cameras: tuple[str, ...] | None = None, pm=None, variant: str = "default",
                  disturbance: Mapping[str, Any] | Disturbance | None = None,
                  video_camera: tuple[str, int, int] | None = None):
    """A (not yet reset) :class:`fp_adapter_sims.env.TaskEnv` for the registered ``task`` (object
    ``variant``) on the registered ``backend``, rendering ``default_cameras(image_size)`` (only those
    named in ``cameras`` when given); ``disturbance``: a scripted push in every episode (a
    :class:`~fp_adapter.runtime.disturbance.Disturbance` or its fields); ``video_camera``: ``(name,
    width, height)``, the global camera's view once more at that size (px) under ``name``."""
    import dataclasses

    from fp_adapter_sims.env import TaskEnv, default_cameras

    cams = default_cameras(image_size, image_size)
    if cameras is not None:
        unknown = sorted(set(cameras) - {c.name for c in cams})
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; cameras are "
                             f"{[c.name for c in cams]}")
        cams = tuple(c for c in cams if c.name in cameras)
    if video_camera is not None:
        name, width, height = video_camera
        cams = (*cams, dataclasses.replace(default_cameras(width, height)[0], name=name))
    task_obj = make_from_registry("tasks", resolve_task_name(task, pm), pm)
    if variant != "default":
        task_obj.set_variant(variant)
    backends = registrations("backends", pm)
    if backend not in backends:
        raise ValueError(f"unknown backend {backend!r}; backends are {', '.join(sorted(backends))}")
    reg = backends[backend]
    own = backend in _BACKENDS and reg.plugin == PLUGIN_NAME
    env = TaskEnv(task_obj, backend, cameras=cams, backend_factory=None if own else reg.factory)
    if disturbance is not None:
        try:
            env.set_disturbance(disturbance if isinstance(disturbance, Disturbance)
                                else Disturbance(**disturbance))
        except BaseException:
            env.close()
            raise
    return env


def make_sim_robot(task: str = "push-and-flip", backend: str = "pybullet", seed: int | None = 0,
                   image_size: int = 128, cameras: tuple[str, ...] | None = None,
                   variant: str = "default", plugins=None,
                   disturbance: Mapping[str, Any] | Disturbance | None = None,
                   video_camera: tuple[str, int, int] | None = None):
    """A :class:`~fp_adapter.runtime.robot_interface.SimRobot` (with its evaluator) on a ``TaskEnv`` of
    the registered ``task`` (object ``variant``) on the registered ``backend`` (``plugins``: the
    plug-in manager that registers them; None: the default one), with square cameras of
    ``image_size`` px (only ``cameras`` when given), ``disturbance`` and ``video_camera`` as
    :func:`make_task_env`; started with layout ``seed``, or not yet started when ``seed`` is None
    (``robot.evaluator.start(seed)`` starts each episode)."""
    from fp_adapter.runtime.robot_interface import SimRobot

    env = make_task_env(task, backend, image_size, cameras, plugins, variant, disturbance,
                        video_camera)
    try:
        robot = SimRobot(env)
        if seed is not None:
            robot.start(seed)
        return robot
    except BaseException:
        env.close()
        raise


@hookimpl
def fp_register_robots(register) -> None:
    register("sim", make_sim_robot,
             description="a task of fp_adapter_sims.tasks on a simulation backend, driven by the 1 kHz "
                         "hybrid force-position controller")


# -- commands -------------------------------------------------------------------------------------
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
                   "episode's meta), e.g. plug's recovery_fraction=0.6: that share of the "
                   "episodes touches beside the hole and recovers.")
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


@hookimpl
def fp_register_commands(cli) -> None:
    cli.add_command(collect)
    bench = cli.commands.get("bench")  # fp-adapter's group of benchmarks (a bare root has none)
    if bench is not None:
        bench.add_command(bench_controller_cmd)
        bench.add_command(bench_robot_loop_cmd)
