"""Pictures of keypoint sets (PNG, matplotlib Agg): the paper's motivation figure (per-keypoint vote histograms
overlaid, one panel per keypoint set, the vote distance in the title) and a 3D view of keypoints on the model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .fileio import atomic_path


def pyplot():
    """matplotlib.pyplot with the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def motivation_figure(samples: dict[str, np.ndarray], distances: dict[str, float], out: str | Path,
                      unit: str = "mm", metric: str = "W1", title: str | None = None, bins: int = 60) -> Path:
    """One panel per keypoint set: the histograms of each keypoint's vote statistic (samples[name]: (K, M)) overlaid
    on a common range, the set's mean pairwise vote distance in the panel title; written as PNG."""
    plt = pyplot()
    names = list(samples)
    allv = np.concatenate([np.asarray(v).ravel() for v in samples.values()])
    lo, hi = float(np.min(allv)), float(np.max(allv))
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], names):
        vals = np.asarray(samples[name])
        for j, v in enumerate(vals):
            ax.hist(v, bins=edges, histtype="stepfilled", alpha=0.35, color=f"C{j % 10}", label=f"k{j + 1}")
            ax.hist(v, bins=edges, histtype="step", color=f"C{j % 10}", linewidth=1.0)
        ax.set_title(f"{name}\n{metric} = {distances.get(name, float('nan')):.2f} {unit}", fontsize=10)
        ax.set_xlabel(f"vote statistic ({unit})")
        if len(vals) <= 10:
            ax.legend(fontsize=7, loc="upper right")
    axes[0][0].set_ylabel("votes")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out)


def save_figure(fig: Any, out: str | Path, dpi: int = 110) -> Path:
    """Write a matplotlib figure as PNG atomically (parent folders created) and close it."""
    plt = pyplot()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return out


def set_axes_equal(ax: Any, points: np.ndarray) -> None:
    """Equal-scale 3D axes (mm labels) that hold all points (M, 3)."""
    lo, hi = points.min(0), points.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")


def draw_keypoints_3d(ax: Any, model_points: np.ndarray, keypoints: dict[str, np.ndarray], max_points: int = 4000,
                      seed: int = 0) -> None:
    """On a 3D axis: model points (M, 3) mm in grey, each keypoint set (K, 3) mm in its own colour, equal axes."""
    pts = np.asarray(model_points, dtype=np.float64)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.5, c="0.6", alpha=0.4, depthshade=False)
    markers = "o^sDvP*X"
    allp = [pts]
    for i, (name, k) in enumerate(keypoints.items()):
        k = np.asarray(k, dtype=np.float64)
        allp.append(k)
        ax.scatter(k[:, 0], k[:, 1], k[:, 2], s=40, c=f"C{i % 10}", marker=markers[i % len(markers)],
                   edgecolors="k", linewidths=0.5, label=name, depthshade=False)
    set_axes_equal(ax, np.concatenate(allp))
    ax.legend(fontsize=8, loc="upper left")


def keypoints_3d_figure(model_points: np.ndarray, keypoints: dict[str, np.ndarray], out: str | Path,
                        title: str | None = None, max_points: int = 4000, seed: int = 0) -> Path:
    """Model points (M, 3) mm in grey and each keypoint set (K, 3) mm in its own colour, equal axes; PNG."""
    plt = pyplot()
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(111, projection="3d")
    draw_keypoints_3d(ax, model_points, keypoints, max_points, seed)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, out)
