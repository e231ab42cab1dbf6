"""Exports of a change-aware 3DGS model for 3D viewers, and 3D change instances.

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
    PLY of the boxes. :func:`match_instances` scores them against true boxes (e.g. the changes
    of a synthetic ``scene.json``, read by :func:`true_change_boxes`).

The change value of a Gaussian is the view-independent part of its change SH,
``c̃ = max(SH_C0 * change[:, 0] + 0.5, 0)``, and its change opacity ``α̃ = sigmoid(logit)``.
Colour maps are applied to ``clip(c̃, 0, 1)``.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from splatkit.gaussians import SH_C0, Gaussians, rgb_to_sh

#: The default DBSCAN radius is this multiple of the median nearest-neighbour spacing of the
#: changed Gaussians (about 20 neighbours within eps on a surface, 90 in a volume).
EPS_SPACING_FACTOR = 5.0
#: Unchanged Gaussians of a heatmap splat keep this fraction of their opacity.
HEATMAP_DIM = 0.25
#: Samples per box axis for the sampled 3D IoU of two oriented boxes (16³ = 4096 per box).
IOU_SAMPLES_PER_AXIS = 16


# --------------------------------------------------------------------------- file helpers
@contextlib.contextmanager
def _atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path`` (same suffix, for writers that infer the format);
    rename it onto ``path`` when the block succeeds, remove it otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    tmp.chmod(0o644)  # mkstemp makes 0600; exports are meant to be shared
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _require_change(g: Gaussians) -> None:
    if not g.has_change:
        raise ValueError(
            "these Gaussians have no change channels (change_0.. / change_opacity attributes); heatmap, "
            "pointcloud and instance exports need the change-aware model written by `splatkit detect` "
            "(RUN/change_3dgs.ply), use --format splat for a plain 3DGS model"
        )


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


# --------------------------------------------------------------------------- per-Gaussian values
def change_values(g: Gaussians) -> np.ndarray:
    """View-independent change value of each Gaussian.

    Parameters
    ----------
    g : Gaussians
        A change-aware model.

    Returns
    -------
    (N,) float32
        ``max(SH_C0 * change[:, 0] + 0.5, 0)``, in [0, ~1].

    Raises
    ------
    ValueError
        ``g`` has no change channels.
    """
    _require_change(g)
    dc = g.change[:, 0].detach().cpu().to(torch.float32)
    return torch.clamp(SH_C0 * dc + 0.5, min=0.0).numpy()


def change_opacities(g: Gaussians) -> np.ndarray:
    """(N,) float32 change opacity α̃ = sigmoid(change_opacity_logits); ValueError without change channels."""
    _require_change(g)
    return torch.sigmoid(g.change_opacity_logits.detach().cpu().to(torch.float32)).numpy()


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


def heatmap_gaussians(g: Gaussians, *, cmap: str = "inferno", threshold: float = 0.5,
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
    values = change_values(g)
    rgb = torch.from_numpy(colormap_rgb(values, cmap)).to(g.sh_dc)
    changed = torch.from_numpy(values > threshold).to(g.device)
    dimmed = torch.logit(torch.clamp(dim * g.opacities.detach(), 1e-6, 1 - 1e-6))
    opacity = torch.where(changed, g.change_opacity_logits.detach(), dimmed)
    rest = torch.zeros_like(g.sh_rest)
    return replace(g.detach(), sh_dc=rgb_to_sh(rgb), sh_rest=rest, opacity_logits=opacity)


def export_heatmap_splat(g: Gaussians, path: str | os.PathLike, *, cmap: str = "inferno",
                         threshold: float = 0.5, dim: float = HEATMAP_DIM) -> Path:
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
    with _atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise ValueError(f"{path}: Open3D could not write the point cloud (is the suffix .ply?)")
    return path


# --------------------------------------------------------------------------- instances
@dataclass
class ChangeInstance:
    """A cluster of changed Gaussians.

    Attributes
    ----------
    id : int
        Index, 0.. in decreasing order of ``n_gaussians``.
    centroid : (3,) float64
        Mean of the Gaussian centres.
    obb_center, obb_extent : (3,) float64
        Oriented box centre and full side lengths along its axes.
    obb_rotation : (3, 3) float64
        Columns are the box axes in world coordinates (``world = center + R @ local``).
    volume : float
        ``prod(obb_extent)``.
    mean_change : float
        Mean c̃ of the Gaussians.
    n_gaussians : int
        Number of Gaussians.
    """

    id: int
    centroid: np.ndarray
    obb_center: np.ndarray
    obb_extent: np.ndarray
    obb_rotation: np.ndarray
    volume: float
    mean_change: float
    n_gaussians: int

    def to_json(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


def default_eps(points: np.ndarray) -> float:
    """DBSCAN radius for ``points``: :data:`EPS_SPACING_FACTOR` × median nearest-neighbour distance.

    Parameters
    ----------
    points : (M, 3) float, M >= 2

    Returns
    -------
    float
        Positive radius (coincident points fall back to 1e-6 × the extent of the set, then 1e-6).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    if len(points) < 2:
        return 1e-6
    dist, _ = cKDTree(points).query(points, k=2)
    spacing = float(np.median(dist[:, 1]))
    if spacing <= 0:
        spacing = 1e-6 * max(float(np.ptp(points, axis=0).max()), 1.0)
    return EPS_SPACING_FACTOR * spacing


