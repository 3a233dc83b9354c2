"""Rollouts of a global policy on a robot: the 1 kHz loop of robot + Scheduler, with the policy's
inference asynchronous on the robot's clock, and stage-wise results.

Per 1 kHz tick (:func:`run_trial`), through the
:class:`~fp_adapter.runtime.robot_interface.RobotInterface` only: read the robot, ``Scheduler.tick`` ->
one atomic ``MotionForceCommand``, deliver/launch inference, send the command, ``wait()`` for the
next control period. Inference runs on one of two runners (``RolloutConfig.runner``):
``"simulated"`` (:class:`~fp_adapter.runtime.runners.SimulatedRunner`: a launched inference runs
synchronously and its chunk is released ``latency`` s of robot time later; the latency is the
measured wall time of the call, or injected with ``RolloutConfig.latency_s``) or ``"threaded"``
(:class:`~fp_adapter.runtime.runners.ThreadedRunner`: inference threads on the wall clock, for a robot
that ticks in real time, such as the ``socket`` robot of :mod:`fp_adapter.runtime.socket_robot`; the
result then has ``control_loop``, the loop's tick periods, :func:`loop_timing`). A simulator
offers an evaluator side channel (``robot.evaluator``,
:class:`~fp_adapter.runtime.robot_interface.TrialEvaluator`) that starts the seeded episode, gives the
task's limits and duration and scores stages (at 50 Hz); a robot without one is not scored. A
trial ends at the task's duration (or ``max_duration_s``), ``tail_s`` after success, or when the
controller latches a fault. The simulated robot comes from the robot registry (``"sim"``,
:func:`make_robot`): this module never imports a simulator.

**Methods** (``RolloutConfig.method``, :data:`fp_adapter.methods.RUN_METHODS`):

* ``"global"``: the global policy alone, executed the conventional way: blocking inference, each
  chunk played from its start, linear interpolation (the paper's vision-only baselines);
* ``"global+scheduler"``: the global policy alone through the dual-policy scheduler (DTW
  alignment, acceleration-continuous planning), position control only;
* ``"force-policy"``: the global policy and the local force policy
  (:class:`~fp_adapter.learning.local_inference.LocalForcePolicy`, 50 Hz) through the scheduler and its
  router: the local policy takes authority when its predicted mask engages force axes and
  the hybrid controller regulates the reference wrench on them.

Result keys (:func:`summarize`, shared with the evaluation command): ``task``, ``backend``,
``method``, ``policy``, ``privileged``, ``trials``, ``seed``, ``stages`` (accumulated stage-wise
success, 0.5 for a half-credit partial, averaged over trials), ``final`` (the last stage's mean:
the task's figure in the paper), ``success_rate`` (trials with every stage complete), the task's
metrics averaged over trials (push-and-flip: ``pushed_distance_cm``, ``max_tilt_deg``),
``max_contact_force_n`` (largest F/T force norm over all trials, N), ``faults`` (controller fault
latches + rejected commands, summed), ``scheduler_faults`` (inference errors, rejected chunks,
deadline misses, summed), ``inference_s_mean``, ``latency``, ``sim_s``, ``wall_s``, ``per_trial``
and ``note``; ``global_inference_failures`` (global calls that raised, were rejected or came
late), ``local_inference_errors`` (local calls that raised or were rejected; 0 without a local
policy) and ``policy_stops`` (trials stopped because a policy kept failing for
``SchedulerConfig.fail_stop_s``: the trial's ``stop_reason`` says which and why) in every result;
with a local policy also ``local_authority_fraction`` (share of the 50 Hz steps under local
authority), ``local`` (its call / clip counts), ``local_latency_ms`` (``p50`` / ``p95`` of the
wall time of its calls inside the rollout, ms, pooled over trials) and ``local_fallback_trials``.
A force-policy trial whose local policy never produced a valid output is scored as a failure of
the method: every stage 0 and ``success`` False, with ``stages_measured`` and the reason in
``local_fallback``. Each trial is a :class:`~fp_adapter.evaluation.results.TrialResult`, the
typed result every consumer shares (the JSON keys are its fields); ``trace=True`` keeps a 50 Hz
trace per trial (``t``, ``wrench``, ``tcp_pose``, ``authority``) in its ``trace``. Every result also has
``free_space_engagements`` (engagements of force control without contact,
:mod:`fp_adapter.runtime.free_space`, summed; per trial also ``engaged_without_contact_s``),
``controller_limits`` (the impedance, max contact wrench and force-axis speed cap commanded, with
their ``source``: ``"task:<name>"`` or ``"override"``), ``router`` and ``contact_gate_n`` (method
``force-policy``; else None).

**Controller limits.** Every trial commands its task's
:class:`~fp_adapter.runtime.contact_limits.ContactLimits` (``Task.contact_limits``: Cartesian impedance,
max contact wrench, force-axis speed cap), checked against the controller's ``ControllerLimits``; they
replace those fields of ``SchedulerConfig.command`` and bound the local policy's reference wrench
(``SchedulerConfig.max_wrench``). ``RolloutConfig.controller_limits`` overrides fields of them
explicitly; the result says which.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fp_adapter.evaluation.results import TrialResult
from fp_adapter.methods import RUN_METHODS
from fp_adapter.runtime.contact_limits import ContactLimits
from fp_adapter.runtime.controller_types import CommandRejected, ControllerFault
from fp_adapter.runtime.free_space import engaged_without_contact_s, free_space_engagements
from fp_adapter.runtime.policies import Observation
from fp_adapter.runtime.robot_interface import (
    RobotInterface,
    SimRobot,
    TrialEvaluator,
    evaluator_of,
    latched_fault,
)
from fp_adapter.runtime.router import DEFAULT_ROUTER, router_config
from fp_adapter.runtime.runners import SimulatedRunner, ThreadedRunner
from fp_adapter.runtime.scheduler import Scheduler, SchedulerConfig

__all__ = [
    "METHOD",
    "scheduler_config",
    "resolve_contact_limits",
    "check_limit_overrides",
    "RolloutConfig",
    "PrivilegedFeed",
    "resolve_task",
    "make_env",
    "make_robot",
    "first_observation",
    "loop_timing",
    "run_trial",
    "evaluate",
    "summarize",
]

METHOD = "global+scheduler"  # the default
METHOD_NOTES = {
    "global": "global policy alone, sequential execution (blocking inference, linear "
              "interpolation), position control",
    "global+scheduler": "global policy alone through the dual-policy scheduler (DTW alignment, "
                        "acceleration-continuous planning), position control",
    "force-policy": "global policy + local force policy through the scheduler and router, "
                    "hybrid force-position control on the axes the local mask engages",
}
_SCHED_FAULT_KEYS = ("inference_errors", "malformed", "nonfinite", "workspace", "infeasible",
                     "deadline_misses", "command_errors")
RUNNERS = ("simulated", "threaded")


@dataclass(frozen=True)
class RolloutConfig:
    """``trials`` episodes of ``task`` on ``backend``; trial k uses layout seed ``seed + k``.

    ``latency_s``: injected inference latency (s), None: the measured wall time of each call.
    ``image_size``: square camera renders (px); ``cameras``: names of ``default_cameras`` to
    render (None: all). ``max_duration_s``: cap on simulated seconds per trial (None: the task's
    duration). ``tail_s``: simulated seconds kept after success. ``stop_on_fault``: end a trial
    when the controller latches a fault. ``scheduler``: the scheduler's configuration (its
    router by default: ``router`` with ``contact_gate_n``,
    :func:`fp_adapter.runtime.router.router_config`; its impedance, max contact wrench and speed cap are
    replaced by the task's limits in each trial). ``controller_limits``: explicit overrides of the
    task's limits, a dict of
    :class:`~fp_adapter.runtime.contact_limits.ContactLimits` fields (None: the task's own).
    ``runner``: ``"simulated"`` (:class:`~fp_adapter.runtime.runners.SimulatedRunner`: inference runs
    synchronously and its result is released on the robot's clock, reproducible) or
    ``"threaded"`` (:class:`~fp_adapter.runtime.runners.ThreadedRunner`: inference in threads on the
    wall clock, for a robot whose ``wait()`` paces the loop in real time).
    """

    task: str = "push-and-flip"
    backend: str = "pybullet"
    trials: int = 1
    seed: int = 0
    latency_s: float | None = None
    image_size: int = 128
    cameras: tuple[str, ...] | None = None
    max_duration_s: float | None = None
    tail_s: float = 0.6
    stop_on_fault: bool = True
    method: str = METHOD
    scheduler: SchedulerConfig | None = None
    local_latency_s: float | None = None
    variant: str = "default"
    trace: bool = False
    contact_gate_n: float | None = None
    router: str = DEFAULT_ROUTER
    controller_limits: dict | None = None
    runner: str = "simulated"

    def __post_init__(self) -> None:
        if self.method not in RUN_METHODS:
            raise ValueError(f"unknown method {self.method!r}; methods are "
                             f"{', '.join(RUN_METHODS)}")
        if self.runner not in RUNNERS:
            raise ValueError(f"unknown runner {self.runner!r}; runners are {', '.join(RUNNERS)}")
        if self.runner == "threaded" and (self.latency_s is not None
                                          or self.local_latency_s is not None):
            raise ValueError("runner 'threaded' runs inference on the wall clock: latency_s and "
                             "local_latency_s (injected on the simulated clock) must be None")
        if self.scheduler is None:
            object.__setattr__(self, "scheduler",
                               scheduler_config(self.method, self.contact_gate_n, self.router))
        if self.controller_limits is not None:
            check_limit_overrides(self.controller_limits)
        if self.local_latency_s is not None and not (math.isfinite(self.local_latency_s)
                                                     and self.local_latency_s >= 0):
            raise ValueError(f"local_latency_s must be finite and >= 0 s, got "
                             f"{self.local_latency_s}")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if self.latency_s is not None and not (math.isfinite(self.latency_s)
                                               and self.latency_s >= 0):
            raise ValueError(f"latency_s must be finite and >= 0 s, got {self.latency_s}")
        if self.max_duration_s is not None and not self.max_duration_s > 0:
            raise ValueError(f"max_duration_s must be > 0 s, got {self.max_duration_s}")


def scheduler_config(method: str, contact_gate_n: float | None = None,
                     router: str = DEFAULT_ROUTER) -> SchedulerConfig:
    """The execution layer of ``method``: ``global`` plays whole chunks after blocking inference
    with linear interpolation; the others use the scheduler's defaults (DTW, ruckig). The DTW
    time is fixed at 1 ms so that simulated runs are reproducible. ``router`` with
    ``contact_gate_n`` (N): the router (:func:`fp_adapter.runtime.router.router_config`; the default is
    the contact-gated one, ``"paper"`` the mask-only router of the paper)."""
    rc = router_config(router, contact_gate_n)
    if method == "global":
        return SchedulerConfig(mode="sequential", interpolation="linear", dtw_time=1e-3,
                               router=rc)
    return SchedulerConfig(dtw_time=1e-3, router=rc)


def check_limit_overrides(overrides: dict) -> None:
    """Raise ``ValueError`` for an override dict whose keys are not
    :class:`~fp_adapter.runtime.contact_limits.ContactLimits` fields or whose values it rejects."""
    names = {f.name for f in dataclasses.fields(ContactLimits)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"controller_limits: unknown field(s) {unknown}; fields are "
                         f"{sorted(names)}")
    ContactLimits(**overrides)  # shapes and signs, before any trial runs


def resolve_contact_limits(task: Any, overrides: dict | None, controller_limits: Any):
    """The :class:`~fp_adapter.runtime.contact_limits.ContactLimits` a trial of ``task`` (anything with
    ``name`` and ``contact_limits``) commands and their source: ``(task.contact_limits,
    "task:<name>")``, or with ``overrides`` (a dict of its fields) applied, ``(..., "override")``.
    Raises ``ValueError`` unless they are within ``controller_limits`` (the controller's
    ``ControllerLimits``)."""
    return _apply_limits(getattr(task, "contact_limits", None), getattr(task, "name", task),
                         overrides, controller_limits)


def _apply_limits(base: Any, task_name: str, overrides: dict | None, controller_limits: Any):
    if not isinstance(base, ContactLimits):
        raise ValueError(f"task {task_name!r}: contact_limits must be a ContactLimits, got "
                         f"{type(base).__name__}")
    if overrides:
        check_limit_overrides(overrides)
        limits, source = dataclasses.replace(base, **overrides), "override"
    else:
        limits, source = base, f"task:{task_name}"
    limits.check_within(controller_limits, f"controller limits ({source})")
    return limits, source


def _trial_limits(ev: TrialEvaluator | None, overrides: dict | None):
    """The contact limits of a trial and their source: the evaluator's task's (see
    :func:`resolve_contact_limits`); without an evaluator the controller's defaults
    (``ContactLimits()``, source ``"default"``) or ``overrides`` applied to them
    (``"override"``), left for the robot's own controller to check."""
    if ev is not None:
        return _apply_limits(ev.contact_limits, ev.task_name, overrides, ev.controller_limits)
    if overrides:
        check_limit_overrides(overrides)
        return ContactLimits(**overrides), "override"
    return ContactLimits(), "default"


class PrivilegedFeed:
    """``feed(t)``: the privileged task state at episode time ``t`` (s) of the trial running now
    (what a privileged stand-in policy reads through ``PolicyContext.privileged_at``)."""

    def __init__(self) -> None:
        self.robot: TrialEvaluator | None = None  # the running trial's evaluator

    def __call__(self, t: float) -> dict:
        if self.robot is None:
            raise RuntimeError("no simulated trial is running: privileged state is unavailable")
        return self.robot.privileged_at(t)


def resolve_task(name: str, pm=None) -> str:
    """The registered task name for ``name`` (``flip`` -> ``push-and-flip``): the tasks' one
    resolver, :func:`fp_adapter.plugins.manager.resolve_task_name`."""
    from fp_adapter.plugins.manager import resolve_task_name

    return resolve_task_name(name, pm)


def make_robot(config: RolloutConfig, pm=None, robot: str = "sim", **options: Any) -> Any:
    """The registered robot ``robot`` (hook ``fp_register_robots``) for the trials of
    ``config``. The simulated robot ``"sim"`` gets the config's task, backend, cameras
    (``image_size`` px, only ``cameras`` when given) and object variant, not yet started (its
    evaluator starts each trial); any other robot gets ``options`` only."""
    from fp_adapter.plugins.manager import make_from_registry

    if robot == "sim":
        options = {"task": config.task, "backend": config.backend,
                   "image_size": config.image_size, "cameras": config.cameras,
                   "variant": config.variant, "seed": None, "plugins": pm, **options}
    return make_from_registry("robots", robot, pm, **options)


def make_env(task: str, backend: str, image_size: int = 128,
             cameras: tuple[str, ...] | None = None, pm=None, variant: str = "default"):
    """A (not yet reset) ``TaskEnv`` for the registered ``task`` (object ``variant``) on the
    registered ``backend``, rendering ``default_cameras(image_size)`` (only those named in
    ``cameras`` when given): the environment of the registered ``"sim"`` robot."""
    from fp_adapter.plugins.manager import make_from_registry

    robot = make_from_registry("robots", "sim", pm, task=task, backend=backend,
                               image_size=image_size, cameras=cameras, variant=variant, seed=None,
                               plugins=pm)
    return robot.env


def first_observation(robot: RobotInterface) -> Observation:
    """The scheduler-style observation of the robot's current state (with its sensor dict)."""
    r = robot.read()
    return Observation(r.t, r.tcp_pose, r.tcp_twist, r.wrench, None, robot.observation())


class _Timed:
    """The policy with the wall time (s) of each call recorded."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.durations: list[float] = []

    def reset(self) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def __call__(self, obs: Observation):
        t0 = time.perf_counter()
        try:
            return self.policy(obs)
        finally:
            self.durations.append(time.perf_counter() - t0)


class _Trace:
    """50 Hz samples of a trial: time (s), measured wrench (6,) (robot on environment, about the
    TCP, world axes), TCP pose (7,) and the authority (1: local) of the execution step."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, t: float, tcp_pose: np.ndarray, wrench: np.ndarray, local: bool) -> None:
        self.rows.append((t, wrench.copy(), tcp_pose.copy(), local))

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.rows:
            return {"t": np.zeros(0), "wrench": np.zeros((0, 6)), "tcp_pose": np.zeros((0, 7)),
                    "authority": np.zeros(0, np.int8)}
        t, w, p, a = zip(*self.rows, strict=True)
        return {"t": np.array(t), "wrench": np.stack(w), "tcp_pose": np.stack(p),
                "authority": np.array(a, dtype=np.int8)}


def run_trial(policy: Any, robot: Any, seed: int, config: RolloutConfig,
              feed: PrivilegedFeed | None = None, local: Any = None,
              on_step: Callable[[Any, Any, Any], None] | None = None) -> TrialResult:
    """One episode of ``policy`` (a scheduler ``GlobalPolicy``) with the optional ``local``
    policy (a scheduler ``LocalPolicy``, method ``force-policy``) on ``robot``, a
    :class:`~fp_adapter.runtime.robot_interface.RobotInterface`; returns the trial's figures, a
    :class:`~fp_adapter.evaluation.results.TrialResult` (keys: the module docstring).
    ``on_step(robot, reading, scheduled_command)`` is called at every 50 Hz execution step
    (video capture, probes).

    The loop uses the robot's interface only. A robot with an evaluator side channel
    (:func:`~fp_adapter.runtime.robot_interface.evaluator_of`; a simulator) starts the episode with
    layout ``seed``, gives the task's limits and duration and scores the trial; a robot without one runs
    from its current state for ``config.max_duration_s`` (required) with the controller's default
    contact limits (or ``config.controller_limits``), and the trial is not scored (``stages``
    empty, ``success`` None)."""
    if (local is None) != (config.method != "force-policy"):
        raise ValueError(f"method {config.method!r} "
                         + ("needs a local force policy" if local is None
                            else "runs the global policy alone: no local policy expected"))
    ev = evaluator_of(robot)
    if ev is None and config.max_duration_s is None:
        raise ValueError("a robot without an evaluator (no task to end the trial) needs "
                         "RolloutConfig.max_duration_s")
    wall0 = time.perf_counter()
    if ev is not None:
        ev.start(seed)
    if not isinstance(robot, RobotInterface):
        raise TypeError(f"run_trial needs a RobotInterface (read, send, observation, wait, close, "
                        f"dt), got {type(robot).__name__}; for a sims TaskEnv pass "
                        f"fp_adapter.runtime.robot_interface.SimRobot(env)")
    if feed is not None:
        feed.robot = ev
    timed = _Timed(policy)
    timed_local = None if local is None else _Timed(local)
    limits, limits_source = _trial_limits(ev, config.controller_limits)
    c = dataclasses.replace(config.scheduler, max_wrench=limits.max_contact_wrench,
                            command={**config.scheduler.command, **limits.command_fields()})
    sched = Scheduler(timed, local_policy=timed_local, config=c,
                      obs_fn=lambda t: robot.observation())
    threaded = config.runner == "threaded"
    if threaded:
        runner = ThreadedRunner(sched)
    else:
        lat, llat = config.latency_s, config.local_latency_s
        runner = SimulatedRunner(sched, global_latency=None if lat is None else (lambda i: lat),
                                 local_latency=None if llat is None else (lambda i: llat))
        runner.reset()
    if ev is None:
        t_end = config.max_duration_s
    else:
        t_end = ev.duration_s if config.max_duration_s is None else min(
            ev.duration_s, config.max_duration_s)
    t_success: float | None = None
    rejections = 0
    messages: list[str] = []
    fault = None
    stop_reason = None
    per_exec = int(round(c.dt_exec / c.dt_control))
    trace = _Trace() if config.trace else None
    steps_t: list[float] = []  # the 50 Hz steps: time (s), force control on, |f| (N)
    steps_engaged: list[bool] = []
    steps_f: list[float] = []
    local_steps = steps = 0
    max_force = 0.0  # N: the largest F/T force norm read after a tick
    tick_wall: list[float] = []  # threaded: perf_counter (s) at the start of each tick
    tick_cpu: list[float] = []  # threaded: the loop thread's CPU time (s) at the same instants
    k = 0
    r = robot.read()
    t0 = r.t
    missed0 = getattr(robot, "missed_ticks", None)
    try:
        if threaded:
            runner.start()
        while True:
            if threaded:
                tick_wall.append(time.perf_counter())
                tick_cpu.append(time.thread_time())
            out = sched.tick(r.t, r.tcp_pose, r.tcp_twist, r.wrench)
            if sched.stop_reason is not None:  # a policy kept failing: don't run blind
                stop_reason = f"t={r.t:.3f}s {sched.stop_reason}"
                break
            if k % per_exec == 0:  # the 50 Hz execution steps
                steps += 1
                local_steps += out.authority == "local"
                steps_t.append(r.t)
                steps_engaged.append(any(out.command.force_axes))
                steps_f.append(float(np.linalg.norm(r.wrench[:3])))
                if trace is not None:
                    trace.add(r.t, r.tcp_pose, r.wrench, out.authority == "local")
                if on_step is not None:
                    on_step(robot, r, out)
            k += 1
            if not threaded:
                runner.poll(r.t)
            try:
                robot.send(out.command)
            except (CommandRejected, ControllerFault) as exc:
                if isinstance(exc, ControllerFault) and latched_fault(robot) is None:
                    fault = f"t={r.t:.3f}s controller fault: {exc}"  # the robot's only report
                    if config.stop_on_fault:
                        break
                rejections += 1
                if len(messages) < 5:
                    messages.append(f"t={r.t:.3f}s {type(exc).__name__}: {exc}")
            robot.wait()
            r = robot.read()
            fx, fy, fz = r.wrench[:3].tolist()  # Python floats: the same arithmetic everywhere
            max_force = max(max_force, math.sqrt(fx * fx + fy * fy + fz * fz))
            t = r.t
            latched = latched_fault(robot)
            if latched is not None:
                fault = f"t={latched.t:.3f}s controller fault: {latched.reason}"
                if config.stop_on_fault:
                    break
            if ev is not None and t_success is None and ev.success():
                t_success = t
            if t - t0 >= t_end - 1e-9 or (t_success is not None
                                          and t - t_success >= config.tail_s):
                break
    finally:
        if threaded:
            runner.stop()
        if feed is not None:
            feed.robot = None
    stats = dict(sched.stats)
    extras = {} if ev is None else ev.extras()
    res = TrialResult(
        seed=int(seed),
        stages={} if ev is None else ev.scores(),
        success=None if ev is None else bool(ev.success()),
        sim_s=round(float(r.t - t0), 3),
        wall_s=round(time.perf_counter() - wall0, 3),
        max_contact_force_n=round(max_force, 3),
        free_space_engagements=free_space_engagements(steps_t, steps_engaged, steps_f),
        engaged_without_contact_s=round(engaged_without_contact_s(steps_t, steps_engaged,
                                                                  steps_f), 3),
        controller_limits={**limits.to_json(), "source": limits_source,
                           **({"overridden": sorted(config.controller_limits)}
                              if limits_source == "override" else {})},
        metrics={} if ev is None else ev.metrics(),
        controller_fault=fault,
        stop_reason=stop_reason,
        command_rejections=rejections,
        fault_messages=([fault] if fault else []) + ([stop_reason] if stop_reason else [])
        + messages,
        scheduler=stats,
        global_inference_failures=int(stats["global_failed"] + stats["global_late"]),
        local_inference_errors=int(stats["local_failed"]),
        inference_calls=len(timed.durations),
        inference_s_mean=(round(float(np.mean(timed.durations)), 5) if timed.durations
                          else None),
        disturbance_window=extras.get("disturbance_window"),
        disturbed="disturbance_window" in extras,
        control_loop=loop_timing(np.asarray(tick_wall), missed0,
                                 getattr(robot, "missed_ticks", None),
                                 np.asarray(tick_cpu)) if threaded else None,
        trace=None if trace is None else trace.arrays())
    if local is not None:
        res.local_authority_fraction = round(local_steps / max(steps, 1), 4)
        res.local = {key: int(getattr(local, key)) for key in
                     ("calls", "vision_updates", "wrench_clips") if hasattr(local, key)}
        ms = 1e3 * np.asarray(timed_local.durations, float)
        res.local_latency_ms = _quantiles_ms(ms)
        res.local_call_ms = ms  # raw, pooled and dropped by summarize()
        if stats["local_valid"] == 0:
            _score_as_method_failure(res, sched)
    return res


def loop_timing(tick_wall: np.ndarray, missed_start: int | None = None,
                missed_end: int | None = None, tick_cpu: np.ndarray | None = None) -> dict:
    """The wall-clock regularity of a control loop from ``tick_wall``, the ``perf_counter`` time
    (s) at the start of each tick: ``ticks``, the tick period's ``period_ms`` (``p50``, ``p99``,
    ``max``, ms) and, when the robot counts them (``robot.missed_ticks`` at the start and the end
    of the loop: control periods that passed without a new command), ``missed_ticks``; with
    ``tick_cpu`` (the loop thread's ``thread_time`` at the same instants, s) ``cpu_ms``, the CPU
    time the loop itself spent per tick (``p50``, ``p99``): what it needs of a free core."""
    periods = 1e3 * np.diff(tick_wall) if tick_wall.size > 1 else np.zeros(0)
    out: dict = {"ticks": int(tick_wall.size),
                 "period_ms": ({"p50": None, "p99": None, "max": None} if periods.size == 0 else
                               {"p50": round(float(np.percentile(periods, 50)), 4),
                                "p99": round(float(np.percentile(periods, 99)), 4),
                                "max": round(float(periods.max()), 4)})}
    if tick_cpu is not None and tick_cpu.size > 1:
        cpu = 1e3 * np.diff(tick_cpu)
        out["cpu_ms"] = {"p50": round(float(np.percentile(cpu, 50)), 4),
                         "p99": round(float(np.percentile(cpu, 99)), 4)}
    if missed_start is not None and missed_end is not None:
        out["missed_ticks"] = int(missed_end - missed_start)
    return out


def _quantiles_ms(ms: np.ndarray) -> dict:
    """``{"p50", "p95", "calls"}`` of call durations ``ms`` (milliseconds; None when empty)."""
    if ms.size == 0:
        return {"p50": None, "p95": None, "calls": 0}
    return {"p50": round(float(np.percentile(ms, 50)), 3),
            "p95": round(float(np.percentile(ms, 95)), 3), "calls": int(ms.size)}


def _score_as_method_failure(res: TrialResult, sched: Scheduler) -> None:
    """A force-policy trial whose local policy never produced a valid output ran the global
    policy alone: it is scored as a failure of the method (every stage 0, ``success`` False),
    with the stages the robot reached kept under ``stages_measured`` and the reason under
    ``local_fallback``."""
    last = next((e[2] for e in reversed(sched.events) if e[2].startswith("local ")), "no call")
    res.local_fallback = (f"the local policy produced no valid output in "
                          f"{sched.stats['local_launched']} calls (last: {last}): the global "
                          f"policy ran alone, scored as a failure of force-policy")
    res.stages_measured = res.stages
    res.stages = dict.fromkeys(res.stages, 0.0)
    res.success = False


def summarize(trials: list[TrialResult], config: RolloutConfig, policy: str = "",
              privileged: bool = False, stage_names: tuple[str, ...] = ()) -> dict:
    """The result object of a set of trials (keys in the module docstring; ``per_trial`` holds
    the :class:`~fp_adapter.evaluation.results.TrialResult` objects, their ``local_call_ms``
    pooled into ``local_latency_ms`` and dropped)."""
    names = stage_names or tuple(trials[0].stages)
    stages = {n: round(float(np.mean([tr.stages[n] for tr in trials])), 4) for n in names}
    metric_keys = list(dict.fromkeys(k for tr in trials for k in tr.metrics))
    sched_faults = {k: int(sum(tr.scheduler.get(k, 0) for tr in trials))
                    for k in _SCHED_FAULT_KEYS}
    lat = [tr.inference_s_mean for tr in trials if tr.inference_s_mean is not None]
    out = {
        "task": config.task,
        "backend": config.backend,
        "method": config.method,
        "variant": config.variant,
        "policy": policy,
        "privileged": bool(privileged),
        "trials": len(trials),
        "seed": config.seed,
        "stages": stages,
        "final": stages[names[-1]] if names else None,
        "success_rate": round(float(np.mean([bool(tr.success) for tr in trials])), 4),
    }
    engaged = [tr.engaged_without_contact_s for tr in trials
               if tr.engaged_without_contact_s is not None]
    if engaged:
        out["engaged_without_contact_s"] = round(float(np.mean(engaged)), 3)
    for k in metric_keys:  # a metric some trials lack (e.g. never scraped) averages the others
        out[k] = round(float(np.mean([tr.metrics[k] for tr in trials if k in tr.metrics])), 3)
    out.update({
        "max_contact_force_n": round(max(tr.max_contact_force_n for tr in trials), 3),
        "faults": int(sum((tr.controller_fault is not None) + tr.command_rejections
                          for tr in trials)),
        "scheduler_faults": sched_faults,
        "global_inference_failures": int(sum(tr.global_inference_failures or 0
                                             for tr in trials)),
        "local_inference_errors": int(sum(tr.local_inference_errors or 0 for tr in trials)),
        "policy_stops": int(sum(tr.stop_reason is not None for tr in trials)),
        **_limits_and_router(trials, config),
        "inference_s_mean": round(float(np.mean(lat)), 5) if lat else None,
        "latency": "measured" if config.latency_s is None else config.latency_s,
        "sim_s": round(sum(tr.sim_s for tr in trials), 3),
        "wall_s": round(sum(tr.wall_s for tr in trials), 3),
        "per_trial": trials,
        "note": METHOD_NOTES[config.method],
    })
    if trials[0].local_authority_fraction is not None:
        out["local_authority_fraction"] = round(float(np.mean(
            [tr.local_authority_fraction for tr in trials])), 4)
        out["local_wrench_clips"] = int(sum(tr.local.get("wrench_clips", 0) for tr in trials))
        out["local_fallback_trials"] = int(sum(tr.local_fallback is not None for tr in trials))
        raw = [np.asarray(tr.local_call_ms, float) for tr in trials if tr.local_call_ms is not None]
        for tr in trials:
            tr.local_call_ms = None
        if raw:
            out["local_latency_ms"] = _quantiles_ms(np.concatenate(raw))
    return out


def _limits_and_router(trials: list[TrialResult], config: RolloutConfig) -> dict:
    """``free_space_engagements`` (summed), ``controller_limits`` (one for all trials), ``router``
    and ``contact_gate_n``; the first two only when every trial records them."""
    out: dict = {}
    if all(tr.free_space_engagements is not None for tr in trials):
        out["free_space_engagements"] = int(sum(tr.free_space_engagements for tr in trials))
    if all(tr.controller_limits is not None for tr in trials):
        lims = [tr.controller_limits for tr in trials]
        if any(x != lims[0] for x in lims):
            raise ValueError(f"trials of one result commanded different controller limits: "
                             f"{lims[0]} and {next(x for x in lims if x != lims[0])}")
        out["controller_limits"] = lims[0]
    rc = config.scheduler.router
    local = config.method == "force-policy"
    out["router"] = rc.name if local else None
    out["contact_gate_n"] = rc.contact_gate_n if local else None
    return out


def evaluate(policy: Any, config: RolloutConfig, env: Any = None, feed: PrivilegedFeed | None = None,
             policy_name: str = "", privileged: bool = False,
             on_trial: Callable[[int, TrialResult], None] | None = None, pm=None,
             local: Any = None, robot: Any = None) -> dict:
    """Run ``config.trials`` trials of ``policy`` (with the ``local`` policy for method
    ``force-policy``) and :func:`summarize` them. ``robot``: a robot with an evaluator to reuse,
    or ``env``: a ``TaskEnv`` to reuse through :class:`~fp_adapter.runtime.robot_interface.SimRobot`
    (either closed by the caller), else the registered ``"sim"`` robot is made
    (:func:`make_robot`; closed here); ``on_trial(k, result)`` is called after each trial."""
    if env is not None and robot is not None:
        raise ValueError("evaluate: give env or robot, not both")
    own = env is None and robot is None
    if own:
        robot = make_robot(config, pm)
    elif robot is None:
        robot = SimRobot(env)
    ev = evaluator_of(robot)
    if ev is None:
        raise ValueError(f"evaluate scores trials: robot {type(robot).__name__} has no evaluator "
                         f"(use run_trial for an unscored run)")
    try:
        results = []
        for k in range(config.trials):
            res = run_trial(policy, robot, config.seed + k, config, feed, local)
            results.append(res)
            if on_trial is not None:
                on_trial(k, res)
        return summarize(results, config, policy_name, privileged, ev.stage_names)
    finally:
        if own:
            robot.close()
