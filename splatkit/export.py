"""Exports of a change-aware 3DGS model for 3D viewers.

Four products, all written atomically (a temporary file in the target folder, then a rename):

``splat``
    The model as a standard 3DGS PLY (opens in common splat viewers), change attributes kept.
``heatmap-splat``
    The same Gaussians with their colour replaced by a colour map of the change value c̃, so any
    splat viewer shows where the change is (see :func:`heatmap_gaussians` for the opacity rule).
``pointcloud``
    An Open3D point cloud (binary PLY) of the Gaussian centres coloured by c̃, readable by
    MeshLab and CloudCompare.
``instances``
    Changed Gaussians clustered in 3D with Open3D's DBSCAN into change instances, each with an
    oriented bounding box, centroid, volume and mean change; written as JSON and as a line-set
    PLY of the boxes (:mod:`splatkit.change_instances` finds and scores them).

The change value of a Gaussian is the view-independent part of its change SH,
``c̃ = max(SH_C0 * change[:, 0] + 0.5, 0)``, and its change opacity ``α̃ = sigmoid(logit)``.
Colour maps are applied to ``clip(c̃, 0, 1)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from splatkit.change_instances import (
    ChangeInstance,
    change_opacities,
    change_values,
)
from splatkit.eval import THRESHOLD
from splatkit.gaussians import Gaussians, rgb_to_sh
from splatkit.io import atomic_output

#: Unchanged Gaussians of a heatmap splat keep this fraction of their opacity.
HEATMAP_DIM = 0.25


# --------------------------------------------------------------------------- file helpers
def colormap_rgb(values: np.ndarray, cmap: str = "inferno") -> np.ndarray:
    """Colours of ``values`` under a matplotlib colour map.

    Parameters
    ----------
    values : (N,) float
        Values; clipped to [0, 1].
    cmap : str
        Name of a matplotlib colour map.

    Returns
    -------
    (N, 3) float32 in [0, 1]
    """
    import matplotlib

    try:
        colormap = matplotlib.colormaps[cmap]
    except KeyError:
        raise ValueError(f"unknown colour map {cmap!r}; try inferno, viridis, magma, turbo or hot") from None
    return colormap(np.clip(np.asarray(values, np.float64), 0.0, 1.0))[:, :3].astype(np.float32)


# --------------------------------------------------------------------------- splats
def export_splat(g: Gaussians, path: str | os.PathLike) -> Path:
    """Write ``g`` as a standard 3DGS PLY, change attributes kept when present.

    ``Gaussians.load_ply`` of the file gives back ``g`` bit for bit (float32).

    Returns
    -------
    Path
        ``path``.
    """
    return g.save_ply(path)


def heatmap_gaussians(g: Gaussians, *, cmap: str = "inferno", threshold: float = THRESHOLD,
                      dim: float = HEATMAP_DIM) -> Gaussians:
    """A copy of ``g`` whose colours show the change value.

    Parameters
    ----------
    g : Gaussians
        A change-aware model.
    cmap : str
        Matplotlib colour map applied to ``clip(c̃, 0, 1)``.
    threshold : float
        Gaussians with ``c̃ > threshold`` are shown as changed.
    dim : float
        Factor on the opacity of the other Gaussians.

    Returns
    -------
    Gaussians
        ``sh_dc`` encodes the colour-map colour (``SH_C0 * f_dc + 0.5 = cmap(c̃)``), ``sh_rest`` is
        zero (same degree, so viewers show the colour from every direction), change channels
        are kept. Opacity: changed Gaussians (``c̃ > threshold``) take the change opacity α̃ (the
        opacity the change rendering of MV-3DCD uses); the others keep ``dim`` times their
        original opacity, so the scene stays visible as a dark, translucent context through
        which the changed regions are seen (``dim=1`` keeps it opaque, ``dim=0`` hides it).
    """
    if not 0.0 <= dim <= 1.0:
        raise ValueError(f"dim must be in [0, 1], got {dim}")
    values = change_values(g)  # raises without change channels
    assert g.change_opacity_logits is not None
    rgb = torch.from_numpy(colormap_rgb(values, cmap)).to(g.sh_dc)
    changed = torch.from_numpy(values > threshold).to(g.device)
    dimmed = torch.logit(torch.clamp(dim * g.opacities.detach(), 1e-6, 1 - 1e-6))
    opacity = torch.where(changed, g.change_opacity_logits.detach(), dimmed)
    rest = torch.zeros_like(g.sh_rest)
    return replace(g.detach(), sh_dc=rgb_to_sh(rgb), sh_rest=rest, opacity_logits=opacity)


def export_heatmap_splat(g: Gaussians, path: str | os.PathLike, *, cmap: str = "inferno",
                         threshold: float = THRESHOLD, dim: float = HEATMAP_DIM) -> Path:
    """Write :func:`heatmap_gaussians` of ``g`` as a standard 3DGS PLY; returns ``path``."""
    return heatmap_gaussians(g, cmap=cmap, threshold=threshold, dim=dim).save_ply(path)


# --------------------------------------------------------------------------- point cloud
def change_pointcloud(g: Gaussians, *, cmap: str = "inferno", threshold: float | None = None):
    """Open3D point cloud of the Gaussian centres coloured by ``cmap(c̃)``.

    Parameters
    ----------
    threshold : float, optional
        Keep only Gaussians with ``c̃ > threshold`` (all when None).

    Returns
    -------
    open3d.geometry.PointCloud
        Points (M, 3) float64, colours (M, 3) in [0, 1].

    Raises
    ------
    ValueError
        No change channels, or no Gaussian left to write (Open3D cannot write empty clouds).
    """
    import open3d as o3d

    values = change_values(g)
    keep = np.ones(len(values), bool) if threshold is None else values > threshold
    if not keep.any():
        detail = "the model has no Gaussians" if len(values) == 0 else (
            f"no Gaussian has change >= {threshold} (max {values.max():.3g}); lower --threshold")
        raise ValueError(f"nothing to write: {detail}")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(g.means.detach().cpu().numpy()[keep].astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(colormap_rgb(values[keep], cmap).astype(np.float64))
    return pcd


def export_pointcloud(g: Gaussians, path: str | os.PathLike, *, cmap: str = "inferno",
                      threshold: float | None = None) -> Path:
    """Write :func:`change_pointcloud` of ``g`` (``o3d.io.write_point_cloud``, binary); returns ``path``."""
    import open3d as o3d

    pcd = change_pointcloud(g, cmap=cmap, threshold=threshold)
    path = Path(path)
    with atomic_output(path, keep_suffix=True) as tmp:
        # the stub wants PathLike; Open3D takes a str
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):  # type: ignore[arg-type]
            raise ValueError(f"{path}: Open3D could not write the point cloud (is the suffix .ply?)")
    return path


def instances_lineset(instances: list[ChangeInstance]):
    """Open3D LineSet of the instance boxes (12 edges each), coloured per instance (tab10)."""
    import matplotlib
    import open3d as o3d

    lines = o3d.geometry.LineSet()
    palette = matplotlib.colormaps["tab10"].colors  # type: ignore[attr-defined]  # a ListedColormap
    for inst in instances:
        box = o3d.geometry.OrientedBoundingBox(inst.obb_center, inst.obb_rotation, inst.obb_extent)
        # The line set takes the box's colour, which this constructor leaves uninitialised.
        box.color = np.asarray(palette[inst.id % len(palette)], np.float64)
        one = o3d.geometry.LineSet.create_from_oriented_bounding_box(box)
        lines += one
    return lines


def _write_empty_lineset(path: Path) -> None:
    """A valid PLY line set with no vertices, in Open3D's layout (Open3D refuses to write one)."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(0, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    edge = np.empty(0, dtype=[("vertex1", "i4"), ("vertex2", "i4"), ("red", "u1"), ("green", "u1"),
                              ("blue", "u1")])
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(edge, "edge")]).write(str(path))


