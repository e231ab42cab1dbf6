"""A small CPU ray tracer on Open3D's ``RaycastingScene``.

Lambert + Blinn-Phong shading under ambient, directional and point lights, cast shadows from
shadow rays, solid textures evaluated in object-local coordinates, ``s x s`` supersampling with a
box filter, and an sRGB-like gamma. :func:`render_ids` gives the per-pixel surface identity (the
object-state uid at each pixel centre) that the exact ground truth is built from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..cameras import Camera
from .lighting import Lighting
from .scene import SceneObject
from .textures import Material, Sky, albedo

_MISS = np.uint32(0xFFFFFFFF)
_GAMMA = 1 / 2.2


@dataclass
class _Geometry:
    uid: int
    material: Material
    local_from_world: np.ndarray  # (4, 4)
    vertex_normals: np.ndarray | None  # (V, 3) world, for smooth parts
    faces: np.ndarray  # (F, 3)


class Tracer:
    """Ray-casting view of a list of objects.

    Parameters
    ----------
    objects : list[SceneObject]
        Placed objects; every part becomes one Open3D geometry.
    sky : Sky
        Radiance of rays that hit nothing.
    """

    def __init__(self, objects: list[SceneObject], sky: Sky) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.sky = sky
        self.geoms: list[_Geometry] = []
        for obj in objects:
            inv = np.linalg.inv(obj.transform)
            for part, mesh in zip(obj.parts, obj.world_meshes()):
                gid = self.scene.add_triangles(
                    o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),  # type: ignore[call-overload]  # stub wrongly requires dtype and device
                    o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),  # type: ignore[call-overload]  # stub wrongly requires dtype and device
                )
                assert gid == len(self.geoms)
                normals = np.asarray(mesh.vertex_normals) if part.smooth else None
                self.geoms.append(_Geometry(obj.uid, part.material, inv, normals, np.asarray(mesh.faces)))
        self.uids = np.array([g.uid for g in self.geoms] + [0], dtype=np.int64)  # index -1 -> sky (uid 0)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast (N, 3) rays: ``t`` (N,), ``geom`` (N,) int64 (-1 = miss), ``prim``, ``uv``, ``normal``.

        ``t`` is in units of the direction's length (directions need not be unit vectors).
        """
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        hit = {k: v.numpy() for k, v in self.scene.cast_rays(o3d.core.Tensor(rays)).items()}  # type: ignore[call-overload]  # stub wrongly requires dtype and device
        geom = hit["geometry_ids"].astype(np.int64)
        geom[hit["geometry_ids"] == _MISS] = -1
        return {
            "t": hit["t_hit"],
            "geom": geom,
            "prim": hit["primitive_ids"].astype(np.int64),
            "uv": hit["primitive_uvs"],
            "normal": hit["primitive_normals"],
        }

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: float) -> np.ndarray:
        """(N,) bool: something lies on ``origin + s * direction`` for ``s`` in (0, tfar)."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        occ = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=tfar)  # type: ignore[call-overload]  # stub wrongly requires dtype and device
        return occ.numpy().astype(bool)


def camera_rays(camera: Camera, supersample: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays through a ``supersample x supersample`` grid inside every pixel.

    Returns
    -------
    origins, directions : (H*s * W*s, 3) float64
        World origins (the camera centre) and un-normalised directions with camera-space z = 1.
    uv : (H*s * W*s, 2) float64
        Pixel coordinates of the samples (pixel centres at +0.5), row-major over the fine grid.
    """
    s = supersample
    u = (np.arange(camera.width * s) + 0.5) / s
    v = (np.arange(camera.height * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    d_cam = np.column_stack(
        [(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy, np.ones(len(uv))]
    )
    directions = d_cam @ camera.R  # rows: Rᵀ d
    return np.broadcast_to(camera.center, directions.shape).copy(), directions, uv


def render_ids(tracer: Tracer, camera: Camera) -> np.ndarray:
    """(H, W) int64 object-state uid seen through each pixel centre (0 = sky / nothing)."""
    o, d, _ = camera_rays(camera, 1)
    return tracer.uids[tracer.cast(o, d)["geom"]].reshape(camera.height, camera.width)


@dataclass
class Render:
    """Result of :func:`render_image`.

    Attributes
    ----------
    image : (H, W, 3) float32
        Display RGB in [0, 1] (gamma applied).
    points : (H*s * W*s, 3) float64
        World hit point of every sample (NaN where the ray hit nothing).
    uv : (H*s * W*s, 2) float64
        Pixel coordinates of the samples.
    """

    image: np.ndarray
    points: np.ndarray
    uv: np.ndarray


def _shade(tracer: Tracer, lighting: Lighting, p, n, view, mats_idx) -> np.ndarray:
    """Linear radiance (N, 3) at hit points ``p`` with facing normals ``n`` seen along ``view``."""
    out = np.zeros_like(p)
    alb = np.zeros_like(p)
    spec_w = np.zeros(len(p))
    shin = np.ones(len(p))
    for g in np.unique(mats_idx):
        sel = mats_idx == g
        geo = tracer.geoms[g]
        local = p[sel] @ geo.local_from_world[:3, :3].T + geo.local_from_world[:3, 3]
        alb[sel] = albedo(geo.material, local)
        spec_w[sel], shin[sel] = geo.material.specular, geo.material.shininess
    out += alb * lighting.ambient
    origin = p + n * 2e-3
    for light in lighting.lights:
        if light.kind == "directional":
            to_light = np.broadcast_to(-light.vector / np.linalg.norm(light.vector), p.shape)
            radiance = np.broadcast_to(light.color, p.shape)
            blocked = tracer.occluded(origin, to_light, np.inf)
        else:
            delta = light.vector - p
            dist2 = np.einsum("ij,ij->i", delta, delta)
            to_light = delta / np.sqrt(dist2)[:, None]
            radiance = light.color / np.maximum(dist2, 0.25)[:, None]
            blocked = tracer.occluded(origin, delta, 1.0)
        ndl = np.clip(np.einsum("ij,ij->i", n, to_light), 0, None) * ~blocked
        h = to_light - view
        h /= np.linalg.norm(h, axis=1, keepdims=True) + 1e-12
        spec = spec_w * np.clip(np.einsum("ij,ij->i", n, h), 0, None) ** shin * (ndl > 0)
        out += radiance * (alb * ndl[:, None] + spec[:, None])
    return out


def render_image(
    tracer: Tracer, lighting: Lighting, camera: Camera, supersample: int = 2, exposure: float = 1.0
) -> Render:
    """Shade ``camera``'s view.

    Parameters
    ----------
    tracer : Tracer
    lighting : Lighting
    camera : Camera
    supersample : int
        Samples per pixel side; the image is their box-filtered mean (4x area for 2).
    exposure : float
        Scale on linear radiance before gamma.
    """
    o, d, uv = camera_rays(camera, supersample)
    hit = tracer.cast(o, d)
    view = d / np.linalg.norm(d, axis=1, keepdims=True)
    radiance = np.empty_like(o)
    miss = hit["geom"] < 0
    radiance[miss] = tracer.sky.radiance(view[miss])
    sel = ~miss
    p = o[sel] + hit["t"][sel, None].astype(np.float64) * d[sel]
    n = hit["normal"][sel].astype(np.float64)
    geom = hit["geom"][sel]
    smooth = np.array([g.vertex_normals is not None for g in tracer.geoms] + [False])[geom]
    if smooth.any():
        for g in np.unique(geom[smooth]):
            k = np.flatnonzero(smooth & (geom == g))
            geo = tracer.geoms[g]
            tri = geo.faces[hit["prim"][sel][k]]
            bu, bv = hit["uv"][sel][k, 0:1], hit["uv"][sel][k, 1:2]
            vn = geo.vertex_normals
            assert vn is not None  # smooth: the geometry has vertex normals
            n[k] = (1 - bu - bv) * vn[tri[:, 0]] + bu * vn[tri[:, 1]] + bv * vn[tri[:, 2]]
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    n *= -np.sign(np.einsum("ij,ij->i", n, view[sel]) + 1e-12)[:, None]  # two-sided: face the viewer
    radiance[sel] = _shade(tracer, lighting, p, n, view[sel], geom)
    s = supersample
    img = radiance.reshape(camera.height, s, camera.width, s, 3).mean(axis=(1, 3))
    img = np.clip(img * exposure, 0, 1) ** _GAMMA
    points = np.full_like(o, np.nan)
    points[sel] = p
    return Render(img.astype(np.float32), points, uv)