def _pca_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box along the principal axes of ``points`` (M, 3), any M >= 1: (center, R, extent)."""
    mean = points.mean(0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=True)
    rot = vt.T
    if np.linalg.det(rot) < 0:
        rot[:, 2] *= -1
    local = (points - mean) @ rot
    lo, hi = local.min(0), local.max(0)
    return mean + rot @ ((lo + hi) / 2), rot, hi - lo


def oriented_box(points: np.ndarray, pad: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented bounding box of ``points``, each side grown by ``2 * pad``.

    Open3D's ``OrientedBoundingBox.create_from_points`` (PCA of the convex hull; its robust mode,
    with joggled input, when qhull fails). Sets where qhull cannot work, fewer than 4 points or flat
    / collinear ones (smallest singular value below 1e-6 of the largest), get the box along their
    principal axes (numpy), which is what Open3D approximates there too.

    Parameters
    ----------
    points : (M, 3) float, M >= 1
    pad : float
        Margin added on every side (so flat sets get a non-zero volume).

    Returns
    -------
    center : (3,) float64
    rotation : (3, 3) float64
        Columns are the box axes.
    extent : (3,) float64
        Full side lengths.
    """
    import open3d as o3d

    points = np.asarray(points, np.float64)
    center = rot = extent = None
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False) if len(points) >= 4 else np.zeros(1)
    if sv[-1] > 1e-6 * sv[0]:  # qhull needs a full-rank set; flat ones would only be joggled
        for robust in (False, True):
            try:
                box = o3d.geometry.OrientedBoundingBox.create_from_points(
                    o3d.utility.Vector3dVector(points), robust=robust)
            except RuntimeError:
                continue
            center, rot, extent = np.asarray(box.center), np.asarray(box.R), np.asarray(box.extent)
            break
    if center is None:
        center, rot, extent = _pca_box(points)
    return center.copy(), rot.copy(), np.maximum(extent, 0.0) + 2.0 * pad


def changed_mask(g: Gaussians, threshold: float = 0.5, min_change_opacity: float = 0.1) -> np.ndarray:
    """(N,) bool: ``c̃ > threshold`` and ``α̃ >= min_change_opacity``; ValueError without change channels.

    Strict in c̃: a Gaussian that no view trained keeps its initial c̃ = 0.5 (and α̃ = 0.1), which
    is undecided, not changed.
    """
    return (change_values(g) > threshold) & (change_opacities(g) >= min_change_opacity)


