"""Camera paths for change fly-throughs: orbit, spiral, interpolation, and a JSON file format.

All paths are lists of :class:`~splatkit.cameras.Camera` at the size of a template camera (the
run's inference camera), so every frame renders at the resolution the model was trained at.

Path file (``render --path FILE.json`` reads it; the viewer's "Save camera path" writes it)::

    {
      "format": "splatkit-camera-path",
      "version": 1,
      "width": 240, "height": 135,          # image size in pixels (optional: the run's size)
      "keyframes": [
        {"position": [x, y, z],              # camera centre, world units
         "wxyz": [w, x, y, z],               # camera-to-world rotation, OpenCV axes
                                             # (x right, y down, z forward), as viser's camera
         "fov_y_deg": 45.0}                  # vertical field of view in degrees
      ]
    }

A file with ``K`` keyframes renders ``K`` frames as they are, or ``N`` frames interpolated through
them (:func:`interpolate_path`) when another frame count is asked for.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from splatkit.cameras import Camera, quaternion_to_rotation, rotation_to_quaternion
from splatkit.errors import ConfigError, InputError, MissingInputError

PATH_FORMAT = "splatkit-camera-path"
PATH_VERSION = 1
PATH_KINDS = ("orbit", "spiral", "interpolate")
#: Frames of a generated path when no count is given.
DEFAULT_FRAMES = 120
#: Captures covering more than this azimuth range (degrees) get a full-circle orbit.
FULL_ORBIT_COVERAGE_DEG = 270.0
#: A partial orbit sweeps the captured azimuth range widened by this factor (beyond the captured views) ...
ORBIT_WIDEN = 1.3
#: ... plus this many degrees.
ORBIT_MARGIN_DEG = 10.0
#: An up direction within this angle (degrees) of a world axis snaps to it: synthetic scenes and many
#: captures are axis-aligned, and the mean image-up of cameras that look down leans by their pitch.
SNAP_UP_DEG = 30.0
#: A spiral's height swings by this fraction of the orbit radius above and below the cameras' height.
SPIRAL_HEIGHT = 0.35
#: A spiral comes this close (fraction of the orbit radius) to the centre halfway through.
SPIRAL_ZOOM = 0.6


@dataclass(frozen=True)
class SceneFrame:
    """Where a capture is: the centre the cameras look at, the up direction, orbit radius and height.

    Attributes
    ----------
    center : (3,) float64
        Scene centre, world units.
    up : (3,) float64
        Unit up direction (:func:`scene_up`).
    radius : float
        Median horizontal distance of the cameras from ``center`` (perpendicular to ``up``).
    height : float
        Median height of the cameras above ``center`` along ``up``.
    azimuths : (C,) float64
        Azimuth of each camera around ``up`` in radians, in the basis :meth:`basis` returns.
    """

    center: np.ndarray
    up: np.ndarray
    radius: float
    height: float
    azimuths: np.ndarray

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Two unit vectors ``(e1, e2)`` spanning the plane perpendicular to ``up``."""
        helper = np.eye(3)[int(np.argmin(np.abs(self.up)))]
        e1 = np.cross(self.up, helper)
        e1 /= np.linalg.norm(e1)
        return e1, np.cross(self.up, e1)

    def eye(self, azimuth: float, radius: float, height: float) -> np.ndarray:
        """(3,) world point at ``azimuth`` (radians), horizontal ``radius`` and ``height`` from the centre."""
        e1, e2 = self.basis()
        return self.center + radius * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2) + height * self.up


