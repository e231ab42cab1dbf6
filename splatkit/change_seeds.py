"""Gaussians for structures the inference capture added: a visual hull of the candidate masks.

Change-3DGS_inf starts from 3DGS_ref, which has no Gaussians where an object was *added*, and
3DGS densification grows new ones only from Gaussians already nearby: on the surface behind the
object. In a short change stage they never get there (Cantina/Instance_1 of the synthetic suite,
750 change steps: 46 Gaussians inside an added bin's box before, 50 after). The change stream
then has to paint the object's silhouette onto that background surface, where each view puts it
somewhere else, the multi-view consensus rejects it, and added objects lost half of their
candidate recall (0.78 -> 0.39) while removed ones kept theirs (0.86 -> 0.82).

This module places Gaussians where the inference capture shows something new, by voting in
3D. A point is in the reference's *free space* for a view when it lies in front of the surface
that 3DGS_ref renders there (opaque pixels only: a view says nothing about the space in front of
a region the reference never saw). A free-space point that the candidate masks mark in at least
half of the views seeing it as free (the method's 0.5 everywhere) lies in the visual hull of the
marked silhouettes: where a new object can stand. Points on or behind the reference surface are
never voted for, so a removed object (whose Gaussians the reference already has) adds nothing.
The seeds are ordinary initial Gaussians (colour: the mean inference colour of the views that mark
them, opacity 0.1 as 3DGS initialises), and the change stage's optimisation keeps, moves or
prunes them like any other: a seed in front of an unchanged surface is driven transparent by the
RGB loss.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from splatkit.cameras import Camera
from splatkit.eval import THRESHOLD

#: Fraction of the free-space views that must mark a point (the method's threshold).
MARKED_FRACTION = 0.5
#: Views that must see a point in free space before their vote counts.
MIN_VIEWS = 3
#: Seeds kept at most (an evenly spread subset beyond this).
MAX_SEEDS = 10_000
#: Voxel edge in pixel footprints at the median depth of the inference views.
VOXEL_PIXELS = 2.0
#: Grid cells at most; the voxel grows when the scene bounds would need more.
MAX_CELLS = 4_000_000
#: Points this many voxels in front of the rendered reference depth still count as on the surface.
SURFACE_MARGIN_VOXELS = 2.0


def _pixels(camera: Camera, points: np.ndarray, shape: tuple[int, int]):
    """Indices of the points that project inside an image of ``shape``, their pixel rows, columns, depths."""
    h, w = shape
    uv, z = camera.project(points)
    with np.errstate(invalid="ignore"):
        cols, rows = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    idx = np.flatnonzero((z > 0) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h))
    return idx, rows[idx].astype(np.int64), cols[idx].astype(np.int64), z[idx]


def free_space_votes(
    points: np.ndarray,
    cameras: Sequence[Camera],
    depths: np.ndarray,
    alphas: np.ndarray,
    masks: np.ndarray,
    *,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the views that see it in the reference's free space, and those that mark it.

    Parameters
    ----------
    points : (N, 3) float
        World points.
    cameras : sequence of Camera
        ``B`` views.
    depths, alphas : (B, H, W) float
        Expected depth and accumulated opacity of 3DGS_ref rendered at the cameras.
    masks : (B, H, W) float
        Candidate change masks (marked: ``>= 0.5``).
    margin : float
        World distance in front of the rendered depth below which a point counts as on the surface.

    Returns
    -------
    seen, marked : (N,) int32
        Number of views with the point inside the image, in front of an opaque reference pixel by
        more than ``margin``; and how many of those mark its pixel.
    """
    points = np.asarray(points, dtype=np.float64)
    seen = np.zeros(len(points), np.int32)
    marked = np.zeros(len(points), np.int32)
    for cam, depth, alpha, mask in zip(cameras, depths, alphas, masks):
        idx, r, c, z = _pixels(cam, points, depth.shape)
        free = (alpha[r, c] >= THRESHOLD) & (z < depth[r, c] - margin)
        idx, r, c = idx[free], r[free], c[free]
        seen[idx] += 1
        marked[idx] += mask[r, c] >= THRESHOLD
    return seen, marked


def voxel_size(cameras: Sequence[Camera], depths: np.ndarray, alphas: np.ndarray) -> float:
    """Voxel edge: :data:`VOXEL_PIXELS` pixel footprints at the median rendered depth."""
    opaque = [d[a >= THRESHOLD] for d, a in zip(depths, alphas)]
    values = np.concatenate(opaque) if opaque else np.zeros(0)
    if values.size == 0:
        raise ValueError("the reference renders no opaque pixel at the inference poses: nothing to vote on")
    focal = float(np.median([cam.fx for cam in cameras]))
    return VOXEL_PIXELS * float(np.median(values)) / focal


def _grid(bounds: np.ndarray, voxel: float) -> tuple[np.ndarray, float]:
    lo, hi = bounds
    voxel = max(voxel, float(np.prod(hi - lo) / MAX_CELLS) ** (1 / 3))
    axes = [np.arange(a + voxel / 2, b, voxel) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3), voxel


def added_structure_seeds(
    cameras: Sequence[Camera],
    images: np.ndarray,
    masks: np.ndarray,
    depths: np.ndarray,
    alphas: np.ndarray,
    bounds: np.ndarray,
    *,
    max_seeds: int = MAX_SEEDS,
    chunk: int = 500_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (and colours) where the inference views show structure the reference lacks.

    Parameters
    ----------
    cameras : sequence of Camera
        The ``B`` inference cameras.
    images : (B, H, W, 3) float in [0, 1]
        The inference photos.
    masks : (B, H, W) float
        Their candidate change masks.
    depths, alphas : (B, H, W) float
        3DGS_ref's expected depth and opacity at those cameras.
    bounds : (2, 3) float
        World box searched (e.g. the reference Gaussians' extent).
    max_seeds : int
        At most this many points (every k-th of the hull beyond it).

    Returns
    -------
    points : (M, 3) float64
        Voxel centres of the free-space hull of the marked silhouettes (M may be 0).
    colors : (M, 3) float32
        Mean inference colour over the views marking each point.
    """
    images = np.asarray(images, dtype=np.float32)
    masks = np.asarray(masks)
    if not (len(cameras) == len(images) == len(masks) == len(depths) == len(alphas)):
        raise ValueError("added_structure_seeds: one image, mask, depth and alpha per camera")
    grid, voxel = _grid(np.asarray(bounds, dtype=np.float64), voxel_size(cameras, depths, alphas))
    margin = SURFACE_MARGIN_VOXELS * voxel
    hull = [np.zeros((0, 3))]
    for start in range(0, len(grid), chunk):
        part = grid[start:start + chunk]
        seen, marked = free_space_votes(part, cameras, depths, alphas, masks, margin=margin)
        hull.append(part[(seen >= MIN_VIEWS) & (marked >= MARKED_FRACTION * seen)])
    points = np.concatenate(hull)
    if len(points) > max_seeds:
        points = points[np.linspace(0, len(points) - 1, max_seeds).round().astype(np.int64)]
    return points, _mean_marked_colour(points, cameras, images, masks)


def _mean_marked_colour(points, cameras, images, masks) -> np.ndarray:
    total = np.zeros((len(points), 3), np.float64)
    count = np.zeros(len(points), np.int64)
    for cam, image, mask in zip(cameras, images, masks):
        idx, r, c, _ = _pixels(cam, points, mask.shape)
        on = mask[r, c] >= THRESHOLD
        total[idx[on]] += image[r[on], c[on]]
        count[idx[on]] += 1
    return (total / np.maximum(count, 1)[:, None]).astype(np.float32)
