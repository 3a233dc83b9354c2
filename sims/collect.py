"""Demonstration collection: the scripted expert drives a task, an EpisodeWriter records it.

One HDF5 file per episode (``episode_000000.h5``, ...), each written atomically, so an interrupted
collection leaves every finished episode readable. Episodes are independent and run in a process
pool (``workers``); episode ``k`` uses seed ``seed + k`` for the layout and ``seed + k + 10**6`` for
the operator's variability, so a collection is reproducible whatever the worker count.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["collect_episode", "collect", "TAIL_S"]

TAIL_S = 0.6  # s recorded after success: the expert lets go and retreats, as an operator does


def collect_episode(task_name: str, backend: str, seed: int, path: str | Path,
                    image_size: int = 128, operator_seed: int | None = None) -> dict:
    """Run the expert once and write the episode to ``path``; returns a summary dict."""
    from fp_adapter import __version__
    from fp_adapter.demonstrations import EpisodeWriter
    from sims.env import TaskEnv, default_cameras
    from sims.experts import make_expert
    from sims.tasks import make_task

    t0 = time.perf_counter()
    task = make_task(task_name)
    env = TaskEnv(task, backend, cameras=default_cameras(image_size, image_size))
    expert = make_expert(task_name)
    meta = {"task": task_name, "backend": backend, "seed": int(seed), "tool": task.tool.name,
            "control_hz": env.control_hz, "image_hz": env.image_hz,
            "ft_noise": list(env.ft_noise), "force_band_n": list(task.force_band_n),
            "power_source_prior": dict(task.power_source_prior),
            "stage_names": list(task.stages), "half_credit": list(task.half_credit),
            "expert": type(expert).__name__, "fp_adapter_version": __version__}
    params = task.draw(np.random.default_rng(seed))  # what env.reset(seed) would draw
    writer = EpisodeWriter(path, {**meta, "parameters": params})
    try:
        obs, info = env.reset(seed=seed, params=params, recorder=writer)
        expert.reset(env, np.random.default_rng(seed + 10**6 if operator_seed is None
                                                else operator_seed))
        t_success = None
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            if terminated and t_success is None:
                t_success = obs["t"]
            if truncated or (t_success is not None and obs["t"] - t_success >= TAIL_S):
                break
        metrics = task.metrics(env.be)
        writer.update_meta({"metrics": metrics, "faults": list(env.faults),
                            "operator": {k: v for k, v in vars(expert).items()
                                         if isinstance(v, float)},
                            "max_abs_wrench": env.max_wrench.round(3).tolist()})
        out = writer.finish(bool(info["success"]), info["stages"])
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    return {"path": str(out), "seed": int(seed), "success": bool(info["success"]),
            "stages": info["stages"], "sim_s": round(float(obs["t"]), 3),
            "wall_s": round(time.perf_counter() - t0, 3), "faults": len(env.faults), **metrics}


def _job(args: tuple) -> dict:
    return collect_episode(*args)


def collect(task_name: str, backend: str, episodes: int, out: str | Path, seed: int = 0,
            workers: int = 1, image_size: int = 128, progress: bool = True) -> list[dict]:
    """Collect ``episodes`` episodes into directory ``out`` (created); returns their summaries.

    Existing episode files are never overwritten: numbering continues after the last one.
    """
    from tqdm import tqdm

    from fp_adapter.demonstrations import episode_filename, list_episodes
    from sims.tasks import TASKS

    if task_name not in TASKS:
        raise ValueError(f"unknown task {task_name!r}; tasks are {sorted(TASKS)}")
    if backend not in ("pybullet", "sapien"):
        raise ValueError(f"unknown backend {backend!r}: expected 'pybullet' or 'sapien'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = len(list_episodes(out))
    jobs = [(task_name, backend, seed + k, out / episode_filename(start + k), image_size)
            for k in range(episodes)]
    results: list[dict] = []
    bar = tqdm(total=episodes, desc=f"collect {task_name}/{backend}", unit="ep",
               disable=not progress)
    if workers <= 1:
        for job in jobs:
            results.append(_job(job))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for res in pool.map(_job, jobs):
                results.append(res)
                bar.update(1)
    bar.close()
    return results
