"""A simulated robot served over a loopback socket (the server of ``fp_adapter.runtime.robot_wire``).

``python -m fp_adapter_sims.robot_server --task flip --mode realtime --port 0`` builds a task
environment, prints ``LISTENING <port>`` on stdout and serves one client at a time: its control
connection (state, commands, ticks) and its observation connection (images). The arm runs the project's
1 kHz hybrid force-position controller, as a real arm runs its vendor's; the client's commands go
to it unchanged.

* ``--mode stepped``: one tick per ``wait`` request, so a trial over the socket is the same, bit
  for bit, as one on ``fp_adapter.runtime.robot_interface.SimRobot``;
* ``--mode realtime``: a thread ticks at 1 kHz on the wall clock (absolute schedule; a tick that
  is late runs at once) whatever the client does; each tick that runs without a new command since
  the previous tick counts as missed (``missed_ticks`` in every state).

Conventions are the library's: s from reset, m, ``[w, x, y, z]``, wrench of the robot on the
environment about the TCP in world axes.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fp_adapter.runtime.controller_types import CommandRejected, ControllerFault
from fp_adapter.runtime.robot_interface import SimRobot
from fp_adapter.runtime.robot_wire import (
    Message,
    WireError,
    command_from_arrays,
    recv_message,
    send_message,
)

__all__ = ["RobotServer", "main", "spawn_sim_server", "ServerProcess"]


class RobotServer:
    """Serves the :class:`SimRobot` ``robot`` (started) in ``mode`` on ``sock`` (listening)."""

    def __init__(self, robot: SimRobot, sock: socket.socket, mode: str) -> None:
        if mode not in ("stepped", "realtime"):
            raise ValueError(f"mode must be 'stepped' or 'realtime', got {mode!r}")
        self.robot, self.sock, self.mode = robot, sock, mode
        self._lock = threading.Condition()
        self._tick = 0
        self._missed = 0
        self._fresh = False  # a command arrived since the last tick
        self._stop = threading.Event()
        self.late_ticks = 0  # realtime: ticks that started > 1 period after their slot

    # -- the clock -------------------------------------------------------------------------------
    def _step(self) -> None:
        """One tick (the caller holds the lock)."""
        if not self._fresh:
            self._missed += 1
        self._fresh = False
        self.robot.wait()
        self._tick += 1
        self._lock.notify_all()

    def _realtime_loop(self) -> None:
        dt = self.robot.dt
        t0 = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            k += 1
            slot = t0 + k * dt
            while (now := time.perf_counter()) < slot:
                if slot - now > 3e-4:
                    time.sleep(slot - now - 2e-4)
            if now - slot > dt:
                self.late_ticks += 1
            with self._lock:
                self._step()

    # -- messages --------------------------------------------------------------------------------
    def _state(self) -> Message:
        r = self.robot.read()
        f = self.robot.fault
        return Message("state", {"t": r.t, "tick": self._tick, "gripper": r.gripper,
                                 "missed_ticks": self._missed,
                                 "fault": None if f is None else {"t": f.t, "reason": f.reason}},
                       {"tcp_pose": r.tcp_pose, "tcp_twist": r.tcp_twist, "wrench": r.wrench})

    def _observation(self) -> Message:
        with self._lock:
            obs = self.robot.observation()
        arrays = {k: np.asarray(obs[k], dtype=float) for k in ("tcp_pose", "tcp_twist", "wrench",
                                                               "q")}
        image_t = {}
        for name, img in obs["images"].items():
            p = f"images/{name}/"
            arrays[p + "rgb"] = np.asarray(img["rgb"])
            arrays[p + "K"] = np.asarray(img["K"], dtype=float)
            arrays[p + "pose"] = np.asarray(img["pose"], dtype=float)
            if img.get("depth") is not None:
                arrays[p + "depth"] = np.asarray(img["depth"], dtype=np.float32)
            image_t[name] = float(img["t"])
        return Message("observation", {"t": float(obs["t"]), "gripper": float(obs["gripper"]),
                                       "image_t": image_t, "meta": obs["meta"]}, arrays)

    def _handle(self, msg: Message) -> Message:
        kind = msg.type
        if kind == "hello":
            return Message("hello", {"dt": self.robot.dt, "mode": self.mode,
                                     "task": self.robot.task_name})
        if kind == "observation":
            return self._observation()
        with self._lock:
            if kind == "read":
                return self._state()
            if kind == "reset":
                if self.mode == "realtime":
                    return Message("error", {"message": "reset: only in stepped mode (the "
                                                        "realtime clock is already running)"})
                self.robot.start(int(msg.meta["seed"]))
                self._tick = self._missed = 0
                return self._state()
            if kind == "command":
                try:
                    cmd = command_from_arrays(msg.arrays)
                    self.robot.send(cmd)
                except CommandRejected as exc:
                    return Message("rejected", {"message": str(exc)})
                except ControllerFault as exc:
                    return Message("fault", {"message": str(exc)})
                self._fresh = True
                return Message("ok")
            if kind == "wait":
                after = int(msg.meta["after"])
                if self.mode == "stepped":
                    self._step()
                else:
                    while self._tick <= after and not self._stop.is_set():
                        self._lock.wait(0.1)
                return self._state()
        return Message("error", {"message": f"unknown message type {kind!r}"})

    def _serve(self, conn: socket.socket) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            while not self._stop.is_set():
                msg = recv_message(conn)
                if msg.type == "close":
                    send_message(conn, Message("ok"))
                    return
                try:
                    reply = self._handle(msg)
                except (KeyError, ValueError, TypeError, WireError) as exc:
                    reply = Message("error", {"message": f"{msg.type}: {exc}"})
                send_message(conn, reply)
        except (WireError, OSError):
            return  # the client went away
        finally:
            conn.close()

    def serve_forever(self) -> None:
        """Accept connections (each on its own thread) until the process ends."""
        if self.mode == "realtime":
            threading.Thread(target=self._realtime_loop, name="robot-1khz", daemon=True).start()
        while not self._stop.is_set():
            conn, _ = self.sock.accept()
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="push-and-flip")
    ap.add_argument("--backend", default="pybullet")
    ap.add_argument("--seed", type=int, default=0, help="layout seed of the first episode")
    ap.add_argument("--mode", choices=("stepped", "realtime"), default="stepped")
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--cameras", default="global", help="comma-separated camera names")
    ap.add_argument("--no-render", action="store_true", help="no camera images (realtime "
                    "benchmarks: a render takes tens of ms and would stall the 1 kHz clock)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0: a free port (printed)")
    args = ap.parse_args(argv)
    from fp_adapter_sims.plugin import make_task_env

    env = make_task_env(args.task, args.backend, args.image_size,
                        tuple(c for c in args.cameras.split(",") if c), None)
    env.render_images = not args.no_render
    robot = SimRobot(env)
    robot.start(args.seed)
    sock = socket.create_server((args.host, args.port))
    print(f"LISTENING {sock.getsockname()[1]}", flush=True)
    try:
        RobotServer(robot, sock, args.mode).serve_forever()
    finally:
        robot.close()
    return 0



@dataclass
class ServerProcess:
    """A running ``fp_adapter_sims.robot_server`` child: its ``port`` and process; :meth:`stop` ends
    it."""

    port: int
    proc: subprocess.Popen

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_sim_server(task: str = "push-and-flip", mode: str = "stepped", image_size: int = 32,
                     cameras: tuple[str, ...] = ("global",), backend: str = "pybullet",
                     render: bool = True, startup_timeout_s: float = 60.0) -> ServerProcess:
    """Start ``python -m fp_adapter_sims.robot_server`` (this interpreter, whose install provides
    ``fp_adapter_sims``; this checkout first on ``PYTHONPATH``) on a free loopback port; returns
    once it listens."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    cmd = [sys.executable, "-m", "fp_adapter_sims.robot_server", "--task", task, "--mode", mode,
           "--image-size", str(image_size), "--cameras", ",".join(cameras), "--backend", backend,
           "--port", "0", *([] if render else ["--no-render"])]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    line = _readline(proc, startup_timeout_s)
    if not line.startswith("LISTENING "):
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""
        raise RuntimeError(f"fp_adapter_sims.robot_server did not start: {line!r} {err[-2000:]}")
    return ServerProcess(int(line.split()[1]), proc)


def _readline(proc: subprocess.Popen, timeout_s: float) -> str:
    out: list[str] = []
    th = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    th.start()
    th.join(timeout_s)
    return out[0].strip() if out else f"(no line within {timeout_s} s)"


if __name__ == "__main__":
    sys.exit(main())
