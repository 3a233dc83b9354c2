"""Demonstration collection: the scripted expert drives a task, an EpisodeWriter records it.

One HDF5 file per episode (``episode_000000.h5``, ...), each written atomically and created
exclusively, so an interrupted collection leaves every finished episode readable and two
collections into one directory never overwrite each other. Each episode claims the lowest free
index (:func:`fp_adapter.data.recording_safety.claim_episode`: gaps are filled, concurrent collects
interleave) and the episode at index ``i`` uses layout seed ``seed + i`` and operator seed
``seed + i + 10**6``: the seed follows the index, so resuming a collection never repeats a
demonstration and a collection is reproducible whatever the worker count. Stale temp files and
claims of crashed writers are removed first (``recording_safety.clean_stale``).
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["collect_episode", "collect_claimed", "collect", "TAIL_S"]

TAIL_S = 0.6  # s recorded after success: the expert lets go and retreats, as an operator does


def collect_episode(task_name: str, backend: str, seed: int, path: str | Path,
                    image_size: int = 128, operator_seed: int | None = None,
                    renumber: bool = False, expert_options: dict | None = None) -> dict:
    """Run the expert (built with ``expert_options``) once and write the episode to ``path``
    (``renumber``: to the next free index should another writer take ``path`` meanwhile);
    returns a summary dict."""
    from fp_adapter import __version__
    from fp_adapter.data.writer import EpisodeWriter
    from fp_adapter_sims.env import TaskEnv, default_cameras
    from fp_adapter_sims.experts import make_expert
    from fp_adapter_sims.tasks import make_task, resolve_task_name

    t0 = time.perf_counter()
    task_name = resolve_task_name(task_name)
    task = make_task(task_name)
    env = TaskEnv(task, backend, cameras=default_cameras(image_size, image_size))
    expert = make_expert(task_name, expert_options)
    meta = {"task": task_name, "backend": backend, "seed": int(seed), "tool": task.tool.name,
            "control_hz": env.control_hz, "image_hz": env.image_hz,
            "ft_noise": list(env.ft_noise), "force_band_n": list(task.force_band_n),
            "power_source_prior": dict(task.power_source_prior),
            "stage_names": list(task.stages), "half_credit": list(task.half_credit),
            "expert": type(expert).__name__, "expert_options": dict(expert_options or {}),
            "fp_adapter_version": __version__}
    params = task.draw(np.random.default_rng(seed))  # what env.reset(seed) would draw
    writer = EpisodeWriter(path, {**meta, "parameters": params}, renumber=renumber)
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
        recovery = ({"imitation_from_s": float(expert.imitation_from_s)}
                    if expert.imitation_from_s > 0.0 else {})
        writer.update_meta({**recovery, "metrics": metrics, "faults": list(env.faults),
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


def collect_claimed(task_name: str, backend: str, out: str | Path, seed_base: int,
                    image_size: int = 128, expert_options: dict | None = None) -> dict:
    """Claim the next free index of ``out`` with its seed ``seed_base + index``, record that
    episode, release the claim; the episode's summary (with ``index``). A seed outside the
    demonstration range (:data:`fp_adapter.data.seeds.DEMO_SEEDS`) is refused: held-out layouts are
    never recorded as demonstrations."""
    from fp_adapter.data.recording_safety import claimed
    from fp_adapter.data.schema import episode_index
    from fp_adapter.data.seeds import DEMO_SEEDS, seed_role

    with claimed(out, task_name, seed_base) as claim:
        if seed_role(claim.seed) != "demo":
            raise ValueError(f"{claim.path}: its layout seed {claim.seed} (= seed {seed_base} + "
                             f"index {claim.index}) is a {seed_role(claim.seed)} seed; "
                             f"demonstrations use seeds below {DEMO_SEEDS.stop} "
                             "(fp_adapter.data.seeds)")
        res = collect_episode(task_name, backend, claim.seed, claim.path, image_size,
                              renumber=True, expert_options=expert_options)
    return {**res, "index": episode_index(res["path"])}


def _job(args: tuple) -> dict:
    return collect_claimed(*args)


def collect(task_name: str, backend: str, episodes: int, out: str | Path, seed: int = 0,
            workers: int = 1, image_size: int = 128, progress: bool = True,
            expert_options: dict | None = None) -> list[dict]:
    """Collect ``episodes`` episodes into directory ``out`` (created) with the task's expert
    built with ``expert_options`` (:func:`~fp_adapter_sims.experts.make_expert`); returns their
    summaries (``path``, ``index``, ``seed``, ``success``, ...), one per episode.

    Existing episode files are never overwritten and no seed is recorded twice for a task
    (module docstring); the episode at index ``i`` has layout seed ``seed + i``. ``task_name``
    may be an alias (``flip``); episodes record the canonical name.
    """
    from tqdm import tqdm

    from fp_adapter.data.recording_safety import clean_stale
    from fp_adapter_sims.experts import make_expert
    from fp_adapter_sims.tasks import resolve_task_name

    task_name = resolve_task_name(task_name)
    if backend not in ("pybullet", "sapien"):
        raise ValueError(f"unknown backend {backend!r}: expected 'pybullet' or 'sapien'")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    make_expert(task_name, expert_options)  # a bad option fails here, before any episode
    clean_stale(out)
    jobs = [(task_name, backend, out, seed, image_size, expert_options)] * episodes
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
