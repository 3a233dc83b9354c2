"""``fp-adapter serve``: serve a global policy over openpi's websocket protocol
(:mod:`fp_adapter.serving.openpi_protocol`), so that it runs in its own environment (for example
LeRobot's, with its own torch) and ``--policy ws://HOST:PORT`` (or openpi's own
``WebsocketClientPolicy``) calls it. Needs only the ``serve`` extra (websockets, msgpack) besides
fp_adapter itself.

The served policy is anything ``wrap`` accepts: a plug-in file, an installed policy's name or a
``lerobot:PATH`` checkpoint. Each observation message (fp_adapter's observation dict) is answered
with the policy's chunk, normalised whatever form the policy returned it in: ``"actions"``
(N, 7) or (N, 8) absolute TCP poses [+ gripper], ``"t_rel"`` (N,) s after the observation's
``"t"``, ``"phi"`` when the policy gives one, and ``"server_timing"`` ``{"infer_ms"}`` as openpi's
server adds. A policy error is answered with a text message (openpi's error frame) and the
connection stays open, so that the client's scheduler can count the failure and go on.
"""

from __future__ import annotations

import http
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fp_adapter.plugins.global_policy import GlobalPolicyAdapter, to_action_chunk
from fp_adapter.runtime.action_chunk import ChunkError, validate_chunk
from fp_adapter.serving.openpi_protocol import packb, require_protocol, unpackb

__all__ = ["PolicyServer", "answer", "server_metadata", "bench_serve", "sample_observation",
           "spawn_serve"]


def _writable(obj: Any) -> Any:
    """Messages decode to read-only array views: give the policy writable copies."""
    if isinstance(obj, np.ndarray):
        return obj.copy()
    if isinstance(obj, Mapping):
        return {k: _writable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_writable(v) for v in obj]
    return obj


def server_metadata(adapter: GlobalPolicyAdapter) -> dict[str, Any]:
    """What the server sends on connecting: the policy's label, ``action_dt`` (s),
    ``image_size`` / ``cameras`` (what the client should render), ``train_seeds`` when the
    policy records them, and ``{"fp_adapter": {"reset": True}}`` (the reset extension)."""
    from fp_adapter import __version__

    meta: dict[str, Any] = {"policy": adapter.label, "action_dt": float(adapter.action_dt),
                            "fp_adapter": {"reset": True, "version": __version__}}
    if adapter.image_size is not None:
        meta["image_size"] = int(adapter.image_size)
    if adapter.cameras is not None:
        meta["cameras"] = [str(c) for c in adapter.cameras]
    target = getattr(adapter, "target", None)
    if target is not None and hasattr(target, "train_seeds"):
        seeds = target.train_seeds
        meta["train_seeds"] = None if seeds is None else [int(s) for s in seeds]
    return meta


def answer(adapter: GlobalPolicyAdapter, msg: Any) -> dict[str, Any]:
    """The reply to one decoded message (module docstring); ``ValueError`` / ``ChunkError`` for
    a malformed observation or output, anything the policy raises passes through."""
    if isinstance(msg, Mapping) and msg.get("__fp_reset__") is True:
        adapter.reset()
        return {"reset": True}
    if not isinstance(msg, Mapping) or "t" not in msg or "tcp_pose" not in msg:
        keys = sorted(map(str, msg)) if isinstance(msg, Mapping) else type(msg).__name__
        raise ValueError(f"expected fp_adapter's observation dict (with 't', 'tcp_pose', "
                         f"'wrench', 'images'), got {keys}")
    obs = _writable(dict(msg))
    t_obs = float(obs["t"])
    t0 = time.perf_counter()
    out = adapter.infer(obs)
    infer_ms = (time.perf_counter() - t0) * 1e3
    chunk = validate_chunk(to_action_chunk(out, t_obs, adapter.action_dt))
    actions = chunk.poses if chunk.gripper is None else np.concatenate(
        [chunk.poses, chunk.gripper[:, None]], axis=1)
    reply: dict[str, Any] = {"actions": actions, "t_rel": chunk.t - t_obs,
                             "server_timing": {"infer_ms": infer_ms}}
    if chunk.phi is not None:
        reply["phi"] = np.asarray(chunk.phi, float)
    return reply