def _axes_intersection(cameras: list[Camera]) -> np.ndarray | None:
    """Least-squares point nearest to every optical axis, or None when the axes are near parallel."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in cameras:
        d = cam.R[2]  # viewing direction in world coordinates
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.center
    eig = np.linalg.eigvalsh(A)
    if eig[0] < 1e-3 * eig[-1] * len(cameras) or eig[0] < 1e-9:
        return None
    return np.linalg.solve(A, b)


def scene_up(cameras: list[Camera]) -> np.ndarray:
    """(3,) unit up direction: the cameras' mean image-up (camera -y), snapped to a world axis within
    :data:`SNAP_UP_DEG`."""
    up = -np.mean([cam.R[1] for cam in cameras], axis=0)
    if np.linalg.norm(up) < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    axis = int(np.argmax(np.abs(up)))
    if abs(up[axis]) >= np.cos(np.deg2rad(SNAP_UP_DEG)):
        return np.sign(up[axis]) * np.eye(3)[axis]
    return up


def scene_frame(cameras: list[Camera], points: np.ndarray | None = None) -> SceneFrame:
    """Centre, up, radius and height of a capture, from its cameras and the model's Gaussians.

    Parameters
    ----------
    cameras : list of Camera
        The captured cameras (reference and inference).
    points : (N, 3) float, optional
        Gaussian centres. The centre is where the optical axes meet when that point lies within
        the middle 98% of the points on every axis; otherwise (front-facing captures whose axes are
        near parallel, or no points) the median of the points, or of the camera targets.

    Returns
    -------
    SceneFrame
    """
    if not cameras:
        raise InputError("scene_frame: no cameras (the run's instance has no posed views)")
    up = scene_up(cameras)
    centers = np.stack([cam.center for cam in cameras])
    center = _axes_intersection(cameras)
    if points is not None and len(points):
        points = np.asarray(points, np.float64)
        lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
        if center is None or not np.all((center >= lo) & (center <= hi)):
            center = np.median(points, axis=0)
    elif center is None:
        spread = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) or 1.0
        center = np.median(centers + spread * np.stack([cam.R[2] for cam in cameras]), axis=0)
    offsets = centers - center
    heights = offsets @ up
    horizontal = offsets - heights[:, None] * up
    radius = float(np.median(np.linalg.norm(horizontal, axis=1)))
    frame = SceneFrame(center, up, radius if radius > 1e-9 else 1.0, float(np.median(heights)), np.zeros(0))
    e1, e2 = frame.basis()
    azimuths = np.arctan2(horizontal @ e2, horizontal @ e1)
    return SceneFrame(frame.center, up, frame.radius, frame.height, azimuths)


def _fov_x_deg(template: Camera) -> float:
    return float(np.rad2deg(2 * np.arctan(0.5 * template.width / template.fx)))


def _look_at(frame: SceneFrame, eye: np.ndarray, template: Camera, name: str) -> Camera:
    return Camera.look_at(eye, frame.center, up=frame.up, width=template.width, height=template.height,
                          fov_x_deg=_fov_x_deg(template), name=name)


def orbit_azimuths(azimuths: np.ndarray, n_frames: int) -> np.ndarray:
    """(n_frames,) azimuths (radians) of an orbit over and beyond the captured range.

    A capture covering more than :data:`FULL_ORBIT_COVERAGE_DEG` gets a full circle starting at the
    first camera. Otherwise the orbit sweeps there and back over the captured range widened by
    :data:`ORBIT_WIDEN` plus :data:`ORBIT_MARGIN_DEG` (so the video loops and its ends leave the
    captured views), centred on the middle of the captured range.
    """
    if len(azimuths) == 0:
        return np.linspace(0, 2 * np.pi, n_frames, endpoint=False)
    order = np.sort(np.mod(azimuths, 2 * np.pi))
    gaps = np.diff(np.concatenate([order, order[:1] + 2 * np.pi]))
    widest = int(np.argmax(gaps))
    covered = 2 * np.pi - gaps[widest]
    if np.rad2deg(covered) > FULL_ORBIT_COVERAGE_DEG:
        return azimuths[0] + np.linspace(0, 2 * np.pi, n_frames, endpoint=False)
    start = order[(widest + 1) % len(order)]  # the captured range begins after the widest gap
    middle = start + covered / 2
    span = min(ORBIT_WIDEN * covered + np.deg2rad(ORBIT_MARGIN_DEG), 2 * np.pi)
    s = np.arange(n_frames) / max(n_frames, 1)
    return middle + 0.5 * span * np.sin(2 * np.pi * s)


def orbit_path(frame: SceneFrame, template: Camera, n_frames: int) -> list[Camera]:
    """Cameras on a horizontal orbit at the cameras' radius and height, looking at the centre.

    Parameters
    ----------
    frame : SceneFrame
    template : Camera
        Image size and horizontal field of view of every frame.
    n_frames : int

    Returns
    -------
    list of Camera
        Named ``orbit_000`` ...; azimuths from :func:`orbit_azimuths`.
    """
    _check_frames(n_frames)
    return [_look_at(frame, frame.eye(a, frame.radius, frame.height), template, f"orbit_{i:03d}")
            for i, a in enumerate(orbit_azimuths(frame.azimuths, n_frames))]


def spiral_path(frame: SceneFrame, template: Camera, n_frames: int) -> list[Camera]:
    """Cameras on a spiral: the orbit's azimuths, the height swinging by :data:`SPIRAL_HEIGHT` × radius
    and the distance closing to :data:`SPIRAL_ZOOM` × radius halfway, looking at the centre."""
    _check_frames(n_frames)
    s = np.arange(n_frames) / n_frames
    heights = frame.height + SPIRAL_HEIGHT * frame.radius * np.sin(4 * np.pi * s)
    radii = frame.radius * (1 - (1 - SPIRAL_ZOOM) * np.sin(np.pi * s))
    azimuths = orbit_azimuths(frame.azimuths, n_frames)
    return [_look_at(frame, frame.eye(a, r, h), template, f"spiral_{i:03d}")
            for i, (a, r, h) in enumerate(zip(azimuths, radii, heights))]


def interpolate_path(keyframes: list[Camera], n_frames: int, *, prefix: str = "interp") -> list[Camera]:
    """Cameras through ``keyframes`` in order: slerp of the rotations, cubic spline of the centres.

    Parameters
    ----------
    keyframes : list of Camera
        At least 2 (e.g. the inference cameras sorted by name); their intrinsics are interpolated
        linearly, the size is the first keyframe's.
    n_frames : int
        Frames, the first at ``keyframes[0]`` and the last at ``keyframes[-1]``; the frames between
        keyframes are viewpoints nobody photographed.

    Returns
    -------
    list of Camera
        Named ``<prefix>_000`` ...

    Notes
    -----
    The curve parameter is the cumulative distance between keyframe centres (plus a small share
    per keyframe, so keyframes at one place that only turn still take time).
    """
    from scipy.interpolate import CubicSpline, interp1d
    from scipy.spatial.transform import Rotation, Slerp

    _check_frames(n_frames)
    if len(keyframes) < 2:
        raise ConfigError(f"interpolate_path needs at least 2 keyframes, got {len(keyframes)}")
    centers = np.stack([k.center for k in keyframes])
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    steps += 0.1 * max(float(steps.mean()), 1e-6)
    knots = np.concatenate([[0.0], np.cumsum(steps)])
    s = np.linspace(0.0, knots[-1], n_frames)
    position = (CubicSpline(knots, centers, bc_type="natural") if len(keyframes) >= 3
                else interp1d(knots, centers, axis=0))
    rotation = Slerp(knots, Rotation.from_matrix(np.stack([k.R.T for k in keyframes])))  # camera-to-world
    intrinsics = interp1d(knots, np.array([[k.fx, k.fy, k.cx, k.cy] for k in keyframes]), axis=0)
    first = keyframes[0]
    out = []
    for i, (eye, c2w, (fx, fy, cx, cy)) in enumerate(zip(position(s), rotation(s).as_matrix(), intrinsics(s))):
        R = c2w.T
        out.append(Camera(float(fx), float(fy), float(cx), float(cy), first.width, first.height, R, -R @ eye,
                          f"{prefix}_{i:03d}"))
    return out


def _check_frames(n_frames: int) -> None:
    if int(n_frames) < 1:
        raise ConfigError(f"--frames must be at least 1, got {n_frames}")


# --------------------------------------------------------------------------- path files
def camera_to_keyframe(camera: Camera) -> dict:
    """The JSON keyframe of a camera: ``position``, ``wxyz`` (camera-to-world) and ``fov_y_deg``."""
    fov_y = float(np.rad2deg(2 * np.arctan(0.5 * camera.height / camera.fy)))
    return {"position": camera.center.tolist(), "wxyz": rotation_to_quaternion(camera.R.T).tolist(),
            "fov_y_deg": fov_y}


def keyframe_to_camera(keyframe: dict, width: int, height: int, name: str = "") -> Camera:
    """The camera of a JSON keyframe at ``width`` x ``height`` (square pixels, centred principal point)."""
    c2w = quaternion_to_rotation(np.asarray(keyframe["wxyz"], np.float64))
    R = c2w.T
    fy = 0.5 * height / np.tan(np.deg2rad(float(keyframe["fov_y_deg"])) / 2)
    eye = np.asarray(keyframe["position"], np.float64)
    return Camera(fy, fy, width / 2, height / 2, width, height, R, -R @ eye, name)


def save_path(keyframes: list[dict], path: str | os.PathLike, *, width: int, height: int) -> Path:
    """Write keyframes (as :func:`camera_to_keyframe` makes them) to a path file; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": PATH_FORMAT, "version": PATH_VERSION, "width": int(width), "height": int(height),
           "keyframes": keyframes}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)
    return path


