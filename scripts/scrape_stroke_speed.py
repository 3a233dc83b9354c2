"""How fast the blade crosses each cell of the sticker, in evaluation trials or demonstrations
(issue 12 diagnosis of scrape).

A cell comes off only while the blade's edge sweeps it forward at >= 5 mm/s with the glue's force
(``fp_adapter_sims.tasks.scrape``: ``V_MIN``, ``SWEEP_FRACTION``), so a stroke that slows down
before the sticker's end edge leaves its last cells on. Per trial (or episode) this prints the
median scraping speed ``v_s`` (mm/s, along the scraping direction ``s``) over each cell while in
contact (|f| > 2 N), the farthest point reached in contact (``u`` from the start edge, cm) and the
cells released::

    python scripts/scrape_stroke_speed.py --result RESULTS/scrape-easy__...json   # eval --out RESULTS
    python scripts/scrape_stroke_speed.py --demos demos/scrape-easy                # the expert's

The result's trials need their traces (``fp-adapter eval`` writes them under ``traces/``); the
layout of each trial is redrawn from its seed and the result's variant (the draw ``env.reset``
makes), a demonstration's is the one its file records. One JSON object per
trial, then a summary: the median over trials of each trial's slowest cell among its last two,
and the share of trials whose last cell is crossed below 5 mm/s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from fp_adapter_sims.tasks import TASKS
from fp_adapter_sims.tasks.scrape import V_MIN, surface_frame

CONTACT_N = 2.0  # N: |f| above which the blade counts as on the face
TRACE_DT = 0.02  # s: demonstrations are read at the traces' 50 Hz


def layout(task: str, seed: int, variant: str = "default") -> dict:
    """The layout parameters a trial of ``task`` at ``seed`` runs on (``env.reset(seed)``'s)."""
    t = TASKS[task]()
    t.set_variant(variant)
    return t.draw(np.random.default_rng(seed))


def cell_speeds(params: dict, seed: int, t: np.ndarray, pose: np.ndarray,
                wrench: np.ndarray) -> dict:
    """Per-cell median ``v_s`` (mm/s; None where the blade never touched the cell) and the
    farthest contact point (cm) of one run on the layout ``params`` (``t`` s, ``pose`` (N, 7)
    TCP, ``wrench`` (N, 6) robot on environment, world)."""
    sf = surface_frame(params)
    u = np.array([sf.local(p[:3])[0] for p in pose])
    v = np.gradient(u, t)
    on = np.linalg.norm(wrench[:, :3], axis=1) > CONTACT_N
    n, length = int(params["n_cells"]), float(params["sticker_length"])
    cl = length / n
    speeds = []
    for i in range(n):
        m = on & (u >= i * cl) & (u < (i + 1) * cl)
        speeds.append(round(1e3 * float(np.median(v[m])), 1) if m.any() else None)
    return {"seed": seed, "n_cells": n, "sticker_length_cm": round(100 * length, 2),
            "v_s_mm_s": speeds,
            "u_max_contact_cm": round(100 * float(u[on].max()), 2) if on.any() else None}


def from_result(path: Path) -> tuple[str, list[dict]]:
    res = json.loads(path.read_text())
    rows = []
    for tr in res["per_trial"]:
        if "trace_file" not in tr:
            raise SystemExit(f"{path}: trial {tr['seed']} has no trace_file (rerun the eval "
                             f"with traces)")
        z = np.load(path.parent / tr["trace_file"])
        seed = int(tr["seed"])
        params = layout(res["task"], seed, res.get("variant", "default"))
        row = cell_speeds(params, seed, z["t"], z["tcp_pose"], z["wrench"])
        rows.append({**row, "cells_released": tr.get("cells_released"),
                     "success": tr["success"]})
    return res["task"], rows


def from_demos(directory: Path) -> tuple[str, list[dict]]:
    from fp_adapter.data.reader import list_episodes, load_episode

    rows, task = [], ""
    for p in list_episodes(directory, required=True):
        ep = load_episode(p)
        task, s = ep.task, ep.state
        k = max(1, int(round(TRACE_DT / float(np.median(np.diff(s.t))))))
        row = cell_speeds(ep.meta["parameters"], ep.seed, s.t[::k], s.tcp_pose[::k],
                          s.wrench[::k])
        rows.append({**row, "cells_released": None, "success": ep.success})
    return task, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--result", type=Path, help="an `fp-adapter eval` result JSON of scrape")
    src.add_argument("--demos", type=Path, help="a directory of scrape demonstrations")
    args = ap.parse_args()
    task, rows = from_result(args.result) if args.result else from_demos(args.demos)
    if not task.startswith("scrape"):
        raise SystemExit(f"task {task!r}: this diagnosis is for scrape-easy / scrape-hard")
    for r in rows:
        print(json.dumps(r))
    tails = [[v for v in r["v_s_mm_s"][-2:] if v is not None] for r in rows]
    reached = [min(x) for x in tails if x]
    last = [r["v_s_mm_s"][-1] for r in rows if r["v_s_mm_s"][-1] is not None]
    print(json.dumps({"summary": {
        "trials": len(rows), "reached_the_last_cells": len(reached),
        "median_slowest_of_last_two_mm_s": round(float(np.median(reached)), 1) if reached else None,
        "last_cell_below_v_min": (round(float(np.mean(np.array(last) < 1e3 * V_MIN)), 3)
                                  if last else None),
        "v_min_mm_s": 1e3 * V_MIN}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
