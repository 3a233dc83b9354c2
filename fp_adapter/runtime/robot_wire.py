"""The loopback robot protocol: length-prefixed binary messages of named numpy arrays, no pickle.

This is the wire format between :class:`fp_adapter.runtime.socket_robot.SocketRobot` (the client, in
the control loop's process) and ``fp_adapter_sims.robot_server`` (a simulator in another process), the
shape a Flexiv RDK or libfranka bridge takes. One message on a TCP stream is::

    u32 header_len  (big-endian)
    u32 payload_len (big-endian)
    header          header_len bytes, UTF-8 JSON:
                    {"type": str, "meta": {...JSON values...},
                     "arrays": [{"name": str, "dtype": str, "shape": [int, ...]}, ...]}
    payload         payload_len bytes: the arrays' raw bytes, C order, one after another in
                    the order of "arrays"; each dtype is a numpy dtype string with explicit byte
                    order ("<f8", "|u1", "|b1"), so float64 values travel bit for bit

Messages (client -> server, then the server's reply):

* ``hello`` -> ``hello`` (meta: ``dt`` s, ``mode`` ``"stepped"`` or ``"realtime"``, ``task``);
* ``reset`` (meta ``seed``) -> ``state``: start an episode with layout ``seed``;
* ``read`` -> ``state``: the latest measured state;
* ``command`` (the :class:`~fp_adapter.runtime.controller_types.MotionForceCommand` fields as arrays,
  :func:`command_arrays`) -> ``ok``, or ``rejected`` / ``fault`` (meta ``message``);
* ``wait`` (meta ``after``: the tick counter of the state last seen) -> ``state``: stepped mode
  runs one tick; realtime mode returns the first state with a later tick;
* ``observation`` -> ``observation`` (arrays ``tcp_pose``, ``tcp_twist``, ``wrench``, ``q`` and
  per camera ``images/<name>/rgb``, ``.../K``, ``.../pose``, ``.../depth`` where rendered; meta
  ``t``, ``gripper``, per camera ``image_t``, and ``meta``, the observation's conventions);
* ``close`` -> ``ok``.

A ``state`` reply carries arrays ``tcp_pose`` (7,) m / ``[w, x, y, z]``, world; ``tcp_twist``
(6,) ``[v, w]`` m/s, rad/s, world axes, TCP point; ``wrench`` (6,) ``[f, m]`` N, N*m, robot on
environment about the TCP, world axes, gravity-compensated; and meta ``t`` (s from reset),
``tick`` (counter of executed 1 kHz ticks), ``gripper`` (m), ``missed_ticks`` (ticks that ran
without a new command since the previous tick, realtime mode), ``fault`` (null or
``{"t", "reason"}``). An ``error`` reply (meta ``message``) answers a malformed request.
"""

from __future__ import annotations

import json
import socket
import struct
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from fp_adapter.runtime.controller_types import MotionForceCommand

__all__ = ["Message", "WireError", "send_message", "recv_message", "command_arrays",
           "command_from_arrays", "MAX_MESSAGE_BYTES"]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # a 64 MiB bound: a corrupt length never allocates more
_PREFIX = struct.Struct(">II")
_DTYPES = {"<f8", "<f4", "<i8", "<i4", "|u1", "|b1"}


class WireError(ConnectionError):
    """A broken message or connection; the text says which field and value."""


@dataclass
class Message:
    """One message: ``type``, JSON ``meta`` and named ``arrays``."""

    type: str
    meta: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def encode(msg: Message) -> bytes:
    """The bytes of ``msg`` on the wire (module docstring)."""
    specs, blobs = [], []
    for name, value in msg.arrays.items():
        a = np.ascontiguousarray(value)
        if a.dtype.str not in _DTYPES:
            a = a.astype(a.dtype.newbyteorder("<")) if a.dtype.kind in "fi" else a
        if a.dtype.str not in _DTYPES:
            raise WireError(f"array {name!r}: dtype {a.dtype.str} is not one of {sorted(_DTYPES)}")
        specs.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape)})
        blobs.append(a.tobytes())
    header = json.dumps({"type": msg.type, "meta": msg.meta, "arrays": specs},
                        allow_nan=False).encode()
    payload = b"".join(blobs)
    if len(header) + len(payload) > MAX_MESSAGE_BYTES:
        raise WireError(f"message {msg.type!r} of {len(header) + len(payload)} bytes exceeds "
                        f"{MAX_MESSAGE_BYTES}")
    return _PREFIX.pack(len(header), len(payload)) + header + payload


