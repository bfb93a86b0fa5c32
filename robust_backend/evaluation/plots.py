"""Plots a person can look at: optimized paths against ground truth, loop closures drawn.

matplotlib is imported lazily with the Agg backend, so the core never needs a display.
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence, Tuple

import numpy as np

from ..core.edges import Pose, pose_xy


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_paths(panels: Sequence[Tuple[str, Mapping[int, Pose], Sequence[Tuple[int, int, bool]]]],
               ground_truth: Optional[Mapping[int, Pose]], path: str, title: str = "") -> str:
    """One panel per (label, poses, loop closures as (i, j, accepted)); writes a PNG at ``path``."""
    plt = _pyplot()
    n = len(panels)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.0 * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (label, poses, closures) in zip(axes.flat, panels):
        ids = sorted(poses)
        xy = np.array([pose_xy(poses[k]) for k in ids]) if ids else np.zeros((0, 2))
        if ground_truth:
            gt_ids = sorted(ground_truth)
            gt = np.array([pose_xy(ground_truth[k]) for k in gt_ids])
            ax.plot(gt[:, 0], gt[:, 1], color="0.6", lw=2.5, label="ground truth", zorder=1)
        for accepted, color, name in ((False, "tab:red", "rejected"), (True, "tab:green", "accepted")):
            segs = [(pose_xy(poses[i]), pose_xy(poses[j])) for i, j, a in closures
                    if a is accepted and i in poses and j in poses]
            if segs:
                from matplotlib.collections import LineCollection

                ax.add_collection(LineCollection(segs, colors=color, linewidths=0.5, alpha=0.35, zorder=2))
                ax.plot([], [], color=color, lw=1, label=f"{name} loop closures ({len(segs)})")
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", lw=1.0, label="estimate", zorder=3)
        ax.set_title(label, fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=7)
        ax.grid(True, lw=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_tracks(tracks: Sequence[Tuple[str, np.ndarray]], path: str, title: str = "") -> str:
    """One panel of labelled (N, 2) tracks (e.g. map vs odom vs ground truth); writes a PNG at ``path``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 6.0))
    for (label, xy), style in zip(tracks, (dict(color="0.6", lw=2.5), dict(color="tab:orange", lw=1.0),
                                           dict(color="tab:blue", lw=1.2))):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        ax.plot(xy[:, 0], xy[:, 1], label=label, **style)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
