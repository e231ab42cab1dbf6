"""COLMAP sparse models: reading (text or binary, through pycolmap) and writing text models."""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import InputError, MissingInputError
from .colmap_check import MODEL_FILES as _MODEL_FILES
from .colmap_check import check_model


@dataclass
class ColmapModel:
    """The cameras and points of a sparse model.

    Attributes
    ----------
    cameras : list[Camera]
        One per registered image, sorted by name; ``Camera.name`` is the image name.
    points : (P, 3) float64
        World points.
    colors : (P, 3) uint8
        Their RGB colours.
    """

    cameras: list[Camera]
    points: np.ndarray
    colors: np.ndarray


def _check_dir(sparse_dir: Path) -> None:
    if not sparse_dir.is_dir():
        raise MissingInputError(f"COLMAP model folder not found: {sparse_dir}")
    for stem in _MODEL_FILES:
        if not any((sparse_dir / f"{stem}{ext}").is_file() for ext in (".bin", ".txt")):
            raise MissingInputError(
                f"COLMAP model in {sparse_dir} is incomplete: no {stem}.bin or {stem}.txt "
                f"(a model needs cameras, images and points3D)"
            )


def read_model(sparse_dir) -> ColmapModel:
    """Read a COLMAP model (``.bin`` or ``.txt``) from ``sparse_dir`` (e.g. ``sparse/0``).

    Raises
    ------
    MissingInputError
        The folder or one of the model files is missing.
    InputError
        A file is damaged (named with the byte or line), references something the model lacks, holds
        non-finite values, or a camera has lens distortion.
    """
    # open3d must be loaded before pycolmap: the other order corrupts the heap (double free) once
    # Open3D ray casting runs in the same process (open3d 0.20 + pycolmap 4.2 wheels).
    import open3d  # noqa: F401
    import pycolmap

    sparse_dir = Path(sparse_dir)
    _check_dir(sparse_dir)
    check_model(sparse_dir)
    try:
        rec = pycolmap.Reconstruction(str(sparse_dir))
    except Exception as err:  # pycolmap raises bare RuntimeErrors on malformed files
        raise InputError(f"cannot read the COLMAP model in {sparse_dir}: {err}") from err
    try:
        cameras = reconstruction_cameras(rec)
    except ValueError as err:  # a distorted camera model: the message holds the undistortion command
        raise InputError(f"{sparse_dir}: {err}") from err
    pts = list(rec.points3D.values())
    points = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    return ColmapModel(cameras, points, colors)


def reconstruction_cameras(rec, *, pinhole_part: bool = False) -> list[Camera]:
    """The posed images of a ``pycolmap.Reconstruction`` as cameras, sorted by name.

    Parameters
    ----------
    rec : pycolmap.Reconstruction
    pinhole_part : bool
        False: cameras must be undistorted (``Camera.from_colmap`` rejects distortion with the fix).
        True: any camera model, keeping only its calibration matrix (for comparing poses, e.g. of
        SfM models before undistortion).
    """
    cameras = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam, pose = rec.cameras[image.camera_id], image.cam_from_world()
        if pinhole_part:
            K = cam.calibration_matrix()
            cameras.append(Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], cam.width, cam.height,
                                  pose.rotation.matrix(), pose.translation, image.name))
        else:
            x, y, z, w = pose.rotation.quat  # pycolmap stores x, y, z, w
            cameras.append(Camera.from_colmap(cam.model.name, cam.width, cam.height, cam.params, [w, x, y, z],
                                              pose.translation, image.name))
    return sorted(cameras, key=lambda c: c.name)


def _intrinsics_key(cam: Camera) -> tuple:
    return (cam.width, cam.height, *np.round([cam.fx, cam.fy, cam.cx, cam.cy], 9))


def write_text_model(
    sparse_dir,
    cameras: list[Camera],
    points: np.ndarray,
    colors: np.ndarray,
    observations: dict[str, np.ndarray] | None = None,
) -> None:
    """Write ``cameras.txt images.txt points3D.txt`` (PINHOLE) atomically.

    Parameters
    ----------
    sparse_dir : str or Path
        Output folder; replaced as a whole once the new model is complete.
    cameras : list[Camera]
        One per image (image ids follow the list order, from 1); identical intrinsics share one
        COLMAP camera.
    points : (P, 3) float
    colors : (P, 3) uint8
    observations : dict, optional
        Image name -> (K, 3) array of ``(x, y, point_index)`` 2D observations (pixel centres at
        +0.5, point index into ``points``), written as the image's POINTS2D and the points' tracks.
    """
    sparse_dir = Path(sparse_dir)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(colors) != len(points):
        raise ValueError(f"write_text_model: {len(points)} points but {len(colors)} colours")
    names = [c.name for c in cameras]
    if len(set(names)) != len(names) or not all(names):
        raise ValueError("write_text_model: camera names must be unique and non-empty")
    observations = observations or {}
    cam_ids: dict[tuple, int] = {}
    cam_lines, img_lines = [], []
    tracks: list[list[str]] = [[] for _ in range(len(points))]
    for image_id, cam in enumerate(cameras, start=1):
        key = _intrinsics_key(cam)
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            model, params, _, _ = cam.to_colmap()
            cam_lines.append(
                f"{cam_ids[key]} {model} {cam.width} {cam.height} " + " ".join(f"{p:.12g}" for p in params)
            )
        _, _, q, t = cam.to_colmap()
        img_lines.append(
            f"{image_id} " + " ".join(f"{v:.17g}" for v in (*q, *t)) + f" {cam_ids[key]} {cam.name}"
        )
        obs = np.asarray(observations.get(cam.name, np.zeros((0, 3)))).reshape(-1, 3)
        img_lines.append(" ".join(f"{x:.9g} {y:.9g} {int(pid) + 1}" for x, y, pid in obs))
        for k, pid in enumerate(obs[:, 2].astype(int)):
            tracks[pid].append(f"{image_id} {k}")
    pt_lines = [
        f"{i + 1} {p[0]:.17g} {p[1]:.17g} {p[2]:.17g} {c[0]} {c[1]} {c[2]} 0 " + " ".join(tr)
        for i, (p, c, tr) in enumerate(zip(points, colors.astype(int), tracks))
    ]
    header = "# written by splatkit\n"
    sparse_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{sparse_dir.name}.", dir=sparse_dir.parent))
    tmp.chmod(0o755)  # mkdtemp makes it private; the model is an ordinary folder once renamed
    try:
        for stem, lines in (("cameras", cam_lines), ("images", img_lines), ("points3D", pt_lines)):
            (tmp / f"{stem}.txt").write_text(header + "\n".join(lines) + "\n")
        if sparse_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{sparse_dir.name}.old.", dir=sparse_dir.parent))
            os.replace(sparse_dir, old / "model")
            os.replace(tmp, sparse_dir)
            shutil.rmtree(old)
        else:
            os.replace(tmp, sparse_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
