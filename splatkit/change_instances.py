"""3D change instances of a change-aware model, and their scoring against true boxes.

Changed Gaussians (``c̃ >= threshold`` and ``α̃ >= min_change_opacity``) are clustered in 3D with
Open3D's DBSCAN into change instances, each with an oriented bounding box, centroid, volume and mean
change. :func:`match_instances` scores them against true boxes (e.g. the changes of a synthetic
``scene.json``, read by :func:`true_change_boxes`).

The change value of a Gaussian is the view-independent part of its change SH,
``c̃ = max(SH_C0 * change[:, 0] + 0.5, 0)``, and its change opacity ``α̃ = sigmoid(logit)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import cast

import numpy as np
import torch

from splatkit.errors import InputError
from splatkit.eval import THRESHOLD
from splatkit.gaussians import SH_C0, Gaussians

#: The default DBSCAN radius is this multiple of the median nearest-neighbour spacing of the
#: changed Gaussians (about 20 neighbours within eps on a surface, 90 in a volume).
EPS_SPACING_FACTOR = 5.0
#: Samples per box axis for the sampled 3D IoU of two oriented boxes (16³ = 4096 per box).
IOU_SAMPLES_PER_AXIS = 16


def require_change(g: Gaussians) -> None:
    """Raise :class:`~splatkit.errors.InputError` unless ``g`` is a change-aware model."""
    if not g.has_change:
        raise InputError(
            "these Gaussians have no change channels (change_0.. / change_opacity attributes); heatmap, "
            "pointcloud and instance exports need the change-aware model written by `splatkit detect` "
            "(RUN/change_3dgs.ply), use --format splat for a plain 3DGS model"
        )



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
    require_change(g)
    assert g.change is not None
    dc = g.change[:, 0].detach().cpu().to(torch.float32)
    return torch.clamp(SH_C0 * dc + 0.5, min=0.0).numpy()


def change_opacities(g: Gaussians) -> np.ndarray:
    """(N,) float32 change opacity α̃ = sigmoid(change_opacity_logits); ValueError without change channels."""
    require_change(g)
    assert g.change_opacity_logits is not None
    return torch.sigmoid(g.change_opacity_logits.detach().cpu().to(torch.float32)).numpy()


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
    assert rot is not None and extent is not None  # set together with center
    return center.copy(), rot.copy(), np.maximum(extent, 0.0) + 2.0 * pad


def changed_mask(g: Gaussians, threshold: float = THRESHOLD, min_change_opacity: float = 0.1) -> np.ndarray:
    """(N,) bool: ``c̃ > threshold`` and ``α̃ >= min_change_opacity``; ValueError without change channels.

    Strict in c̃: a Gaussian that no view trained keeps its initial c̃ = 0.5 (and α̃ = 0.1), which
    is undecided, not changed.
    """
    return (change_values(g) > threshold) & (change_opacities(g) >= min_change_opacity)


def change_instances(g: Gaussians, *, threshold: float = THRESHOLD, min_change_opacity: float = 0.1,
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
        scene_json = cast(dict, json.loads(path.read_text()))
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
    "ChangeInstance", "change_instances", "changed_mask", "change_values", "change_opacities", "require_change",
    "default_eps", "oriented_box", "true_change_boxes", "box_iou", "match_instances",
]
