"""Timing benchmarks behind ``fp-adapter bench``; each returns a JSON-ready dict. The benchmarks
of the simulated arm itself (``bench controller``, ``bench robot-loop``) are the simulator's, in
``fp_adapter_sims.benchmarks``.

Timings on shared CPUs are noisy: every figure is compared as a ratio of quantities measured in the
same run, interleaved, never against a number from another run.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["bench_dtw", "bench_scheduler", "bench_local_policy", "bench_local_policy_load",
           "SlowHoldPolicy"]


def _dtw_case(n: int, m: int, seed: int) -> tuple[np.ndarray, ...]:
    """A chunk of ``n`` waypoints at 50 Hz and a history of ``m`` samples at 200 Hz of one smooth
    turning movement, the chunk observed 0.1 s before the history ends, with a 0.5 mm offset."""
    from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

    rng = np.random.default_rng(seed)

    def poses(t):
        out = np.empty((t.size, 7))
        out[:, 0] = 0.5 + 0.06 * t + 0.01 * np.sin(3 * t)
        out[:, 1] = 0.03 * np.sin(1.7 * t)
        out[:, 2] = 0.3 + 0.01 * t**2
        for i, ti in enumerate(t):
            out[i, 3:] = matrix_to_quat(axis_angle_to_matrix([0.3, 0.2, 1.0], 0.4 * ti)
                                        @ np.diag([1.0, -1.0, -1.0]))
        return out

    t_obs = 1.0
    tp = t_obs + 0.02 * np.arange(n)
    P = poses(tp)
    P[:, :3] += rng.normal(0.0, 5e-4, 3)
    th = t_obs + 0.1 - 0.005 * np.arange(m)[::-1]
    return tp, P, th, poses(th)


def bench_dtw(sizes: tuple[tuple[int, int], ...] = ((20, 100), (50, 50)), calls: int = 100,
              blocks: int = 21, seed: int = 0) -> dict:
    """Our DTW chunk alignment against dtaidistance's C DTW on the same sizes, timed side by side.

    For each ``(chunk, history)`` size: ``ours`` is the whole public call the scheduler makes
    (:func:`fp_adapter.runtime.dtw_alignment.align_chunk`: finite-difference features, the weighted
    position / orientation / velocity cost, open-end DTW, the entry rule), ``dtaidistance`` is
    ``dtw_ndim.warping_path(a, b, use_c=True)`` on the same poses and velocities stacked into
    13-D rows (built outside the timing, in its favour). Blocks of ``calls`` calls alternate
    between the two; ``ours_us.<size>`` / ``dtaidistance_us.<size>`` are the median block means
    (us per call) and ``ratio.<size>`` the median over blocks of ours / theirs in adjacent blocks
    (robust to load that drifts over the run). Top-level ``ours_us`` / ``dtaidistance_us`` are the
    sums over the sizes, ``ratio`` the median paired ratio of those sums, ``ratio_max`` the worst
    size's ratio.
    """
    try:
        from dtaidistance import dtw_ndim
    except ImportError as exc:
        raise RuntimeError("bench dtw compares against dtaidistance, which is not installed: "
                           "pip install 'fp-adapter[test]'") from exc
    from fp_adapter.runtime.dtw_alignment import _features, align_chunk

    out: dict = {"calls": calls, "blocks": blocks}
    tot_ours = tot_theirs = 0.0
    ratios = []
    sum_o = np.zeros(blocks)
    sum_d = np.zeros(blocks)
    pc = time.perf_counter
    for n, m in sizes:
        tp, P, th, H = _dtw_case(n, m, seed)
        feats = []
        for t, X in ((tp, P), (th, H)):
            v, w = np.empty((t.size, 3)), np.empty((t.size, 3))
            _features(t, X, v, w)
            feats.append(np.ascontiguousarray(np.hstack([X, v, w])))
        a, b = feats

        def ours(tp=tp, P=P, th=th, H=H, n=n):
            return align_chunk(tp, P, th, H, t_obs=1.0, consumed=n, dt=0.02, window=n)

        def theirs(a=a, b=b):
            return dtw_ndim.warping_path(a, b, use_c=True)

        ours()
        theirs()
        per = {"ours": [], "theirs": []}
        for _ in range(blocks):
            for name, fn in (("ours", ours), ("theirs", theirs)):
                t0 = pc()
                for _ in range(calls):
                    fn()
                per[name].append((pc() - t0) / calls * 1e6)
        po, pd = np.array(per["ours"]), np.array(per["theirs"])
        o, d, r = float(np.median(po)), float(np.median(pd)), float(np.median(po / pd))
        key = f"{n}x{m}"
        out[f"ours_us.{key}"] = round(o, 2)
        out[f"dtaidistance_us.{key}"] = round(d, 2)
        out[f"ratio.{key}"] = round(r, 3)
        tot_ours += o
        tot_theirs += d
        sum_o += po
        sum_d += pd
        ratios.append(r)
    out["ours_us"] = round(tot_ours, 2)
    out["dtaidistance_us"] = round(tot_theirs, 2)
    out["ratio"] = round(float(np.median(sum_o / sum_d)), 3)
    out["ratio_max"] = round(max(ratios), 3)
    return out


#: The bench's extra runs: each swaps one ingredient of a main mode, so that the figures show which
#: ingredient does what. Name -> (replay mode, SchedulerConfig overrides).
SCHEDULER_ABLATIONS = {
    "dtw_noblend": ("dtw", {"blend_s": 0.0}),
    "dtw+linear": ("dtw+linear", {}),
    "latest+ruckig": ("latest+ruckig", {}),
    "temporal_ensemble+ruckig": ("temporal_ensemble+ruckig", {}),
    "weighted_average+ruckig": ("weighted_average+ruckig", {}),
}


def bench_scheduler(seed: int = 0, backend: str = "pybullet", duration_s: float | None = None,
                    ablations: bool = True) -> dict:
    """One fixed, seeded replay (:mod:`fp_adapter.evaluation.scheduler_replay`: a 10 Hz chunked policy
    with 50-400 ms latency and chunk-to-chunk inconsistency) executed under every mode.

    Main modes (each with its usual execution layer): ``sequential``, ``latest``,
    ``temporal_ensemble``, ``weighted_average`` (linear interpolation between 50 Hz waypoints, as
    conventional pipelines do) and ``dtw`` (ours: DTW dropout, cross-fade, ruckig). Keys per mode:
    ``sparc``, ``jerk`` (RMS m/s^3), ``force_jerk`` (RMS N/s), ``max_step_jump_mm``,
    ``path_error_mm``, ``retreat_mm``, ``tick_overhead_ms_p99`` (CPU time of ``Scheduler.tick``
    in the control thread) and ``tick_wall_ms_p99`` (wall clock, which includes preemption by
    other processes); top-level ``tick_overhead_ms_p99`` is the dtw mode's. ``goals`` checks the
    issue's targets over the main modes; ``ablations`` adds the runs of
    :data:`SCHEDULER_ABLATIONS`.
    """
    from fp_adapter.evaluation.scheduler_replay import REPLAY_MODES, run_replay

    runs = {m: (m, {}) for m in REPLAY_MODES}
    if ablations:
        runs.update(SCHEDULER_ABLATIONS)
    out: dict = {"backend": backend, "seed": seed, "latency_s": [0.05, 0.4],
                 "main_modes": list(REPLAY_MODES)}
    keys = ("sparc", "jerk", "force_jerk", "max_step_jump_mm", "path_error_mm", "retreat_mm",
            "tick_overhead_ms_p99", "tick_wall_ms_p99")
    wall = 0.0
    res = {}
    for name, (mode, cfg) in runs.items():
        r = run_replay(mode, backend=backend, seed=seed, duration_s=duration_s, config_kw=cfg)
        res[name] = r
        wall += r["wall_s"]
        for k in keys:
            out[f"{k}.{name}"] = r[k]
        bad = {k: v for k, v in r["stats"].items() if k in (
            "inference_errors", "malformed", "nonfinite", "deadline_misses", "command_errors",
            "planner_failures") and v}
        if bad or r["controller_rejections"] or r["controller_fault"]:
            out[f"faults.{name}"] = {**bad, "controller_rejections": r["controller_rejections"],
                                     "controller_fault": r["controller_fault"]}
    ours = res["dtw"]
    main = [m for m in REPLAY_MODES if m != "dtw"]
    out["tick_overhead_ms_p99"] = ours["tick_overhead_ms_p99"]
    out["tick_wall_ms_p99"] = ours["tick_wall_ms_p99"]
    out["sim_s"] = ours["sim_s"]
    out["wall_s"] = round(wall, 2)
    out["goals"] = {
        "dtw_highest_sparc": all(ours["sparc"] > res[m]["sparc"] for m in main),
        "dtw_lowest_jerk": all(ours["jerk"] < res[m]["jerk"] for m in main),
        "dtw_max_step_jump_below_1mm": ours["max_step_jump_mm"] <= 1.0,
        "dtw_tick_overhead_p99_below_1ms": ours["tick_overhead_ms_p99"] <= 1.0,
    }
    return out


def _bench_observations(steps: int, phi_dim: int, seed: int, image_size: int,
                        phi_every_s: float = 0.5) -> list:
    """``steps`` 50 Hz observations of a slow TCP motion pressing ~10 N, wrist frames at 15 Hz
    (random images, a new one whenever ``floor(15 t)`` changes) and a new phi every
    ``phi_every_s`` (the scheduler's global launch interval)."""
    from fp_adapter.runtime.policies import Observation
    from fp_adapter.spatial import axis_angle_to_matrix, matrix_to_quat

    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (8, image_size, image_size, 3), dtype=np.uint8)
    phis = rng.normal(size=(8, phi_dim))
    out = []
    for k in range(steps):
        t = 0.02 * k
        R = axis_angle_to_matrix([0.0, 0.0, 1.0], 0.2 * np.sin(t)) @ np.diag([1.0, -1.0, -1.0])
        pose = np.concatenate([[0.5 + 0.02 * t, 0.05 * np.sin(t), 0.1], matrix_to_quat(R)])
        wrench = np.array([0.5, 0.1, 10.0 + np.sin(5 * t), 0.01, 0.02, 0.0])
        i_img = int(np.floor(15.0 * t + 1e-9))
        extra = {"images": {"wrist": {"rgb": frames[i_img % 8], "t": i_img / 15.0}}}
        phi = phis[int(t // phi_every_s) % 8]
        out.append(Observation(t, pose, np.zeros(6), wrench, phi, extra))
    return out


def bench_local_policy(ckpt: str | None = None, steps: int = 1500, warmup: int = 50,
                       threads: int = 2, seed: int = 0) -> dict:
    """Per-50 Hz-step latency of the local force policy at batch 1 on ``threads`` CPU threads.

    Each step is one whole :class:`fp_adapter.learning.local_inference.LocalForcePolicy` call (history
    features, the vision embedding when a new 15 Hz wrist frame or a new phi arrived, fusion,
    structure head, both MIP passes, the conversion to a ``LocalAction``) on a synthetic 50 Hz
    stream (:func:`_bench_observations`). ``ckpt``: a checkpoint directory; without one a
    freshly initialised network of the default configuration (same cost). Reports
    ``step_ms_p50`` / ``step_ms_p95`` over the ``steps`` timed calls (after ``warmup``),
    ``period_ms`` (20), ``ratio = p95 / period`` (goal <= 0.25), the p50 of the steps that ran the
    CNN and of those that did not, how many ran it, the parameter count and the 1-minute load
    average (other processes on a shared machine inflate the tail).
    """
    import os

    import torch

    from fp_adapter.learning.local_inference import LocalForcePolicy
    from fp_adapter.learning.local_network import LocalPolicyConfig, LocalPolicyNet

    torch.set_num_threads(int(threads))
    if ckpt is not None:
        pol = LocalForcePolicy.from_checkpoint(ckpt)
    else:
        torch.manual_seed(seed)
        pol = LocalForcePolicy(LocalPolicyNet(LocalPolicyConfig()))
    cfg = pol.cfg
    obs = _bench_observations(steps + warmup, cfg.phi_dim, seed, cfg.image_size)
    pc = time.perf_counter
    times, vision = [], []
    for i, o in enumerate(obs):
        before = pol.vision_updates
        a = pc()
        act = pol(o)
        dt = pc() - a
        if i >= warmup:
            times.append(dt * 1e3)
            vision.append(pol.vision_updates > before)
    if not np.all(np.isfinite(act.wrench)):
        raise RuntimeError("the local policy produced non-finite outputs")
    ms = np.array(times)
    vis = np.array(vision)
    period = 1e3 * cfg.dt
    p95 = float(np.percentile(ms, 95))
    return {
        "ckpt": ckpt,
        "threads": int(threads),
        "steps": int(ms.size),
        "step_ms_p50": round(float(np.percentile(ms, 50)), 3),
        "step_ms_p95": round(p95, 3),
        "step_ms_max": round(float(ms.max()), 3),
        "period_ms": round(period, 3),
        "ratio": round(p95 / period, 4),
        "vision_steps": int(vis.sum()),
        "vision_step_ms_p50": round(float(np.percentile(ms[vis], 50)), 3) if vis.any() else None,
        "plain_step_ms_p50": round(float(np.percentile(ms[~vis], 50)), 3) if (~vis).any() else None,
        "params": pol.net.n_params(),
        "image_size": cfg.image_size,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "goal_ratio_le_0.25": p95 / period <= 0.25,
    }


def _start_rollout_load(seconds: float = 600.0):
    """A PyBullet rollout in another process (the scripted stand-in on push-and-flip through the
    scheduler and the controller, trial after trial), the load a local policy meets beside an
    evaluation; returns the ``Popen`` (terminate it when done)."""
    import subprocess
    import sys

    from fp_adapter.evaluation.run_spec import REFERENCE_POLICIES

    script = REFERENCE_POLICIES["scripted-privileged"]
    code = ("import sys, time\n"
            "from fp_adapter.cli import main\n"
            f"end = time.monotonic() + {float(seconds)}\n"
            "while time.monotonic() < end:\n"
            f"    main(['wrap', {str(script)!r}, '--task', 'flip', '--latency', '0.1', '--json'])\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def bench_local_policy_load(ckpt: str | None = None, steps: int = 1500,
                            threads: tuple[int, ...] = (1, 2), settle_s: float = 8.0) -> dict:
    """The local policy's 50 Hz step latency with each of ``threads`` intra-op thread counts,
    first on a quiet machine (``idle``), then with a PyBullet rollout running in another process
    (``loaded``; :func:`_start_rollout_load`, measured after ``settle_s`` s of start-up). Each
    case is :func:`bench_local_policy`; reported per case: ``step_ms_p50``, ``step_ms_p95``,
    ``ratio`` (p95 / 20 ms) and the load average. ``best_loaded_threads``: the count with the
    lowest loaded p95 (the evidence for :data:`fp_adapter.evaluation.wrap.LOCAL_THREADS`)."""
    import time as _time

    from fp_adapter.evaluation.wrap import LOCAL_THREADS

    keys = ("step_ms_p50", "step_ms_p95", "step_ms_max", "ratio", "load_avg_1min")
    out: dict = {"ckpt": ckpt, "steps": int(steps), "idle": {}, "loaded": {}}
    for n in threads:
        r = bench_local_policy(ckpt, steps=steps, threads=n)
        out["idle"][str(n)] = {k: r[k] for k in keys}
    proc = _start_rollout_load()
    try:
        _time.sleep(settle_s)
        if proc.poll() is not None:
            raise RuntimeError(f"the load rollout exited early (code {proc.returncode})")
        for n in threads:
            r = bench_local_policy(ckpt, steps=steps, threads=n)
            out["loaded"][str(n)] = {k: r[k] for k in keys}
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except Exception:  # noqa: BLE001 - a rollout that ignores SIGTERM is killed
            proc.kill()
            proc.wait()
    out["best_loaded_threads"] = int(min(out["loaded"],
                                         key=lambda n: out["loaded"][n]["step_ms_p95"]))
    out["default_threads"] = LOCAL_THREADS
    return out


class SlowHoldPolicy:
    """A global policy that holds the observed TCP pose for 1 s and takes ``seconds`` (s) per
    inference: ``work="sleep"`` waits (releases the GIL, like inference in native code that
    drops it), ``"spin"`` computes in pure Python (holds the GIL, like Python-heavy
    pre-processing), ``"none"`` returns at once."""

    def __init__(self, seconds: float = 0.08, work: str = "spin") -> None:
        if work not in ("sleep", "spin", "none"):
            raise ValueError(f"work must be 'sleep', 'spin' or 'none', got {work!r}")
        self.seconds, self.work = float(seconds), work

    def reset(self) -> None:
        pass

    def __call__(self, obs):
        from fp_adapter.runtime.action_chunk import ActionChunk

        if self.work == "sleep":
            time.sleep(self.seconds)
        elif self.work == "spin":
            end, x = time.perf_counter() + self.seconds, 0
            while time.perf_counter() < end:
                x += 1
        t = obs.t + np.linspace(0.1, 1.0, 10)
        return ActionChunk(t=t, poses=np.repeat(obs.tcp_pose[None], 10, axis=0), t_obs=obs.t)
