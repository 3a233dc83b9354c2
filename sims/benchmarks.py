"""Benchmarks of the simulated arm behind ``fp-adapter bench controller`` and ``bench
robot-loop`` (registered by the simulator's plug-in, :mod:`fp_adapter_sims.plugin`); each returns a
JSON-ready dict.

Timings on shared CPUs are noisy: every figure is compared as a ratio of quantities measured in the
same run, never against a number from another run.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

__all__ = ["bench_controller", "bench_robot_loop", "ROBOT_LOOP_CASES"]


def bench_controller(backend: str = "pybullet", ticks: int = 3000, blocks: int = 5,
                     force_n: float = 15.0) -> dict:
    """Cost of one 1 kHz tick of the closed loop while pressing ``force_n`` on a compliant surface.

    Per tick: ``read()`` (sensing: joints + F/T conversion), ``compute()`` (pinocchio + the hybrid
    law) and ``step()`` (torque check + physics). ``physics_step_us`` is the mean of ``step()``,
    ``full_step_us`` the mean of all three, ``ratio = full / physics``; both come from the same
    ticks. The median over ``blocks`` blocks of ``ticks`` ticks is reported.
    """
    from fp_adapter.runtime.controller_types import MotionForceCommand
    from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
    from fp_adapter.runtime.robot_model import RobotModel
    from fp_adapter.spatial import frame_with_z, matrix_to_quat
    from fp_adapter_sims.scenes import make_backend, press_surface

    be = make_backend(backend)
    spec, normal, along = press_surface()
    be.add_object(spec)
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    R = frame_with_z(-normal, along)
    p = np.array([0.55, 0.0, 0.10]) + 0.005 * normal
    st = be.reset(model.ik(p, R, np.array(be.config.q0)))
    quat = matrix_to_quat(R)
    ctl.set_command(MotionForceCommand(
        pose=np.concatenate([p, quat]), wrench=[0, 0, force_n, 0, 0, 0], force_frame=quat,
        force_axes=(False, False, True, False, False, False)))
    for _ in range(1500):  # touch down and settle; also compiles the numba kernels
        st = be.read()
        be.step(ctl.compute(st.t, st.q, st.dq, st.wrench))
    pc = time.perf_counter
    per_block = []
    forces = []
    for _ in range(blocks):
        t_read = t_ctl = t_step = 0.0
        for _ in range(ticks):
            a = pc()
            st = be.read()
            b = pc()
            tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
            c = pc()
            be.step(tau)
            d = pc()
            t_read += b - a
            t_ctl += c - b
            t_step += d - c
        forces.append(-float(st.wrench[:3] @ normal))
        per_block.append((t_read / ticks, t_ctl / ticks, t_step / ticks))
    be.close()
    arr = np.array(per_block) * 1e6
    full = arr.sum(axis=1)
    med = lambda x: float(statistics.median(x))  # noqa: E731
    return {
        "backend": backend,
        "ticks": ticks * blocks,
        "physics_step_us": round(med(arr[:, 2]), 2),
        "sensing_us": round(med(arr[:, 0]), 2),
        "controller_us": round(med(arr[:, 1]), 2),
        "full_step_us": round(med(full), 2),
        "ratio": round(med(full / arr[:, 2]), 3),
        "max_rate_hz": round(1e6 / med(full), 1),
        "contact_force_n": round(statistics.mean(forces), 3),
        "fault": ctl.fault is not None,
    }



#: The cases of :func:`bench_robot_loop`: (where the policy runs, how it spends its time).
ROBOT_LOOP_CASES = (("thread", "none"), ("thread", "sleep"), ("thread", "spin"),
                    ("process", "spin"))


def bench_robot_loop(seconds: float = 3.0, inference_s: float = 0.08,
                     cases: tuple[tuple[str, str], ...] = ROBOT_LOOP_CASES,
                     task: str = "push-and-flip") -> dict:
    """The 1 kHz control loop's jitter against a robot in another process: a realtime
    ``fp_adapter_sims.robot_server`` (1 kHz on its wall clock, no rendering) driven over the loopback
    socket by :func:`fp_adapter.evaluation.rollout.run_trial` with the threaded runner, the global
    policy being
    :class:`SlowHoldPolicy` (``inference_s`` s per call) in a thread of the loop's process or in
    its own process (:class:`fp_adapter.runtime.process_policy.ProcessPolicy`). Per case, ``seconds`` s
    of robot time after an untimed 0.3 s warm-up: the tick period's p50 / p99 / max (ms),
    ``missed_ticks`` (server ticks that ran without a new command) and their share, the global
    calls, and the load average (the loop and the server need a core each: on a loaded machine
    the figures measure the load)."""
    import dataclasses
    import functools
    import os

    from fp_adapter.evaluation.benchmarks import SlowHoldPolicy
    from fp_adapter.evaluation.rollout import RolloutConfig, run_trial
    from fp_adapter.runtime.process_policy import ProcessPolicy
    from fp_adapter.runtime.socket_robot import SocketRobot
    from fp_adapter_sims.robot_server import spawn_sim_server

    cfg = RolloutConfig(task=task, method="global+scheduler", runner="threaded",
                        max_duration_s=float(seconds), image_size=16, cameras=(), trace=False)
    out: dict = {"seconds": float(seconds), "inference_s": float(inference_s), "task": task,
                 "cores": os.cpu_count(), "cases": {}}
    with spawn_sim_server(task, "realtime", 16, (), render=False) as srv:
        warm = SocketRobot(port=srv.port)  # untimed: compiles the scheduler's kernels
        try:
            run_trial(SlowHoldPolicy(0.0, "none"), warm, 0,
                      dataclasses.replace(cfg, max_duration_s=0.3))
        finally:
            warm.close()
        for where, work in cases:
            factory = functools.partial(SlowHoldPolicy, inference_s, work)
            policy = ProcessPolicy(factory) if where == "process" else factory()
            robot = SocketRobot(port=srv.port)
            try:
                res = run_trial(policy, robot, 0, cfg)
            finally:
                robot.close()
                if where == "process":
                    policy.close()
            loop = res.control_loop
            ticks = max(int(round(res.sim_s / robot.dt)), 1)
            out["cases"][f"{where}/{work}"] = {
                **loop["period_ms"], "cpu_ms_p50": loop["cpu_ms"]["p50"],
                "cpu_ms_p99": loop["cpu_ms"]["p99"], "loop_ticks": loop["ticks"],
                "server_ticks": ticks,
                "missed_ticks": loop["missed_ticks"],
                "missed_share": round(loop["missed_ticks"] / ticks, 4),
                "global_calls": res.inference_calls,
                "load_avg_1min": round(os.getloadavg()[0], 2)}
    return out