def export_instances(instances: list[ChangeInstance], json_path: str | os.PathLike,
                     lineset_path: str | os.PathLike, *, meta: dict | None = None) -> None:
    """Write instances as JSON and their boxes as a line-set PLY.

    Parameters
    ----------
    instances : list of ChangeInstance
    json_path : path
        ``{**meta, "instances": [ChangeInstance.to_json(), ...]}``.
    lineset_path : path
        Binary PLY (``o3d.io.write_line_set``); with no instances a valid empty PLY in the same
        layout.
    meta : dict, optional
        Extra JSON fields (parameters, source, matching scores).
    """
    import open3d as o3d

    doc = {**(meta or {}), "instances": [inst.to_json() for inst in instances]}
    with atomic_output(json_path, keep_suffix=True) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    with atomic_output(lineset_path, keep_suffix=True) as tmp:
        if not instances:
            _write_empty_lineset(tmp)
        # the stub wants PathLike; Open3D takes a str
        elif not o3d.io.write_line_set(str(tmp), instances_lineset(instances),  # type: ignore[arg-type]
                                       write_ascii=False):
            raise ValueError(f"{lineset_path}: Open3D could not write the line set (is the suffix .ply?)")



__all__ = [
    "colormap_rgb", "export_splat", "heatmap_gaussians", "export_heatmap_splat", "change_pointcloud",
    "export_pointcloud", "instances_lineset", "export_instances", "change_values", "change_opacities",
]
