"""Notebook figures: bar charts, image grids, error overlays and the 3D point-cloud figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.eval import THRESHOLD
from splatkit.io import atomic_output
from splatkit.notebook.runs import Run
from splatkit.notebook.settings import Settings, shown


def error_overlay(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(H, W, 3) colouring of a prediction: true positives white, false positives green, false negatives red."""
    p, g = np.asarray(pred) >= THRESHOLD, np.asarray(gt) >= THRESHOLD
    out = np.zeros(p.shape + (3,), np.float32)
    out[p & g] = 1.0
    out[p & ~g] = (0.1, 0.85, 0.2)
    out[~p & g] = (0.9, 0.1, 0.1)
    return out


def qualitative_panels(run: Run, i: int) -> list[np.ndarray]:
    """The paper's qualitative columns for inference view ``i``: inference, rendered reference, M_S, M_F,
    M_FS, ours, ground truth (zeros without), and ours coloured by error (FP green, FN red)."""
    r, v = run.result, run.instance.inference[i]
    gt = v.gt_mask()
    gt = np.zeros(r.maps.binary[i].shape, bool) if gt is None else gt
    m = r.inf_masks
    return [v.image(), r.rendered[i], m.structure[i], m.feature[i], m.combined[i], r.maps.binary[i],
            gt.astype(np.float32), error_overlay(r.maps.binary[i], gt)]


#: Column titles of :func:`qualitative_panels`.
QUALITATIVE_COLUMNS = ("inference", "rendered ref", "M_S", "M_F", "M_FS", "ours", "gt", "ours: FP green / FN red")


def bar_chart(table: pd.DataFrame, x: str, columns: list[str], *, ylabel: str = "", title: str = ""):
    """Grouped bars: one group per row of ``table`` (labelled by column ``x``), one bar per column."""
    import matplotlib.pyplot as plt

    n, k = len(table), len(columns)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * n * max(k, 2) / 2 + 1.5), 3.2))
    width = 0.8 / k
    for j, col in enumerate(columns):
        ax.bar(np.arange(n) + (j - (k - 1) / 2) * width, table[col].astype(float), width, label=col)
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels(table[x].astype(str), rotation=30 if n > 4 else 0, ha="right" if n > 4 else "center",
                       fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def plot_limited_views(df: pd.DataFrame):
    """Seen (Ours, Feature Diff) and unseen (Ours) mIoU against the number of seen views, mean ± std."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(7.5, 3), sharey=True)
    for ax, split in zip(axes, ("seen", "unseen")):
        sub = df[df["split"] == split]
        for method, group in sub.groupby("method"):
            stats = group.groupby("n_seen")["miou"].agg(["mean", "std"]).fillna(0)
            ax.errorbar(stats.index, stats["mean"], yerr=stats["std"], marker="o", capsize=3, label=method)
        if split == "unseen":  # the paper compares unseen Ours with seen Feature Diff
            fd = df[(df["split"] == "seen") & (df["method"] == "Feature Diff")].groupby("n_seen")["miou"].mean()
            ax.plot(fd.index, fd.values, "--", color="gray", label="Feature Diff (seen)")
        ax.set_title(f"{split} views", fontsize=10)
        ax.set_xlabel("seen inference views")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mIoU")
    fig.tight_layout()
    return fig


def show_grid(rows, *, columns=None, row_labels=None, title: str | None = None, scale: float = 1.6):
    """Image rows as one matplotlib figure (images (H, W, 3) or masks (H, W), one column each).

    Parameters
    ----------
    rows : list of lists of arrays
    columns : list of str, optional
        Column titles (first row).
    row_labels : list of str, optional
        Row labels (left).
    """
    import matplotlib.pyplot as plt

    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    h, w = np.asarray(rows[0][0]).shape[:2]
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(scale * n_cols * w / h, scale * n_rows), squeeze=False)
    for i, row in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():
                spine.set_visible(False)
            if j < len(row):
                img = np.asarray(row[j], dtype=np.float32)
                ax.imshow(np.clip(img, 0, 1), cmap="gray" if img.ndim == 2 else None, vmin=0, vmax=1,
                          interpolation="nearest")
            if i == 0 and columns and j < len(columns):
                ax.set_title(columns[j], fontsize=9)
            if j == 0 and row_labels and i < len(row_labels):
                ax.set_ylabel(row_labels[i], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def box_edges(center, rotation, extent) -> np.ndarray:
    """(12, 2, 3) end points of the edges of an oriented box (Open3D's box line set)."""
    import open3d as o3d

    box = o3d.geometry.OrientedBoundingBox(np.asarray(center, np.float64), np.asarray(rotation, np.float64),
                                           np.asarray(extent, np.float64))
    lines = o3d.geometry.LineSet.create_from_oriented_bounding_box(box)
    return np.asarray(lines.points)[np.asarray(lines.lines)]


def pointcloud_figure(pointcloud_ply, lineset_ply, true_boxes=None, *, views=((90, -90), (30, -60)),
                      max_points: int = 20000, seed: int = 0):
    """Offscreen "viewer screenshot" of the ``pointcloud`` and ``instances`` exports, read back from their files.

    Parameters
    ----------
    pointcloud_ply, lineset_ply : path
        Files of ``splatkit export --format pointcloud`` / ``instances`` (read with Open3D, as a viewer would).
    true_boxes : list of dict, optional
        :func:`splatkit.change_instances.true_change_boxes`, drawn dashed grey.
    views : sequence of (elevation, azimuth)
        One matplotlib 3D panel per view, in degrees (default: top-down and oblique).
    max_points : int
        Points drawn (a seeded random subset of larger clouds).
    """
    import matplotlib.pyplot as plt
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(pointcloud_ply))  # type: ignore[arg-type]  # stub wants PathLike
    xyz, rgb = np.asarray(cloud.points), np.asarray(cloud.colors)
    if len(xyz) > max_points:
        keep = np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    lines = o3d.io.read_line_set(str(lineset_ply))  # type: ignore[arg-type]  # stub wants PathLike
    ends, colours = np.asarray(lines.points), np.asarray(lines.colors)
    segments = ends[np.asarray(lines.lines)] if len(lines.lines) else np.zeros((0, 2, 3))
    fig = plt.figure(figsize=(5.0 * len(views), 4.4))
    for k, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        ax.scatter(*xyz.T, c=rgb if len(rgb) else None, s=1.5, depthshade=False, linewidths=0)
        for j, seg in enumerate(segments):
            ax.plot(*seg.T, color=colours[j] if len(colours) else "cyan", lw=1.2)
        for box in true_boxes or []:
            for seg in box_edges(box["center"], box["rotation"], box["extent"]):
                ax.plot(*seg.T, color="0.6", lw=0.8, ls="--")
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
        if len(xyz):  # frame the bulk of the scene, not the few far-away floaters
            lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
            ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(np.maximum(hi - lo, 1e-6))
    fig.suptitle("Gaussian centres coloured by change; change instances (colour) and true boxes (dashed)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig, s: Settings, suffix: str = "") -> Path:
    """Save ``fig`` as ``<s.figures>/<s.name><suffix>.png`` (``figures/`` only in full mode) and return the path."""
    path = s.figures / f"{s.name}{suffix}.png"
    with atomic_output(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=130, bbox_inches="tight")
    print(f"figure: {shown(path)}")
    return path
