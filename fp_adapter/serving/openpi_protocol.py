"""openpi's policy-server wire protocol, implemented here (openpi's client package pins
numpy < 2): websockets carrying msgpack messages whose numpy arrays are encoded as openpi's
``msgpack_numpy`` does. Needs the optional extra ``fp-adapter[serve]`` (websockets, msgpack).

The protocol (openpi ``packages/openpi-client``: ``msgpack_numpy.py``,
``websocket_client_policy.py``; ``src/openpi/serving/websocket_policy_server.py``):

* the client connects (no compression, no message size limit); the server first sends one
  binary message, its metadata dict;
* then each client message is an observation dict, answered by one action dict (``"actions"``
  (H, D), plus e.g. ``"server_timing"``); a *text* message instead is the server's error
  (a traceback), after which it closes the connection;
* arrays travel as ``{b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str,
  b"shape": shape}``, numpy scalars as ``{b"__npgeneric__": True, b"data": item, b"dtype":
  dtype.str}``; object, void and complex arrays are refused (no pickle);
* ``GET /healthz`` answers ``200 OK``.

Our extension, invisible to openpi's own peers: a server whose metadata has
``{"fp_adapter": {"reset": True}}`` (``fp-adapter serve``) understands the message
``{"__fp_reset__": True}`` (answered ``{"reset": True}``), which :class:`OpenPIClient.reset`
sends at each episode start; to other servers it sends nothing.

:class:`OpenPIClientAdapter` (``--policy ws://HOST:PORT``) makes such a server the global
policy. Each observation goes out as fp_adapter's observation dict (module
:mod:`fp_adapter.plugins.global_policy`) plus openpi-style aliases ``"observation/state"`` (8,) float32
(TCP pose with its quaternion in the export's hemisphere, + gripper: the
``observation.state`` of ``fp-adapter export lerobot``) and ``"prompt"`` (the task name). The
reply's ``"actions"`` (N, 7 | 8) are absolute TCP poses [+ gripper] at the reply's ``"t"``
(absolute) or ``"t_rel"`` (s after the observation); without times, action k is due
``(k + 1) * action_dt`` after the observation (the export's timing; ``action_dt``: the reply's
``"dt"``, else the server metadata's ``"action_dt"``, else 0.1 s).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

# Imported here, not at the first inference: its imports (h5py, torch) take seconds on a loaded
# machine, which would count against the first call's validation deadline.
from fp_adapter.data.lerobot_export import hemisphere
from fp_adapter.plugins.global_policy import GlobalPolicyAdapter

__all__ = [
    "pack_array",
    "unpack_array",
    "packb",
    "unpackb",
    "require_protocol",
    "OpenPIClient",
    "OpenPIClientAdapter",
    "RESET_MESSAGE",
    "wire_observation",
    "round_trip_latency",
]

RESET_MESSAGE = {"__fp_reset__": True}
DEFAULT_ACTION_DT = 0.1


def require_protocol() -> tuple[Any, Any]:
    """The modules ``msgpack`` and ``websockets``, or a ``RuntimeError`` saying how to install
    the extra."""
    try:
        import msgpack
        import websockets  # noqa: F401  (websockets.sync is imported where used)
    except ImportError as exc:
        raise RuntimeError(f"the openpi protocol (ws:// policies, `fp-adapter serve`) needs "
                           f"pip install 'fp-adapter[serve]' ({exc})") from exc
    return msgpack, websockets


def pack_array(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays and scalars as openpi encodes them."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype on the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
                b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "detach") and hasattr(obj, "numpy"):  # a torch tensor
        return pack_array(obj.detach().cpu().numpy())
    raise TypeError(f"cannot send {type(obj).__name__} over the openpi protocol")


def unpack_array(obj: dict) -> Any:
    """msgpack ``object_hook``: the inverse of :func:`pack_array` (arrays are read-only views
    of the message, as in openpi)."""
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]),
                          shape=tuple(obj[b"shape"]))
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """One message: ``obj`` (dicts, lists, str, numbers, None, numpy) as msgpack bytes."""
    msgpack, _ = require_protocol()
    return msgpack.packb(obj, default=pack_array)


def unpackb(data: bytes) -> Any:
    """The object of one message (:func:`packb`'s inverse)."""
    msgpack, _ = require_protocol()
    return msgpack.unpackb(data, object_hook=unpack_array)


def wire_observation(obs: Mapping[str, Any]) -> dict[str, Any]:
    """The message sent for fp_adapter's observation dict ``obs``: the dict itself (``meta``
    reduced to its str / number / bool values) plus the openpi-style aliases of the module
    docstring."""
    msg = {k: v for k, v in obs.items() if k != "meta"}
    meta = obs.get("meta") or {}
    msg["meta"] = {str(k): v for k, v in meta.items()
                   if isinstance(v, (str, int, float, bool)) or v is None}
    pose = np.asarray(obs["tcp_pose"], float).copy()
    pose[3:] = hemisphere(pose[3:])
    msg["observation/state"] = np.concatenate(
        [pose, [float(obs.get("gripper", 0.0))]]).astype(np.float32)
    msg["prompt"] = str(meta.get("task", ""))
    return msg


class OpenPIClient:
    """A blocking client of an openpi-style policy server at ``uri`` (``ws://host:port``):
    ``infer(obs) -> dict``, ``reset()``, ``metadata`` (what the server sent on connecting).
    ``open_timeout_s``: how long to wait for the connection (a ``RuntimeError`` naming the URI
    after it, unlike openpi's client, which waits forever)."""

    def __init__(self, uri: str, open_timeout_s: float = 10.0) -> None:
        require_protocol()
        from websockets.sync.client import connect

        self.uri = uri
        self._stack = contextlib.ExitStack()  # websockets >= 17 wants connect() entered
        try:
            self._ws = self._stack.enter_context(connect(
                uri, compression=None, max_size=None, open_timeout=open_timeout_s))
            self.metadata = unpackb(self._ws.recv(timeout=open_timeout_s))
        except (OSError, TimeoutError) as exc:
            raise RuntimeError(f"policy server {uri}: cannot connect ({exc})") from exc
        if not isinstance(self.metadata, Mapping):
            raise RuntimeError(f"policy server {uri}: its first message is "
                               f"{type(self.metadata).__name__}, expected the metadata dict")

    def _call(self, msg: Any) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(packb(msg))
            reply = self._ws.recv()
        except ConnectionClosed as exc:
            raise RuntimeError(f"policy server {self.uri} closed the connection ({exc})") from exc
        if isinstance(reply, str):  # openpi: a text frame is the server's traceback
            raise RuntimeError(f"policy server {self.uri} failed: {reply.strip()}")
        out = unpackb(reply)
        if not isinstance(out, Mapping):
            raise RuntimeError(f"policy server {self.uri} replied {type(out).__name__}, "
                               f"expected a dict")
        return dict(out)

    def infer(self, obs: Mapping[str, Any]) -> dict:
        """Send one observation, return the server's reply dict."""
        return self._call(dict(obs))

    def reset(self) -> None:
        """Tell an ``fp-adapter serve`` server that an episode starts (nothing for others)."""
        caps = self.metadata.get("fp_adapter") if isinstance(self.metadata, Mapping) else None
        if isinstance(caps, Mapping) and caps.get("reset"):
            self._call(RESET_MESSAGE)

    def close(self) -> None:
        """Close the connection."""
        self._stack.close()


class OpenPIClientAdapter(GlobalPolicyAdapter):
    """``--policy ws://HOST:PORT``: an openpi-style policy server as the global policy (module
    docstring). The connection opens on construction; ``action_dt`` comes from the server's
    metadata (``"action_dt"``) when it says."""

    shape = "openpi"
    call_name = "infer"

    def __init__(self, uri: str, label: str | None = None, open_timeout_s: float = 10.0) -> None:
        client = OpenPIClient(uri, open_timeout_s)
        super().__init__(client, label or f"openpi server {uri}")
        meta = client.metadata
        self.action_dt = float(meta.get("action_dt", DEFAULT_ACTION_DT))
        self.image_size = meta.get("image_size")
        cams = meta.get("cameras")
        self.cameras = None if cams is None else tuple(str(c) for c in cams)
        if "train_seeds" in meta:  # the served policy's, for the seed-overlap warning
            self.train_seeds = client.train_seeds = meta["train_seeds"]

    def infer(self, obs: dict) -> Any:
        reply = self.target.infer(wire_observation(obs))
        if "t" in reply or "t_rel" in reply:
            return reply
        key = next((k for k in ("actions", "poses", "action") if k in reply), None)
        if key is None:
            return reply  # to_action_chunk names the missing key
        n = np.asarray(reply[key]).reshape(-1, np.asarray(reply[key]).shape[-1]).shape[0]
        dt = float(np.asarray(reply.get("dt", self.action_dt)).reshape(-1)[0])
        out = {k: v for k, v in reply.items() if k != "dt"}
        out["t_rel"] = dt * np.arange(1, n + 1)
        return out


def round_trip_latency(uri: str, obs: Mapping[str, Any], calls: int = 200,
                       warmup: int = 10) -> dict[str, float]:
    """Round-trip times of ``calls`` inferences of ``obs`` against the server at ``uri`` (after
    ``warmup``): ``p50_ms``, ``p95_ms``, ``mean_ms``, ``calls``, ``message_bytes``."""
    client = OpenPIClient(uri)
    try:
        msg = wire_observation(obs)
        for _ in range(warmup):
            client.infer(msg)
        dts = []
        for _ in range(calls):
            t0 = time.perf_counter()
            client.infer(msg)
            dts.append(time.perf_counter() - t0)
    finally:
        client.close()
    ms = np.asarray(dts) * 1e3
    return {"calls": int(calls), "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p95_ms": round(float(np.percentile(ms, 95)), 3),
            "mean_ms": round(float(ms.mean()), 3), "message_bytes": len(packb(msg))}
