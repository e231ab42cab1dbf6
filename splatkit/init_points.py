"""Initial points on surfaces SIFT cannot triangulate: interpolated depth maps fused across views.

SfM triangulates points only where features match, so a 360° room reconstructed from photos has
points on its furniture and few on its bare walls; 3DGS then never grows Gaussians over the walls
in a short schedule, and every wall pixel of an inference view looks changed
(docs/DESIGN.md, "What the diagnostics taught"). This module fills such surfaces the way a plane
would: per reference view, the inverse depths of the visible sparse points are interpolated
linearly over their Delaunay triangulation in the image (exact for a planar surface, whose
inverse depth is affine in the pixel coordinates), the interpolated pixels are lifted to 3D, and
only those that the other views' interpolated depth maps confirm are kept (a triangle that bridges
an object and the wall behind it lands on a different membrane from every view, so it is
rejected). This is depth-map fusion as in multi-view stereo, with the sparse points as the only
depth cue.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from splatkit.cameras import Camera

#: Image-grid step (pixels) of the interpolated depth maps.
DEFAULT_STRIDE = 2
#: Relative depth agreement for a lifted pixel to count as confirmed by another view.
DEFAULT_TOLERANCE = 0.02
#: Other views that must confirm a lifted pixel.
DEFAULT_MIN_VIEWS = 2
#: Points added at most (a random subset of the fused points beyond this).
DEFAULT_MAX_POINTS = 10_000
#: A sparse point is visible in a view when within this factor of the nearest depth of its cell.
OCCLUSION_RATIO = 1.1
#: Cell size (pixels) of the coarse z-buffer deciding which sparse points a view sees.
OCCLUSION_CELL = 8


@dataclass(frozen=True)
class DepthMap:
    """Interpolated inverse depth of one view on a pixel grid.

    Attributes
    ----------
    camera : Camera
    stride : int
        Grid step; grid cell ``(i, j)`` is the pixel centre ``(u, v) = (j*stride + 0.5, i*stride + 0.5)``.
    inverse_depth : (H', W') float64
        ``1 / z`` (camera-space z), NaN outside the sparse points' convex hull.
    """

    camera: Camera
    stride: int
    inverse_depth: np.ndarray

    def lookup(self, uv: np.ndarray) -> np.ndarray:
        """(N,) inverse depth at the grid cell nearest to each pixel position ``uv`` (N, 2); NaN outside."""
        cols = np.floor(uv[:, 0] / self.stride).astype(np.int64)
        rows = np.floor(uv[:, 1] / self.stride).astype(np.int64)
        h, w = self.inverse_depth.shape
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        out = np.full(len(uv), np.nan)
        out[inside] = self.inverse_depth[rows[inside], cols[inside]]
        return out

    def pixels(self) -> np.ndarray:
        """(H'*W', 2) float64 pixel centres of the grid, row-major."""
        h, w = self.inverse_depth.shape
        rows, cols = np.mgrid[0:h, 0:w]
        return np.stack([cols.ravel() * self.stride + 0.5, rows.ravel() * self.stride + 0.5], axis=1)

    def lift(self) -> tuple[np.ndarray, np.ndarray]:
        """World points of the valid grid cells: ``(points (M, 3) float64, flat cell indices (M,))``."""
        inv = self.inverse_depth.ravel()
        valid = np.flatnonzero(np.isfinite(inv) & (inv > 0))
        uv, z = self.pixels()[valid], 1.0 / inv[valid]
        cam = self.camera
        x = np.stack([(uv[:, 0] - cam.cx) / cam.fx * z, (uv[:, 1] - cam.cy) / cam.fy * z, z], axis=1)
        return (x - cam.t) @ cam.R, valid


def visible_points(points: np.ndarray, camera: Camera, cell: int = OCCLUSION_CELL) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions and depths of the points a view plausibly sees.

    A point is kept when it lies in front of the camera, inside the image, and within
    :data:`OCCLUSION_RATIO` of the nearest depth among the points of its ``cell`` x ``cell`` pixel
    block (a coarse z-buffer: sparse points carry no visibility without their SfM tracks).

    Returns
    -------
    uv : (M, 2) float64
    depth : (M,) float64
    """
    uv, z = camera.project(points)
    ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    uv, z = uv[ok], z[ok]
    if len(z) == 0:
        return uv, z
    cells = (uv[:, 1] // cell).astype(np.int64) * (camera.width // cell + 1) + (uv[:, 0] // cell).astype(np.int64)
    nearest = np.full(cells.max() + 1, np.inf)
    np.minimum.at(nearest, cells, z)
    keep = z <= OCCLUSION_RATIO * nearest[cells]
    return uv[keep], z[keep]


def interpolate_depth(points: np.ndarray, camera: Camera, stride: int = DEFAULT_STRIDE) -> DepthMap:
    """Inverse depth of a view, linear over the Delaunay triangulation of its visible points."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    h, w = -(-camera.height // stride), -(-camera.width // stride)
    empty = DepthMap(camera, stride, np.full((h, w), np.nan))
    uv, z = visible_points(points, camera)
    if len(z) < 3:
        return empty
    try:
        interp = LinearNDInterpolator(uv, 1.0 / z)
    except QhullError:  # all points on one line in the image
        return empty
    grid = empty.pixels()
    return DepthMap(camera, stride, interp(grid).reshape(h, w))


def confirmations(points: np.ndarray, maps: list[DepthMap], skip: int, tolerance: float) -> np.ndarray:
    """(N,) int number of depth maps other than ``maps[skip]`` that agree with ``points`` (N, 3).

    A map agrees when the point projects inside its valid area at a depth within ``tolerance``
    (relative) of the map's.
    """
    count = np.zeros(len(points), dtype=np.int64)
    for k, depth_map in enumerate(maps):
        if k == skip:
            continue
        uv, z = depth_map.camera.project(points)
        inv = depth_map.lookup(np.where(np.isfinite(uv), uv, -1.0))
        with np.errstate(invalid="ignore"):
            count += (z > 0) & (np.abs(z * inv - 1.0) < tolerance)
    return count


def interpolated_points(
    points: np.ndarray,
    cameras: list[Camera],
    images: list[np.ndarray],
    *,
    stride: int = DEFAULT_STRIDE,
    tolerance: float = DEFAULT_TOLERANCE,
    min_views: int = DEFAULT_MIN_VIEWS,
    max_points: int = DEFAULT_MAX_POINTS,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface points between the sparse ``points``, confirmed by ``min_views`` other views.

    Parameters
    ----------
    points : (P, 3) float
        Sparse points (SfM's triangulated features).
    cameras : list of Camera
        Reference views.
    images : list of (H, W, 3) float32 in [0, 1]
        Their images at the cameras' sizes (the colours of the new points).
    stride, tolerance, min_views, max_points, seed
        Depth-map grid step (pixels), relative depth agreement, confirming views, cap on the number
        of returned points (a seeded random subset beyond it).

    Returns
    -------
    points : (M, 3) float64
        New points (the sparse ones are not included).
    colors : (M, 3) uint8
    """
    if len(cameras) != len(images):
        raise ValueError(f"interpolated_points: {len(cameras)} cameras but {len(images)} images")
    points = np.asarray(points, dtype=np.float64)
    maps = [interpolate_depth(points, cam, stride) for cam in cameras]
    found, found_colors = [], []
    for k, (depth_map, image) in enumerate(zip(maps, images)):
        lifted, cells = depth_map.lift()
        if len(lifted) == 0:
            continue
        keep = confirmations(lifted, maps, k, tolerance) >= min_views
        uv = depth_map.pixels()[cells[keep]]
        rows = np.minimum(uv[:, 1].astype(np.int64), image.shape[0] - 1)
        cols = np.minimum(uv[:, 0].astype(np.int64), image.shape[1] - 1)
        found.append(lifted[keep])
        found_colors.append(np.round(np.clip(image[rows, cols], 0, 1) * 255).astype(np.uint8))
    if not found:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    new, colors = np.concatenate(found), np.concatenate(found_colors)
    if len(new) > max_points:
        pick = np.random.default_rng(seed).choice(len(new), size=max_points, replace=False)
        new, colors = new[pick], colors[pick]
    return new, colors
