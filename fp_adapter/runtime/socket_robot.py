"""A robot in another process, over a loopback socket: the client side of a robot bridge.

:class:`SocketRobot` implements :class:`~fp_adapter.runtime.robot_interface.RobotInterface` by speaking
the length-prefixed binary protocol of :mod:`fp_adapter.runtime.robot_wire` to a server, as a Flexiv RDK
or libfranka bridge would: ``read()`` returns the state of the latest tick it has seen,
``send(cmd)`` streams one atomic ``MotionForceCommand`` (a rejection or a latched fault comes back
as ``CommandRejected`` / ``ControllerFault``), ``wait()`` returns at the next control period of
the server (stepped mode: the server runs one tick on request; realtime mode: the server ticks at
1 kHz on its own wall clock and ``wait()`` blocks until a newer tick). Observations (images) come
over a second connection, so that an inference thread asking for one never holds up the 1 kHz
channel. It has no evaluator: a trial on it is not scored.

``fp_adapter_sims.robot_server`` is such a server (a simulated task; its ``spawn_sim_server`` starts
it in a child process). The robot is registered as ``socket`` (hook ``fp_register_robots``, in
``fp_adapter.plugins.builtin``); its options are ``host``, ``port``, ``seed`` (the layout seed of
the server's episode; None: keep the server's current one) and ``timeout_s``.

Conventions as :mod:`fp_adapter.runtime.robot_interface`: s, m, ``[w, x, y, z]``, wrench of the robot on
the environment about the TCP in world axes.
"""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass

import numpy as np

from fp_adapter.runtime.controller_types import CommandRejected, ControllerFault, MotionForceCommand
from fp_adapter.runtime.robot_interface import RobotReading
from fp_adapter.runtime.robot_wire import Message, WireError, command_arrays, recv_message, send_message

__all__ = ["SocketRobot", "RemoteFault"]


@dataclass(frozen=True)
class RemoteFault:
    """A fault the server's controller latched: time ``t`` (s) and ``reason``."""

    t: float
    reason: str


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    sock = socket.create_connection((host, port), timeout=timeout_s)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # 1 kHz small messages
    return sock


class SocketRobot:
    """:class:`~fp_adapter.runtime.robot_interface.RobotInterface` over the loopback protocol.

    ``host``/``port``: the server; ``seed``: reset the server's episode with this layout seed
    (None: keep it); ``timeout_s``: how long (s) any reply may take before the connection is
    declared dead (a :class:`~fp_adapter.runtime.robot_wire.WireError`).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, seed: int | None = None,
                 timeout_s: float = 10.0) -> None:
        if not 0 < int(port) < 65536:
            raise ValueError(f"socket robot: port must be 1-65535, got {port!r}")
        self._ctl = _connect(host, int(port), timeout_s)
        self._obs = _connect(host, int(port), timeout_s)
        self._obs_lock = threading.Lock()
        hello = self._call(self._ctl, Message("hello"), "hello")
        send_message(self._obs, Message("hello", {"channel": "observation"}))
        self._expect(recv_message(self._obs), "hello")
        self.dt = float(hello.meta["dt"])
        self.mode = str(hello.meta["mode"])
        self.task = hello.meta.get("task")
        self.missed_ticks = 0
        self.fault: RemoteFault | None = None
        self._state = self._call(self._ctl, Message("reset", {"seed": int(seed)}), "state") \
            if seed is not None else self._call(self._ctl, Message("read"), "state")
        self._take(self._state)

    # -- the interface ---------------------------------------------------------------------------
    def read(self) -> RobotReading:
        """The state of the latest tick seen (no round trip)."""
        st = self._state
        return RobotReading(float(st.meta["t"]), np.array(st.arrays["tcp_pose"]),
                            np.array(st.arrays["tcp_twist"]), np.array(st.arrays["wrench"]),
                            float(st.meta["gripper"]))

    def send(self, cmd: MotionForceCommand) -> None:
        """Stream ``cmd``; raises ``CommandRejected`` (the previous command keeps running) or
        ``ControllerFault`` (latched on the server) with the server's message."""
        send_message(self._ctl, Message("command", {}, command_arrays(cmd)))
        reply = recv_message(self._ctl)
        if reply.type == "ok":
            return
        if reply.type == "rejected":
            raise CommandRejected(reply.meta["message"])
        if reply.type == "fault":
            raise ControllerFault(reply.meta["message"])
        self._expect(reply, "ok")

    def observation(self) -> dict:
        """The sensor observation dict (images included), over the observation channel; safe to
        call from an inference thread while the control loop runs."""
        with self._obs_lock:
            send_message(self._obs, Message("observation"))
            msg = self._expect(recv_message(self._obs), "observation")
        a, m = msg.arrays, msg.meta
        images: dict[str, dict] = {}
        for name, t_img in m["image_t"].items():
            p = f"images/{name}/"
            images[name] = {"rgb": np.array(a[p + "rgb"]), "t": float(t_img),
                            "depth": np.array(a[p + "depth"]) if p + "depth" in a else None,
                            "K": np.array(a[p + "K"]), "pose": np.array(a[p + "pose"])}
        return {"t": float(m["t"]), "tcp_pose": np.array(a["tcp_pose"]),
                "tcp_twist": np.array(a["tcp_twist"]), "wrench": np.array(a["wrench"]),
                "q": np.array(a["q"]), "gripper": float(m["gripper"]), "images": images,
                "meta": m["meta"]}

    def wait(self) -> None:
        """Return at the server's next tick (see the module docstring)."""
        after = int(self._state.meta["tick"])
        self._state = self._call(self._ctl, Message("wait", {"after": after}), "state")
        self._take(self._state)

    def close(self) -> None:
        """Say goodbye and close both connections (the server keeps running)."""
        for sock in (self._ctl, self._obs):
            try:
                send_message(sock, Message("close"))
                recv_message(sock)
            except OSError:
                pass  # the server is already gone: nothing left to release
            finally:
                sock.close()

    # -- internals -------------------------------------------------------------------------------
    def _take(self, st: Message) -> None:
        self.missed_ticks = int(st.meta["missed_ticks"])
        f = st.meta.get("fault")
        self.fault = None if f is None else RemoteFault(float(f["t"]), str(f["reason"]))

    @staticmethod
    def _expect(msg: Message, kind: str) -> Message:
        if msg.type != kind:
            raise WireError(f"expected a {kind!r} reply, got {msg.type!r}: "
                            f"{msg.meta.get('message', '')}")
        return msg

    def _call(self, sock: socket.socket, msg: Message, kind: str) -> Message:
        send_message(sock, msg)
        return self._expect(recv_message(sock), kind)
