"""The two drivers of a :class:`~fp_adapter.runtime.scheduler.Scheduler`'s inference (its module
docstring gives the logic they share): :class:`ThreadedRunner` runs each policy in a thread on the
wall clock (deployment), :class:`SimulatedRunner` runs each call synchronously on a simulated
clock and releases its result ``latency`` seconds later (replays, benchmarks, tests). Neither
ever blocks the control loop's :meth:`~fp_adapter.runtime.scheduler.Scheduler.tick`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fp_adapter.runtime.scheduler import Request, Scheduler

__all__ = ["SimulatedRunner", "ThreadedRunner"]


@dataclass
class _Job:
    req: Request
    result: Any
    error: BaseException | None
    t_done: float


class SimulatedRunner:
    """Inference on a simulated clock: call :meth:`poll` once per control tick, after
    :meth:`Scheduler.tick`. A launched policy runs synchronously; its result is handed in
    ``latency`` seconds of simulated time later: ``global_latency(i)`` / ``local_latency(i)`` for
    the i-th call (s), or the measured wall time of the call when None."""

    def __init__(self, scheduler: Scheduler,
                 global_latency: Callable[[int], float] | None = None,
                 local_latency: Callable[[int], float] | None = None) -> None:
        self.s = scheduler
        self.latency = {"global": global_latency, "local": local_latency}
        self._jobs: dict[str, _Job | None] = {"global": None, "local": None}
        self._calls = {"global": 0, "local": 0}

    def reset(self) -> None:
        """Reset the policies and forget jobs in flight."""
        for pol in (self.s.global_policy, self.s.local_policy):
            if pol is not None and hasattr(pol, "reset"):
                pol.reset()
        self._jobs = {"global": None, "local": None}
        self._calls = {"global": 0, "local": 0}

    def poll(self, t: float) -> None:
        """Deliver results due by ``t`` (s) and launch what the scheduler asks for."""
        s = self.s
        for kind, policy in (("global", s.global_policy), ("local", s.local_policy)):
            if policy is None:
                continue
            job = self._jobs[kind]
            if job is not None and t >= job.t_done - 1e-9:
                s.finish(job.req, job.result, t, job.error)
                self._jobs[kind] = job = None
            if job is None and s.launch_due(kind, t):
                req = s.begin(kind, t)
                t0 = time.perf_counter()
                result, err = None, None
                try:
                    result = policy(req.obs)
                except Exception as exc:  # noqa: BLE001 - any policy failure is a counted fault
                    err = exc
                fn = self.latency[kind]
                lat = (time.perf_counter() - t0) if fn is None else float(fn(self._calls[kind]))
                self._calls[kind] += 1
                self._jobs[kind] = _Job(req, result, err, t + max(lat, 0.0))


class ThreadedRunner:
    """Inference in real threads (deployment): one worker per policy. ``clock()`` must return the
    scheduler's time base (s); the default is the time of the latest tick. The control loop keeps
    calling :meth:`Scheduler.tick` at its own rate; nothing here ever waits on it."""

    def __init__(self, scheduler: Scheduler, clock: Callable[[], float] | None = None,
                 poll_s: float = 0.002) -> None:
        self.s = scheduler
        self.clock = clock or scheduler.now
        self.poll_s = poll_s
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        """Reset the policies and start the workers."""
        self._stop.clear()
        for kind, policy in (("global", self.s.global_policy), ("local", self.s.local_policy)):
            if policy is None:
                continue
            if hasattr(policy, "reset"):
                policy.reset()
            th = threading.Thread(target=self._worker, args=(kind, policy),
                                  name=f"fp-{kind}-inference", daemon=True)
            th.start()
            self._threads.append(th)

    def stop(self, timeout: float = 2.0) -> None:
        """Ask the workers to stop and wait up to ``timeout`` s for each."""
        self._stop.set()
        for th in self._threads:
            th.join(timeout)
        self._threads = []

    def __enter__(self) -> ThreadedRunner:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _worker(self, kind: str, policy) -> None:
        s = self.s
        period = s.config.dt_exec
        while not self._stop.is_set():
            t = self.clock()
            if not s.launch_due(kind, t):
                self._stop.wait(self.poll_s)
                continue
            req = s.begin(kind, t)
            result, err = None, None
            try:
                result = policy(req.obs)
            except Exception as exc:  # noqa: BLE001 - any policy failure is a counted fault
                err = exc
            s.finish(req, result, self.clock(), err)
            if kind == "local":  # 50 Hz: wait for the next period
                self._stop.wait(max(period - (self.clock() - t), 0.0))