class PolicyServer:
    """A websocket server of ``adapter`` on ``host:port`` (port 0: any free port; the bound one
    is :attr:`port` after :meth:`start`). Connections are served one thread each; inferences are
    serialised by a lock (one policy, one episode state)."""

    def __init__(self, adapter: GlobalPolicyAdapter, host: str = "127.0.0.1",
                 port: int = 8000) -> None:
        require_protocol()
        self.adapter = adapter
        self.host = host
        self.port = int(port)
        self.metadata = server_metadata(adapter)
        self._lock = threading.Lock()
        self._server = None
        self._thread: threading.Thread | None = None

    def _handle(self, conn) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            conn.send(packb(self.metadata))
            for data in conn:
                try:
                    msg = unpackb(data)
                    with self._lock:
                        reply = answer(self.adapter, msg)
                    conn.send(packb(reply))
                except (ChunkError, ValueError, TypeError, RuntimeError) as exc:
                    conn.send(f"{self.adapter.label}: {type(exc).__name__}: {exc}")
                except Exception as exc:  # noqa: BLE001 - the policy's own error, reported
                    conn.send(f"{self.adapter.label} raised {type(exc).__name__}: {exc}")
        except ConnectionClosed:
            pass

    @staticmethod
    def _health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def start(self) -> int:
        """Bind and serve in a background thread; returns the bound port."""
        from websockets.sync.server import serve

        self._server = serve(self._handle, self.host, self.port, compression=None,
                             max_size=None, process_request=self._health)
        self.port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        name="fp-adapter-serve", daemon=True)
        self._thread.start()
        return self.port

    @property
    def uri(self) -> str:
        """``ws://host:port`` of the running server."""
        return f"ws://{self.host}:{self.port}"

    def serve_forever(self) -> None:
        """Serve until interrupted (Ctrl-C)."""
        if self._server is None:
            self.start()
        try:
            assert self._thread is not None
            while self._thread.is_alive():
                self._thread.join(0.5)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop serving and close the socket."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None


def sample_observation(image_size: int = 128, seed: int = 0) -> dict[str, Any]:
    """An observation dict like the tasks' (two cameras of ``image_size`` px, random pixels;
    the tool pointing down), for protocol tests and the benchmark."""
    rng = np.random.default_rng(seed)
    K = np.array([[100.0, 0, image_size / 2], [0, 100.0, image_size / 2], [0, 0, 1]])
    cam = lambda: {"rgb": rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8),
                   "depth": None, "t": 0.0, "K": K.copy(),
                   "pose": np.array([0.5, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0])}
    return {"t": 0.5, "tcp_pose": np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]),
            "tcp_twist": np.zeros(6), "wrench": np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0]),
            "gripper": 0.0, "images": {"global": cam(), "wrist": cam()},
            "meta": {"task": "push-and-flip", "backend": "pybullet"}}


_HOLD_FILE = '''import numpy as np


def policy(obs):
    """Hold the pose for 1 s."""
    return {"poses": np.repeat(np.asarray(obs["tcp_pose"], float)[None], 10, axis=0),
            "t_rel": 0.1 * np.arange(1, 11)}
'''


def spawn_serve(args: list[str], python: str | None = None, timeout_s: float = 300.0,
                echo: bool = False) -> tuple[Any, str]:
    """Start ``python -m fp_adapter serve ARGS --port 0`` (``python``: this interpreter by
    default, or another environment's, such as LeRobot's) and wait until it prints the
    ``ws://HOST:PORT`` it bound; returns ``(process, uri)``. Its output (stdout and stderr) is
    drained in a thread (echoed to this stderr with ``echo``), so a talkative policy never blocks
    it and this process's stdout stays clean. A server that
    exits first, or prints no URI within ``timeout_s`` s, is a ``RuntimeError`` with the tail of
    its output (and is killed)."""
    import re
    import subprocess
    import sys
    from collections import deque

    proc = subprocess.Popen([python or sys.executable, "-m", "fp_adapter", "serve", *args,
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    tail: deque[str] = deque(maxlen=20)
    found: list[str] = []
    ready = threading.Event()

    def drain() -> None:
        for line in proc.stdout:
            tail.append(line)
            if echo:
                sys.stderr.write(line)
            m = None if found else re.search(r" on (ws://\S+)", line)
            if m is not None:
                found.append(m.group(1))
                ready.set()
        ready.set()  # stderr closed: the server exited

    threading.Thread(target=drain, name="fp-adapter-serve-stderr", daemon=True).start()
    if not ready.wait(timeout_s) or not found:
        proc.kill()
        proc.wait(10)
        why = "exited" if ready.is_set() else f"printed no ws:// URI within {timeout_s:.0f} s"
        raise RuntimeError(f"fp-adapter serve {' '.join(args)} {why}: {''.join(tail).strip()}")
    return proc, found[0]


def bench_serve(policy_file: str | None = None, calls: int = 500,
                image_size: int = 128) -> dict[str, Any]:
    """Loopback round-trip latency of the protocol (``fp-adapter bench serve``): ``fp-adapter
    serve`` of ``policy_file`` (default: a policy that holds the pose) in its own process on
    127.0.0.1 (in one process the client and server threads would share the GIL),
    :func:`~fp_adapter.serving.openpi_protocol.round_trip_latency` from this one."""
    import tempfile

    from fp_adapter.serving.openpi_protocol import round_trip_latency

    with tempfile.TemporaryDirectory() as tmp:
        if policy_file is None:
            policy_file = str(Path(tmp) / "hold.py")
            Path(policy_file).write_text(_HOLD_FILE)
        proc, uri = spawn_serve([policy_file])
        try:
            res = round_trip_latency(uri, sample_observation(image_size), calls=calls)
        finally:
            proc.terminate()
            proc.wait(10)
    return {**res, "image_size": int(image_size), "cameras": 2, "policy": str(policy_file),
            "transport": "websocket loopback (127.0.0.1), server in its own process"}
