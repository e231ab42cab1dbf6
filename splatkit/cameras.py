"""Pinhole cameras: intrinsics, world-to-camera pose, conversions to and from COLMAP and OpenGL.

Conventions
-----------
* World-to-camera: ``x_cam = R @ x_world + t`` (COLMAP's convention). The camera looks down +z,
  x to the right, y down.
* Pixel ``(row i, col j)`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)``; a point projects to
  ``u = fx * x / z + cx``. This is COLMAP's convention, so resizing an image by a factor ``s``
  scales ``fx, fy, cx, cy`` by ``s`` exactly.
* OpenGL / NeRF camera-to-world matrices look down -z with y up; :meth:`Camera.from_opengl` and
  :meth:`Camera.to_opengl` flip the y and z axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

#: COLMAP camera models that are plain pinholes (no distortion).
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0])


def _as_rotation(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError(f"camera {name!r}: R is not a rotation matrix (R Rᵀ != I or det < 0)")
    return R


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with a world-to-camera pose.

    Parameters
    ----------
    fx, fy : float
        Focal lengths in pixels (> 0).
    cx, cy : float
        Principal point in pixels (COLMAP convention, pixel centres at +0.5).
    width, height : int
        Image size in pixels.
    R : (3, 3) float64
        World-to-camera rotation.
    t : (3,) float64
        World-to-camera translation.
    name : str
        Image name (file name relative to the image folder).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = ""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fx) and np.isfinite(self.fy) and self.fx > 0 and self.fy > 0):
            raise ValueError(
                f"camera {self.name!r}: focal length must be positive and finite, got fx={self.fx}, fy={self.fy}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "R", _as_rotation(self.R, self.name))
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"camera {self.name!r}: translation has non-finite values {t}")
        object.__setattr__(self, "t", t)

    # ----------------------------------------------------------------- derived quantities
    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float64 world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 camera centre in world coordinates, ``-Rᵀ t``."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self.width, self.height

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixel coordinates.

        Parameters
        ----------
        points : (N, 3) float
            World points.

        Returns
        -------
        uv : (N, 2) float64
            Pixel coordinates ``(u, v)`` (column, row) with pixel centres at +0.5.
        depth : (N,) float64
            Camera-space z; points with ``depth <= 0`` are behind the camera.
        """
        p = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)
        return uv, z

    # ----------------------------------------------------------------- transforms
    def resized(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor`` (0.5 halves the size).

        The new size is ``round(width * factor) x round(height * factor)``; the intrinsics scale by
        the ratio actually achieved per axis, so projections stay exact.
        """
        if factor <= 0:
            raise ValueError(f"resize factor must be positive, got {factor}")
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy, width=w, height=h)

    @classmethod
    def look_at(
        cls,
        eye: npt.ArrayLike,
        target: npt.ArrayLike,
        *,
        up: npt.ArrayLike = (0.0, 0.0, 1.0),
        width: int,
        height: int,
        fov_x_deg: float = 60.0,
        name: str = "",
    ) -> Camera:
        """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

        Parameters
        ----------
        eye, target, up : (3,) float
            World-space camera centre, look-at point and up direction.
        width, height : int
            Image size in pixels.
        fov_x_deg : float
            Horizontal field of view in degrees; square pixels, principal point at the centre.
        """
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        forward = target - eye
        if np.linalg.norm(forward) < 1e-12:
            raise ValueError("look_at: eye and target coincide")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("look_at: the up vector is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        f = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2)
        return cls(f, f, width / 2, height / 2, width, height, R, -R @ eye, name)

    @classmethod
    def from_opengl(
        cls, c2w: np.ndarray, *, fx: float, fy: float, cx: float, cy: float, width: int, height: int, name: str = ""
    ) -> Camera:
        """From an OpenGL / NeRF camera-to-world matrix (3x4 or 4x4; camera looks down -z, y up)."""
        c2w = np.asarray(c2w, dtype=np.float64)
        R_c2w = c2w[:3, :3] @ _GL_FROM_CV
        R = R_c2w.T
        return cls(fx, fy, cx, cy, width, height, R, -R @ c2w[:3, 3], name)

    def to_opengl(self) -> np.ndarray:
        """(4, 4) float64 OpenGL / NeRF camera-to-world matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R.T @ _GL_FROM_CV
        m[:3, 3] = self.center
        return m

    @classmethod
    def from_transforms_json(cls, meta: dict, *, width: int | None = None, height: int | None = None) -> list[Camera]:
        """Cameras of a NeRF-style ``transforms.json`` dict (``camera_angle_x`` or ``fl_x``/``fl_y``)."""
        w = int(meta.get("w", width or 0))
        h = int(meta.get("h", height or 0))
        if w <= 0 or h <= 0:
            raise ValueError("transforms.json has no 'w'/'h': pass width= and height=")
        if "fl_x" in meta:
            fx, fy = float(meta["fl_x"]), float(meta.get("fl_y", meta["fl_x"]))
        else:
            fx = fy = 0.5 * w / np.tan(0.5 * float(meta["camera_angle_x"]))
        cx, cy = float(meta.get("cx", w / 2)), float(meta.get("cy", h / 2))
        return [
            cls.from_opengl(np.array(f["transform_matrix"]), fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h,
                            name=str(f.get("file_path", "")))
            for f in meta["frames"]
        ]

    # ----------------------------------------------------------------- COLMAP
    @classmethod
    def from_colmap(
        cls, model: str, width: int, height: int, params, qvec_wxyz, tvec, name: str = ""
    ) -> Camera:
        """From COLMAP camera model parameters and an image pose (``qvec`` as w, x, y, z).

        Only undistorted models are accepted: ``PINHOLE`` (fx, fy, cx, cy) and ``SIMPLE_PINHOLE``
        (f, cx, cy). Any other model raises with the command that undistorts the images.
        """
        params = [float(p) for p in params]
        if model == "PINHOLE":
            fx, fy, cx, cy = params
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = params
            fy = fx
        else:
            raise ValueError(
                f"image {name!r}: COLMAP camera model {model} has lens distortion; splatkit needs PINHOLE or "
                "SIMPLE_PINHOLE. Undistort first: `colmap image_undistorter --image_path IMAGES --input_path "
                "sparse/0 --output_path undistorted` (or `splatkit register`, which undistorts for you)."
            )
        return cls(fx, fy, cx, cy, width, height, quaternion_to_rotation(qvec_wxyz), tvec, name)

    def to_colmap(self) -> tuple[str, list[float], np.ndarray, np.ndarray]:
        """``(model, params, qvec_wxyz, tvec)`` for a COLMAP text model (PINHOLE)."""
        return "PINHOLE", [self.fx, self.fy, self.cx, self.cy], rotation_to_quaternion(self.R), self.t.copy()


def quaternion_to_rotation(q_wxyz) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    quat = np.asarray(q)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


def camera_extent(cameras: list[Camera]) -> float:
    """3DGS scene extent: 1.1 x the largest distance of a camera centre from their mean."""
    if not cameras:
        raise ValueError("camera_extent: no cameras")
    centers = np.stack([c.center for c in cameras])
    radius = float(np.linalg.norm(centers - centers.mean(0), axis=1).max())
    return 1.1 * (radius if radius > 0 else 1.0)
