"""Hook specifications of fp_adapter (pluggy), in the style of pytest's ``hookspec.py``.

Plug-ins implement these with ``@fp_adapter.plugins.hookspecs.hookimpl`` (or
``@fp_adapter.hookspecs.hookimpl``, the same marker under the path plug-ins have always imported).
Hooks marked ``firstresult`` stop at the first implementation that returns something other than
``None``; the others call every implementation. The ``fp_register_*`` hooks follow ``llm``'s
``register_*`` hooks: each implementation calls the ``register`` function it is handed once per
thing it provides and returns ``None``; names must be unique across all plug-ins (a clash is an
error naming both plug-ins). Every hook below says its arguments, units and whether the first
result wins; ``docs/plugin-hooks.md`` documents each with its exact signature (a test compares the
two).
"""

from __future__ import annotations

import pluggy

__all__ = [
    "PROJECT",
    "hookspec",
    "hookimpl",
    "fp_register_global_policies",
    "fp_register_backends",
    "fp_register_tasks",
    "fp_register_robots",
    "fp_classify_power_source",
    "fp_register_commands",
]

PROJECT = "fp_adapter"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def fp_register_global_policies(register):
    """Register global (visuomotor) policies: ``register(name, factory, description="",
    privileged=False)``, once per policy.

    ``name``: unique, used by ``fp-adapter wrap --policy NAME``. ``factory(context)`` builds the
    policy; ``context`` is a :class:`fp_adapter.plugins.global_policy.PolicyContext` (task name, backend
    name, ``options`` from ``--option key=value``, and ``privileged_at(t)``, the simulator's
    object state at episode time ``t`` in s, or ``None`` outside simulation). It returns an object
    of a supported shape (``fp_adapter.plugins.global_policy``): ``reset()`` + ``__call__(obs)``, a
    LeRobot-style policy (``reset``, ``select_action``, ``predict_action_chunk``), an
    ``infer(obs) -> dict`` client, or a plain callable. Observations are the tasks' observation
    dict (times in s, poses ``[x, y, z, qw, qx, qy, qz]`` in m, world frame); a policy returns an
    action chunk of absolute TCP poses with time stamps (s) and may return its global feature phi.
    ``privileged=True`` marks a policy that reads simulator state instead of sensors (results
    then say so). All implementations are called; returns ``None``.
    """


@hookspec
def fp_register_backends(register):
    """Register simulation backends: ``register(name, factory, description="")``.

    ``factory(**config)`` returns a :class:`fp_adapter_sims.base.Backend`; ``config`` are the fields of
    :class:`fp_adapter_sims.base.BackendConfig` (``tool``, ``ft_noise`` = (N, N*m) standard deviations,
    ``seed``, ``cameras``, ...). The backend steps physics at 1 kHz under joint torques (N*m) and
    reports readings in the project's conventions (s, m, ``[w, x, y, z]`` quaternions, wrench of
    the robot on the environment about the TCP in world axes). The simulator's plug-in
    registers ``pybullet`` and ``sapien``. All implementations are called; returns ``None``.
    """


@hookspec
def fp_register_tasks(register):
    """Register tasks: ``register(name, task_class, description="", aliases=())``.

    ``task_class`` is a subclass of ``fp_adapter_sims.tasks.base.Task`` constructible without
    arguments (``reset(seed)``-style layouts, stage flags with accumulated half credit, privileged
    state for metrics; lengths in m, forces in N, times in s), checked by name against
    ``fp_adapter.plugins.manager.TASK_MEMBERS``. ``aliases``: other names of the task (``flip``),
    accepted wherever a task name is. The simulator's plug-in (``fp_adapter_sims.plugin``)
    registers every entry of ``fp_adapter_sims.tasks.TASKS``. All implementations are called;
    returns ``None``.
    """


@hookspec
def fp_register_robots(register):
    """Register robot interfaces (a real arm is a plug-in): ``register(name, factory,
    description="")``.

    ``factory(**options)`` returns a :class:`fp_adapter.runtime.robot_interface.RobotInterface`, whose
    ``send(cmd)`` takes one atomic :class:`fp_adapter.runtime.controller_types.MotionForceCommand`
    (pose target m / quaternion, reference wrench N / N*m in the force frame, force frame, force
    axes, Cartesian impedance N/m and N*m/rad, max contact wrench, force-axis speed cap m/s and
    rad/s), mirroring the Flexiv RDK motion-force mode, and whose ``read()`` returns the TCP pose,
    twist (m/s, rad/s, world axes) and the F/T wrench (robot on environment, about the TCP, world
    axes, gravity-compensated) with its time stamp (s). ``fp_adapter.evaluation.rollout.run_trial``
    drives any registered robot. The simulator's plug-in registers ``sim`` (a simulated task,
    with its evaluator), the built-in plug-in ``socket`` (a robot in another process over
    ``fp_adapter.runtime.robot_wire``). All implementations are called; returns ``None``.
    """


@hookspec(firstresult=True)
def fp_classify_power_source(task: str, phase: str, description: str, first_image, meta: dict):
    """Dominant power source of a demonstration patch: ``"structural"`` or ``"dissipative"``.

    The paper prompts a VLM with the task description and the first image; a plug-in may do the
    same. ``task``: task name; ``phase``: the task phase of the patch (e.g. ``"flip"``, ``"free"``);
    ``description``: free-text task description; ``first_image``: RGB uint8 HxWx3 of the global
    camera at the episode start, or ``None``; ``meta``: the episode metadata (incl. the task's
    ``power_source_prior``). Return ``None`` to defer to the next implementation.
    **First result wins**; the built-in default reads the per-task, per-phase prior.
    """


@hookspec
def fp_register_commands(cli):
    """Add commands to the ``fp-adapter`` command line: ``cli`` is the root
    :class:`click.Group`; call ``cli.command()`` / ``cli.add_command(...)`` (a name that already
    exists is an error naming the plug-in). Commands follow the CLI's conventions: ``--json``
    prints one JSON object; user errors raise ``click.ClickException`` or ``ValueError`` (exit 2,
    one line). Called once, before the command line is parsed. All implementations are called;
    returns ``None``.
    """
