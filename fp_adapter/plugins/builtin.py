"""The built-in plug-in: the robot in another process (``socket``).

Registered under the name ``fp_adapter.plugins.builtin``. The simulator's backends, tasks and
simulated robot come from the simulator's own plug-in, ``fp_adapter_sims`` (an entry point of this
distribution, loaded as a built-in too: :mod:`fp_adapter.plugins.manager`).
"""

from __future__ import annotations

from typing import Any

from fp_adapter.plugins.hookspecs import hookimpl


def make_socket_robot(**options: Any):
    """A :class:`~fp_adapter.runtime.socket_robot.SocketRobot`: a robot in another process over the
    loopback protocol (options ``host``, ``port``, ``seed``, ``timeout_s``)."""
    from fp_adapter.runtime.socket_robot import SocketRobot

    return SocketRobot(**options)


@hookimpl
def fp_register_robots(register) -> None:
    register("socket", make_socket_robot,
             description="a robot in another process over a loopback socket "
                         "(fp_adapter.runtime.robot_wire; e.g. python -m fp_adapter_sims.robot_server)")