def _check_keyframe(path: Path, i: int, keyframe) -> None:
    shapes = {"position": 3, "wxyz": 4}
    if not isinstance(keyframe, dict) or any(k not in keyframe for k in (*shapes, "fov_y_deg")):
        raise InputError(f"{path}: keyframe {i} needs 'position' [x, y, z], 'wxyz' [w, x, y, z] and 'fov_y_deg'")
    for key, size in shapes.items():
        value = np.asarray(keyframe[key], np.float64)
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise InputError(f"{path}: keyframe {i} '{key}' must be {size} finite numbers, got {keyframe[key]!r}")
    if np.linalg.norm(keyframe["wxyz"]) < 1e-9 or not 0 < float(keyframe["fov_y_deg"]) < 180:
        raise InputError(f"{path}: keyframe {i} needs a non-zero 'wxyz' and 0 < 'fov_y_deg' < 180")


def load_path(path: str | os.PathLike, template: Camera) -> list[Camera]:
    """The keyframe cameras of a path file, at the file's size (or the template's when absent).

    Raises
    ------
    MissingInputError
        No such file.
    InputError
        Not JSON, not a splatkit camera path, or a keyframe is malformed (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: no such camera path file (save one with the viewer's 'Save camera path')")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a JSON file ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != PATH_FORMAT or not isinstance(doc.get("keyframes"), list):
        raise InputError(f"{path}: not a splatkit camera path (expected \"format\": \"{PATH_FORMAT}\" and a "
                         "\"keyframes\" list; see docs/VIEWER.md)")
    if not doc["keyframes"]:
        raise InputError(f"{path}: the camera path has no keyframes")
    for i, keyframe in enumerate(doc["keyframes"]):
        _check_keyframe(path, i, keyframe)
    width, height = int(doc.get("width", template.width)), int(doc.get("height", template.height))
    return [keyframe_to_camera(k, width, height, f"keyframe_{i:03d}") for i, k in enumerate(doc["keyframes"])]


def make_path(spec: str, n_frames: int | None, *, frame: SceneFrame, template: Camera,
              inference: list[Camera]) -> list[Camera]:
    """The cameras of a path spec: ``orbit``, ``spiral``, ``interpolate`` or a path file.

    Parameters
    ----------
    spec : str
        One of :data:`PATH_KINDS` or a ``.json`` path file.
    n_frames : int or None
        Frames; None means :data:`DEFAULT_FRAMES` for the generated paths and the file's keyframes as they are.
    frame : SceneFrame
    template : Camera
        Size and field of view of generated frames.
    inference : list of Camera
        Keyframes of ``interpolate``.
    """
    frames = DEFAULT_FRAMES if n_frames is None else n_frames
    if spec == "orbit":
        return orbit_path(frame, template, frames)
    if spec == "spiral":
        return spiral_path(frame, template, frames)
    if spec == "interpolate":
        return interpolate_path(inference, frames)
    if not spec.lower().endswith(".json"):
        raise ConfigError(f"--path {spec!r}: choose {', '.join(PATH_KINDS)} or a camera path FILE.json")
    keyframes = load_path(spec, template)
    if n_frames is not None:
        _check_frames(n_frames)
    if n_frames is None or n_frames == len(keyframes):
        return keyframes
    if len(keyframes) == 1:
        return keyframes * n_frames
    return interpolate_path(keyframes, n_frames, prefix="path")