def change_instances(g: Gaussians, *, threshold: float = 0.5, min_change_opacity: float = 0.1,
                     eps: float | None = None, min_points: int = 10) -> list[ChangeInstance]:
    """Cluster the changed Gaussians of ``g`` into change instances.

    Parameters
    ----------
    g : Gaussians
        A change-aware model.
    threshold : float
        A Gaussian is changed when ``c̃ > threshold`` ...
    min_change_opacity : float
        ... and ``α̃ >= min_change_opacity`` (near-transparent change Gaussians contribute nothing
        to the rendered change).
    eps : float, optional
        DBSCAN neighbourhood radius in world units; default :func:`default_eps` of the changed
        centres (:data:`EPS_SPACING_FACTOR` × their median nearest-neighbour spacing).
    min_points : int
        DBSCAN core-point size; clusters are also dropped below it. Gaussians in no cluster
        (DBSCAN noise) are ignored.

    Returns
    -------
    list of ChangeInstance
        Largest first. Empty when fewer than ``min_points`` Gaussians are changed (also for a
        model with no Gaussians): "no change found" is a result, not an error.

    Raises
    ------
    ValueError
        ``g`` has no change channels, or a parameter is out of range.

    Notes
    -----
    Boxes enclose the Gaussian centres (:func:`oriented_box`) grown on every side by the median
    largest standard deviation of the cluster's Gaussians (the Gaussians reach beyond their
    centres; a flat cluster, e.g. a decal, so still has a volume).
    """
    import open3d as o3d

    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    if eps is not None and not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")
    values = change_values(g)
    changed = changed_mask(g, threshold, min_change_opacity)
    if changed.sum() < min_points:
        return []
    points = g.means.detach().cpu().numpy().astype(np.float64)[changed]
    sigma = g.scales.detach().cpu().numpy().max(1)[changed]
    eps = default_eps(points) if eps is None else float(eps)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False))
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    clusters = [ids[i] for i in np.argsort(-counts, kind="stable") if counts[i] >= min_points]
    out = []
    for k, label in enumerate(clusters):
        member = labels == label
        center, rot, extent = oriented_box(points[member], pad=float(np.median(sigma[member])))
        out.append(ChangeInstance(
            id=k, centroid=points[member].mean(0), obb_center=center, obb_extent=extent, obb_rotation=rot,
            volume=float(np.prod(extent)), mean_change=float(values[changed][member].mean()),
            n_gaussians=int(member.sum()),
        ))
    return out


def instances_lineset(instances: list[ChangeInstance]):
    """Open3D LineSet of the instance boxes (12 edges each), coloured per instance (tab10)."""
    import matplotlib
    import open3d as o3d

    lines = o3d.geometry.LineSet()
    palette = matplotlib.colormaps["tab10"].colors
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
    with _atomic_path(json_path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    with _atomic_path(lineset_path) as tmp:
        if not instances:
            _write_empty_lineset(tmp)
        elif not o3d.io.write_line_set(str(tmp), instances_lineset(instances), write_ascii=False):
            raise ValueError(f"{lineset_path}: Open3D could not write the line set (is the suffix .ply?)")


# --------------------------------------------------------------------------- scoring
def true_change_boxes(scene_json: dict | str | os.PathLike) -> list[dict]:
    """True changed-object boxes of a synthetic instance (``scene.json`` of ``splatkit synth``).

    Each change has ``box_pre`` / ``box_post``: world axis-aligned ``[[min], [max]]`` boxes of the
    object before / after, or None where it is absent. Every present box is a changed region
    (an added object after, a removed one before, a moved one at both places); a box equal
    before and after (recolour, decals) counts once.

    Parameters
    ----------
    scene_json : dict or path
        The parsed file, the file, or the instance folder holding it.

    Returns
    -------
    list of dict
        ``center`` (3,), ``extent`` (3,), ``rotation`` (3, 3) identity, ``type``, ``object`` and
        ``state`` (``"pre"``, ``"post"`` or ``"both"``); arrays as float64.
    """
    if not isinstance(scene_json, dict):
        path = Path(scene_json)
        path = path / "scene.json" if path.is_dir() else path
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no scene.json (expected the one written by `splatkit synth`)")
        scene_json = json.loads(path.read_text())
    if "changes" not in scene_json:
        raise ValueError("scene.json has no 'changes' list (expected the format written by `splatkit synth`)")
    out = []
    for change in scene_json["changes"]:
        boxes = {s: np.asarray(change[f"box_{s}"], np.float64) for s in ("pre", "post")
                 if change.get(f"box_{s}") is not None}
        if len(boxes) == 2 and np.allclose(boxes["pre"], boxes["post"]):
            boxes = {"both": boxes["pre"]}
        for state, box in boxes.items():
            if box.shape != (2, 3):
                raise ValueError(f"scene.json: box_{state} of {change.get('object')!r} is not [[min], [max]]")
            out.append({"center": box.mean(0), "extent": box[1] - box[0], "rotation": np.eye(3),
                        "type": change.get("type"), "object": change.get("object"), "state": state})
    return out


def _box_samples(center, rotation, extent, n: int) -> np.ndarray:
    """(n³, 3) cell centres of an n×n×n grid filling the box."""
    u = (np.arange(n) + 0.5) / n - 0.5
    local = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3) * np.asarray(extent)
    return np.asarray(center) + local @ np.asarray(rotation).T


