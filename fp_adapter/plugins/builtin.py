"""The built-in plug-in: the simulation backends, the paper's tasks and the simulated robot.

Registered under the name ``fp_adapter.plugins.builtin`` (block it with
``FP_ADAPTER_BLOCK_PLUGINS=fp_adapter.plugins.builtin`` to replace everything it provides).
"""

from __future__ import annotations

import sys
from typing import Any

from fp_adapter.plugins.hookspecs import hookimpl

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
    from fp_adapter_sims.tasks import TASKS

    for name, cls in TASKS.items():
        doc = cls.__dict__.get("__doc__") or getattr(sys.modules.get(cls.__module__), "__doc__", "")
        lines = (doc or "").strip().splitlines()
        register(name, cls, description=lines[0] if lines else f"stages {', '.join(cls.stages)}")


def resolve_task_name(name: str, tasks=None) -> str:
    """The canonical name of task ``name`` among ``tasks`` (the registered names): the tasks'
    one resolver, ``fp_adapter_sims.tasks.resolve_task_name``."""
    from fp_adapter_sims.tasks import resolve_task_name as resolve

    return resolve(name, tasks)


_BUILTIN_BACKENDS = tuple(_BACKENDS)


def make_task_env(task: str, backend: str, image_size: int = 128,
                  cameras: tuple[str, ...] | None = None, pm=None, variant: str = "default"):
    """A (not yet reset) ``fp_adapter_sims.env.TaskEnv`` for the registered ``task`` (object
    ``variant``) on the registered ``backend``, rendering ``default_cameras(image_size)`` (only those
    named in ``cameras`` when given)."""
    from fp_adapter.plugins.manager import make_from_registry, registrations
    from fp_adapter_sims.env import TaskEnv, default_cameras

    cams = default_cameras(image_size, image_size)
    if cameras is not None:
        unknown = sorted(set(cameras) - {c.name for c in cams})
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; cameras are "
                             f"{[c.name for c in cams]}")
        cams = tuple(c for c in cams if c.name in cameras)
    task_obj = make_from_registry("tasks", resolve_task_name(task, registrations("tasks", pm)),
                                  pm)
    if variant != "default":
        task_obj.set_variant(variant)
    backends = registrations("backends", pm)
    if backend not in backends:
        raise ValueError(f"unknown backend {backend!r}; backends are {', '.join(sorted(backends))}")
    reg = backends[backend]
    if backend in _BUILTIN_BACKENDS and reg.plugin == "fp_adapter.plugins.builtin":
        return TaskEnv(task_obj, backend, cameras=cams)
    return TaskEnv(task_obj, backend, cameras=cams, backend_factory=reg.factory)


def make_sim_robot(task: str = "push-and-flip", backend: str = "pybullet", seed: int | None = 0,
                   image_size: int = 128, cameras: tuple[str, ...] | None = None,
                   variant: str = "default", plugins=None):
    """A :class:`~fp_adapter.runtime.robot_interface.SimRobot` (with its evaluator) on a ``TaskEnv`` of
    the registered ``task`` (object ``variant``) on the registered ``backend`` (``plugins``: the
    plug-in manager that registers them; None: the default one), with square cameras of
    ``image_size`` px (only ``cameras`` when given); started with layout ``seed``, or not yet
    started when ``seed`` is None (``robot.evaluator.start(seed)`` starts each episode)."""
    from fp_adapter.runtime.robot_interface import SimRobot

    env = make_task_env(task, backend, image_size, cameras, plugins, variant)
    try:
        robot = SimRobot(env)
        if seed is not None:
            robot.start(seed)
        return robot
    except BaseException:
        env.close()
        raise


def make_socket_robot(**options: Any):
    """A :class:`~fp_adapter.runtime.socket_robot.SocketRobot`: a robot in another process over the
    loopback protocol (options ``host``, ``port``, ``seed``, ``timeout_s``)."""
    from fp_adapter.runtime.socket_robot import SocketRobot

    return SocketRobot(**options)


@hookimpl
def fp_register_robots(register) -> None:
    register("sim", make_sim_robot,
             description="a task of fp_adapter_sims.tasks on a simulation backend, driven by the 1 kHz "
                         "hybrid force-position controller")
    register("socket", make_socket_robot,
             description="a robot in another process over a loopback socket "
                         "(fp_adapter.runtime.robot_wire; e.g. python -m fp_adapter_sims.robot_server)")
