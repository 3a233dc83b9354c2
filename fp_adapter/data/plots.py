"""``fp-adapter plot``: the figure of one episode (force, TCP twist and the stage timeline)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fp_adapter.atomic_io import save_figure_atomic
from fp_adapter.data.reader import Episode, load_episode

__all__ = ["plot_episode"]


def plot_episode(path: str | os.PathLike, out_png: str | os.PathLike) -> Path:
    """Figure of one episode: force (fx, fy, fz, |f|, N), TCP twist (linear m/s, angular rad/s,
    world axes) and a stage timeline (stage events, and ground-truth contact where known), all
    on the episode time base. Written atomically as PNG; returns ``out_png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = load_episode(path)
    out = Path(out_png)
    t, w, tw = ep.state.t, ep.state.wrench, ep.state.tcp_twist
    fig = Figure(figsize=(10, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax_f, ax_v, ax_w, ax_s = fig.subplots(4, 1, sharex=True,
                                          gridspec_kw={"height_ratios": [3, 2, 2, 1]})
    for i, c in enumerate("xyz"):
        ax_f.plot(t, w[:, i], lw=0.8, label=f"f{c}")
        ax_v.plot(t, tw[:, i], lw=0.8, label=f"v{c}")
        ax_w.plot(t, tw[:, 3 + i], lw=0.8, label=f"w{c}")
    ax_f.plot(t, np.linalg.norm(w[:, :3], axis=1), "k", lw=1.2, label="|f|")
    ax_f.set_ylabel("force on env. [N]")
    ax_v.set_ylabel("linear [m/s]")
    ax_w.set_ylabel("angular [rad/s]")
    for ax in (ax_f, ax_v, ax_w):
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    _plot_timeline(ax_s, ep)
    for ts, _ in ep.stage_events:
        for ax in (ax_f, ax_v, ax_w):
            ax.axvline(ts, color="0.4", ls="--", lw=0.8)
    fig.suptitle(f"{ep.path.name}: {ep.task} on {ep.backend}, seed {ep.seed}, "
                 f"{'success' if ep.success else 'failure'}", fontsize=10)
    return save_figure_atomic(fig, out)


def _plot_timeline(ax, ep: Episode) -> None:
    """Stage segments (each stage from its event to the next one) and ground-truth contact."""
    t_end = float(ep.state.t[-1])
    ev = ep.stage_events
    for i, (ts, name) in enumerate(ev):
        te = ev[i + 1][0] if i + 1 < len(ev) else t_end
        ax.broken_barh([(ts, max(te - ts, 1e-9))], (1.1, 0.8), color=f"C{i % 10}", alpha=0.6)
        ax.text(ts, 1.5, f" {name}", va="center", fontsize=7)
    if ep.gt_frames is not None and len(ep.gt_frames.t):
        g = ep.gt_frames
        ax.fill_between(g.t, 0.1, 0.9, where=g.valid, step="post", color="0.5", alpha=0.6)
    if not ev and ep.gt_frames is None:
        ax.text(0.5, 0.5, "no stage events, no ground-truth frames", transform=ax.transAxes,
                ha="center", va="center", fontsize=8, color="0.4")
    ax.set_yticks([0.5, 1.5], ["gt contact", "stage"])
    ax.set_ylim(0, 2)
    ax.set_xlabel("t [s] from episode start")
    ax.set_xlim(float(ep.state.t[0]), t_end)