def send_message(sock: socket.socket, msg: Message) -> None:
    """Write ``msg`` to ``sock`` (all of it)."""
    sock.sendall(encode(msg))


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise WireError(f"connection closed after {got} of {n} bytes")
        got += k
    return bytes(buf)


def recv_message(sock: socket.socket) -> Message:
    """Read one message from ``sock``; a malformed one raises :class:`WireError`."""
    n_header, n_payload = _PREFIX.unpack(_recv_exact(sock, _PREFIX.size))
    if n_header + n_payload > MAX_MESSAGE_BYTES:
        raise WireError(f"message length {n_header} + {n_payload} exceeds {MAX_MESSAGE_BYTES}")
    try:
        header = json.loads(_recv_exact(sock, n_header))
        kind, meta, specs = header["type"], header["meta"], header["arrays"]
    except (ValueError, KeyError, TypeError) as exc:
        raise WireError(f"malformed header: {exc}") from None
    payload = memoryview(_recv_exact(sock, n_payload))
    arrays, off = {}, 0
    for spec in specs:
        dtype = spec.get("dtype")
        if dtype not in _DTYPES:
            raise WireError(f"array {spec.get('name')!r}: dtype {dtype!r} is not one of "
                            f"{sorted(_DTYPES)}")
        shape = tuple(int(s) for s in spec["shape"])
        size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        if off + size > n_payload:
            raise WireError(f"array {spec['name']!r}: {size} bytes at offset {off} overrun the "
                            f"payload of {n_payload}")
        arrays[spec["name"]] = np.frombuffer(payload[off:off + size], dtype=dtype).reshape(shape)
        off += size
    if off != n_payload:
        raise WireError(f"payload of {n_payload} bytes holds {off} bytes of arrays")
    return Message(kind, meta, arrays)


_CMD_FIELDS = tuple(f.name for f in fields(MotionForceCommand))


def command_arrays(cmd: MotionForceCommand) -> dict[str, np.ndarray]:
    """``cmd``'s fields as float64 / bool arrays, named after the fields."""
    out = {}
    for name in _CMD_FIELDS:
        v = getattr(cmd, name)
        out[name] = (np.asarray(v, dtype=bool) if name == "force_axes"
                     else np.asarray(v, dtype="<f8"))
    return out


def command_from_arrays(arrays: dict[str, Any]) -> MotionForceCommand:
    """The :class:`MotionForceCommand` of :func:`command_arrays`' output (its own validation
    applies); a missing or extra field raises :class:`WireError`."""
    missing = sorted(set(_CMD_FIELDS) - set(arrays))
    extra = sorted(set(arrays) - set(_CMD_FIELDS))
    if missing or extra:
        raise WireError(f"command: missing fields {missing}, unknown fields {extra}")
    kw: dict[str, Any] = {}
    for name in _CMD_FIELDS:
        a = np.array(arrays[name])  # a writable copy
        if name == "force_axes":
            kw[name] = tuple(bool(x) for x in a)
        elif name == "max_force_axis_speed":
            kw[name] = tuple(float(x) for x in a)
        else:
            kw[name] = a
    cmd = MotionForceCommand(**kw)  # validates every field
    for name in ("pose", "force_frame"):  # as sent: normalising twice may move the last bit
        exact = np.array(kw[name], dtype=float)
        exact.setflags(write=False)
        object.__setattr__(cmd, name, exact)
    return cmd
