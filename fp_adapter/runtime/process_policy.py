"""A policy in its own process, so that its inference does not share the control loop's GIL.

With :class:`~fp_adapter.runtime.runners.ThreadedRunner`, inference runs in threads of the control
loop's process: a policy that computes in Python (pre-processing, a Python-heavy model) holds
the GIL and the 1 kHz loop waits for it, up to the interpreter's switch interval (5 ms) at a
time. :class:`ProcessPolicy` runs the policy in a child process instead; the inference thread
only waits on a pipe (which releases the GIL) while the child computes.

The policy is built in the child by ``factory()`` (a picklable callable: a module-level class or
function, or a ``functools.partial`` of one), so nothing heavy is copied at start. Observations and
results travel through a ``multiprocessing`` pipe (pickled: both ends are this project's code).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from typing import Any

__all__ = ["ProcessPolicy"]


def _serve(conn, factory: Callable[[], Any]) -> None:
    """The child: build the policy, then answer ``("reset",)`` / ``("call", obs)`` until
    ``("close",)``; failures travel back as ``("error", text)``."""
    try:
        policy = factory()
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"building the policy failed: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    while True:
        msg = conn.recv()
        if msg[0] == "close":
            conn.send(("ok", None))
            return
        try:
            if msg[0] == "reset":
                if hasattr(policy, "reset"):
                    policy.reset()
                conn.send(("ok", None))
            else:
                conn.send(("ok", policy(msg[1])))
        except Exception as exc:  # noqa: BLE001 - the parent raises it as the call's error
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessPolicy:
    """A global or local policy (``reset()`` + ``__call__(obs)``) built by ``factory()`` in a
    child process (``start_method``: a ``multiprocessing`` start method; ``spawn`` is safe with
    threads). A call's exception in the child is raised here as ``RuntimeError`` with its type
    and message; :meth:`close` ends the child."""

    def __init__(self, factory: Callable[[], Any], start_method: str = "spawn",
                 start_timeout_s: float = 60.0) -> None:
        ctx = mp.get_context(start_method)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, factory), daemon=True,
                                 name="fp-policy")
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise RuntimeError(f"the policy process did not start within {start_timeout_s} s")
        self._result()

    def _result(self) -> Any:
        kind, value = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"policy process: {value}")
        return value

    def reset(self) -> None:
        self._conn.send(("reset",))
        self._result()

    def __call__(self, obs: Any) -> Any:
        self._conn.send(("call", obs))
        return self._result()

    def close(self) -> None:
        """Stop the child (politely, then by force after 5 s)."""
        if self._proc.is_alive():
            try:
                self._conn.send(("close",))
                self._conn.poll(5.0)
            except (OSError, EOFError):
                pass  # the child is gone already
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
        self._conn.close()
