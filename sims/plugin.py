"""The simulator's plug-in: the backends, the paper's tasks, the simulated robot and the
commands that need a simulator (``collect``, ``bench controller``, ``bench robot-loop``;
:mod:`fp_adapter_sims.commands`). The tasks and the commands are imported when first asked for,
so that loading the plug-in costs every ``fp-adapter`` call nothing.

fp_adapter never imports ``fp_adapter_sims``: it finds the simulator through this module, the
entry point ``fp_adapter_sims`` of the ``fp_adapter`` group (pyproject.toml), which the plug-in
manager loads as a built-in (blocked with ``FP_ADAPTER_BLOCK_PLUGINS=fp_adapter_sims``, it leaves a
project without tasks or backends, for one that brings its own).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any

from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter.plugins.manager import make_from_registry, registrations, resolve_task_name
from fp_adapter.runtime.disturbance import Disturbance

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
    from fp_adapter_sims.tasks import TASK_ALIASES, TASKS  # imported when asked: 0.4 s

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


@hookimpl
def fp_register_commands(cli) -> None:
    from fp_adapter_sims.commands import bench_controller_cmd, bench_robot_loop_cmd, collect

    cli.add_command(collect)
    bench = cli.commands.get("bench")  # fp-adapter's group of benchmarks (a bare root has none)
    if bench is not None:
        bench.add_command(bench_controller_cmd)
        bench.add_command(bench_robot_loop_cmd)