def _inside(points, center, rotation, extent) -> np.ndarray:
    local = (points - np.asarray(center)) @ np.asarray(rotation)
    return np.all(np.abs(local) <= np.asarray(extent) / 2 + 1e-12, axis=1)


def box_iou(a: dict, b: dict, *, samples: int = IOU_SAMPLES_PER_AXIS) -> float:
    """3D IoU of two oriented boxes, by sampling.

    Parameters
    ----------
    a, b : dict
        ``center`` (3,), ``extent`` (3,) full side lengths, optional ``rotation`` (3, 3) with the box
        axes as columns (identity when absent).
    samples : int
        Grid cells per axis in each box.

    Returns
    -------
    float
        ``I / (V_a + V_b - I)`` where the intersection volume ``I`` is the mean of
        ``V_a × (fraction of a's grid inside b)`` and the same from b; exact for aligned boxes
        whose faces fall on the grid, within about ``1/samples`` of the overlap otherwise.
        0 when a box has no volume.
    """
    boxes = []
    for box in (a, b):
        extent = np.asarray(box["extent"], np.float64)
        rotation = np.asarray(box.get("rotation", np.eye(3)), np.float64)
        boxes.append((np.asarray(box["center"], np.float64), rotation, extent, float(np.prod(extent))))
    (ca, ra, ea, va), (cb, rb, eb, vb) = boxes
    if va <= 0 or vb <= 0:
        return 0.0
    inter = 0.5 * (va * _inside(_box_samples(ca, ra, ea, samples), cb, rb, eb).mean()
                   + vb * _inside(_box_samples(cb, rb, eb, samples), ca, ra, ea).mean())
    return float(inter / (va + vb - inter))


def match_instances(instances: list[ChangeInstance], true_boxes: list[dict],
                    iou_threshold: float = 0.25) -> dict:
    """Precision and recall of instance boxes against true boxes at a 3D IoU threshold.

    Instances and true boxes are paired one to one maximising the total IoU (Hungarian
    assignment, scipy); a pair counts when its :func:`box_iou` (oriented boxes, sampled) is at
    least ``iou_threshold``.

    Parameters
    ----------
    instances : list of ChangeInstance
    true_boxes : list of dict
        ``center``, ``extent``, optional ``rotation`` (as :func:`true_change_boxes` returns).
    iou_threshold : float

    Returns
    -------
    dict
        ``precision`` (matched / instances), ``recall`` (matched / true boxes), ``f1``,
        ``n_instances``, ``n_true``, ``matches`` (list of ``{"instance", "true", "iou"}``) and
        ``iou`` (instances × true list of lists). 0/0 counts as 1: no instances has precision 1,
        no true boxes recall 1.
    """
    from scipy.optimize import linear_sum_assignment

    pred = [{"center": i.obb_center, "extent": i.obb_extent, "rotation": i.obb_rotation} for i in instances]
    iou = np.array([[box_iou(p, t) for t in true_boxes] for p in pred]).reshape(len(pred), len(true_boxes))
    matches = []
    if iou.size:
        rows, cols = linear_sum_assignment(-iou)
        matches = [{"instance": int(instances[r].id), "true": int(c), "iou": float(iou[r, c])}
                   for r, c in zip(rows, cols) if iou[r, c] >= iou_threshold]
    n_match = len(matches)
    precision = n_match / len(pred) if pred else 1.0
    recall = n_match / len(true_boxes) if true_boxes else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "n_instances": len(pred),
            "n_true": len(true_boxes), "iou_threshold": iou_threshold, "matches": matches,
            "iou": iou.round(4).tolist()}


__all__ = [
    "ChangeInstance", "box_iou", "change_instances", "change_opacities", "change_pointcloud", "change_values",
    "changed_mask", "colormap_rgb", "default_eps", "export_heatmap_splat", "export_instances",
    "export_pointcloud", "export_splat", "heatmap_gaussians", "instances_lineset", "match_instances",
    "oriented_box", "true_change_boxes",
]
