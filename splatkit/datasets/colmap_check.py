"""Checks of a COLMAP model's files before pycolmap reads them.

pycolmap's readers trust the files: a truncated image name loops forever, a huge count reserves
# memory or loops for hours, a track naming a missing image reads out of bounds. Every file is
walked here first, each count checked against the bytes (or tokens) that follow, then the
cross-references and the values that must be finite. :func:`check_model` raises
:class:`~splatkit.errors.InputError` naming the file, the byte or line, and the record.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

MODEL_FILES = ("cameras", "images", "points3D")

#: COLMAP camera model id -> (name, number of parameters).
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
    12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5), 14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4), 16: ("EUCM", 6),
    17: ("EQUIRECTANGULAR", 2),
}
_PARAMS_BY_NAME = dict(CAMERA_MODELS.values())
_SENSOR_TYPES = {0: "CAMERA", 1: "IMU"}
_FIX = ("the model is damaged or not a COLMAP model: export it again (`colmap model_converter`) "
        "or re-run `splatkit register`")


@dataclass
class _Parsed:
    """What the checks need of a model: ids, references and the values that must be finite."""

    cameras: dict = field(default_factory=dict)  # id -> (model name, width, height, params)
    images: dict = field(default_factory=dict)  # id -> (camera id, name, number of 2D points, qvec, tvec)
    points: dict = field(default_factory=dict)  # id -> (xyz, track as list of (image id, point2D index))
    rigs: dict | None = None  # id -> camera ids of its sensors; None without rigs file
    frames: dict | None = None  # id -> (rig id, image ids)


class _Cursor:
    """A bounds-checked reader of one binary model file."""

    def __init__(self, path: Path):
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def error(self, message: str) -> InputError:
        return InputError(f"{self.path}: at byte {self.pos}: {message}; {_FIX}")

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise self.error(f"the file ends inside {what}")
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def count(self, fmt: str, what: str, record_bytes: int) -> int:
        (n,) = self.unpack(fmt, f"the number of {what}")
        left = len(self.data) - self.pos
        if n * record_bytes > left:
            raise self.error(f"the file claims {n} {what} of at least {record_bytes} bytes each, "
                             f"but only {left} bytes follow")
        return n

    def skip(self, size: int) -> None:
        self.pos += size  # callers have checked ``size`` with :meth:`count`

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self.error(f"the file ends inside {what} (no terminating NUL)")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise self.error(f"{what} is not UTF-8 text") from None

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise self.error(f"{len(self.data) - self.pos} bytes follow the last record")


def _bin_cameras(cur: _Cursor, out: _Parsed) -> None:
    for _ in range(cur.count("Q", "cameras", 24)):
        cam_id, model_id, width, height = cur.unpack("iiQQ", "a camera record")
        if model_id not in CAMERA_MODELS:
            raise cur.error(f"camera {cam_id} has unknown model id {model_id}")
        name, n_params = CAMERA_MODELS[model_id]
        params = cur.unpack(f"{n_params}d", f"the parameters of camera {cam_id}")
        _add(out.cameras, cam_id, (name, width, height, params), cur.path, "camera")


def _bin_images(cur: _Cursor, out: _Parsed) -> None:
    for _ in range(cur.count("Q", "images", 73)):
        image_id, *pose, cam_id = cur.unpack("I7dI", "an image record")
        name = cur.cstring(f"the name of image {image_id}")
        n_points = cur.count("Q", f"2D points of image {name!r}", 24)
        cur.skip(24 * n_points)
        _add(out.images, image_id, (cam_id, name, n_points, pose[:4], pose[4:]), cur.path, "image")


def _bin_points(cur: _Cursor, out: _Parsed) -> None:
    for _ in range(cur.count("Q", "3D points", 51)):
        point_id, *xyz = cur.unpack("Q3d3Bd", "a 3D point record")[:4]
        n_track = cur.count("Q", f"track elements of 3D point {point_id}", 8)
        track = list(zip(*[iter(cur.unpack(f"{2 * n_track}I", "a track"))] * 2))
        _add(out.points, point_id, (xyz, track), cur.path, "3D point")


def _bin_rigs(cur: _Cursor, out: _Parsed) -> None:
    out.rigs = {}
    for _ in range(cur.count("Q", "rigs", 8)):
        rig_id, n_sensors = cur.unpack("II", "a rig record")
        if n_sensors * 8 > len(cur.data) - cur.pos:
            raise cur.error(f"rig {rig_id} claims {n_sensors} sensors, more than the bytes left")
        sensors = [cur.unpack("iI", "a rig sensor")] if n_sensors else []
        for _ in range(max(n_sensors - 1, 0)):
            sensors.append(cur.unpack("iI", "a rig sensor"))
            if cur.unpack("B", "a rig sensor pose flag")[0]:
                cur.unpack("7d", "a rig sensor pose")
        _add(out.rigs, rig_id, _sensor_cameras(sensors, cur.error), cur.path, "rig")


def _bin_frames(cur: _Cursor, out: _Parsed) -> None:
    out.frames = {}
    for _ in range(cur.count("Q", "frames", 68)):
        frame_id, rig_id = cur.unpack("II7d", "a frame record")[:2]
        n_data = cur.count("I", f"data ids of frame {frame_id}", 16)
        data = list(zip(*[iter(cur.unpack("iIQ" * n_data, "frame data ids"))] * 3))
        images = [d[2] for d in data if _sensor_type(d[0], cur.error) == "CAMERA"]
        _add(out.frames, frame_id, (rig_id, images), cur.path, "frame")


def _sensor_type(value, error) -> str:
    if value not in _SENSOR_TYPES and value not in _SENSOR_TYPES.values():
        raise error(f"unknown sensor type {value!r} (expected CAMERA or IMU)")
    return _SENSOR_TYPES.get(value, value)


def _sensor_cameras(sensors, error) -> set:
    return {sensor_id for kind, sensor_id in sensors if _sensor_type(kind, error) == "CAMERA"}


def _add(table: dict, key, value, path: Path, what: str) -> None:
    if key in table:
        raise InputError(f"{path}: {what} id {key} appears twice; {_FIX}")
    table[key] = value


class _Lines:
    """The lines of one text model file, split as COLMAP splits them (on ``\\n``, fields on one space)."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.lines = path.read_text(encoding="utf-8").split("\n")
        except UnicodeDecodeError as err:
            raise InputError(f"{path}: not UTF-8 text ({err}); {_FIX}") from None

    def data(self):
        """``(line number, fields)`` of each line that is neither empty nor a comment."""
        index = 0
        while index < len(self.lines):
            index += 1
            text = self.lines[index - 1].strip()
            if text and not text.startswith("#"):
                yield index, text.split(" ")

    def error(self, lineno: int, message: str) -> InputError:
        return InputError(f"{self.path}:{lineno}: {message}; {_FIX}")

    def need(self, lineno: int, fields: list[str], count: int, what: str) -> None:
        if len(fields) < count:
            raise self.error(lineno, f"{what} needs at least {count} fields, got {len(fields)}")

    def ints(self, lineno: int, fields, what: str, low: int = 0, high: int = 2**32 - 1) -> list[int]:
        try:
            values = [int(f) for f in fields]
        except ValueError:
            raise self.error(lineno, f"{what} must be integers, got {' '.join(fields)!r}") from None
        if any(not low <= v <= high for v in values):
            raise self.error(lineno, f"{what} must be in {low}..{high}, got {' '.join(fields)!r}")
        return values

    def floats(self, lineno: int, fields, what: str) -> list[float]:
        try:
            return [float(f) for f in fields]
        except ValueError:
            raise self.error(lineno, f"{what} must be numbers, got {' '.join(fields)!r}") from None


def _txt_cameras(src: _Lines, out: _Parsed) -> None:
    for lineno, f in src.data():
        src.need(lineno, f, 4, "a camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[])")
        cam_id, width, height = src.ints(lineno, [f[0], f[2], f[3]], "CAMERA_ID WIDTH HEIGHT")
        if f[1] not in _PARAMS_BY_NAME:
            raise src.error(lineno, f"unknown camera model {f[1]!r}")
        if len(f) - 4 != _PARAMS_BY_NAME[f[1]]:
            raise src.error(lineno, f"a {f[1]} camera has {_PARAMS_BY_NAME[f[1]]} parameters, got {len(f) - 4}")
        params = src.floats(lineno, f[4:], "camera parameters")
        _add(out.cameras, cam_id, (f[1], width, height, params), src.path, f"(line {lineno}) camera")


def _txt_images(src: _Lines, out: _Parsed) -> None:
    for lineno, f in src.data():
        src.need(lineno, f, 10, "an image line (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)")
        if len(f) > 10:
            raise src.error(lineno, f"the image name {' '.join(f[9:])!r} contains a space, which the COLMAP text "
                                    "format cannot hold; rename the image or write a binary model")
        image_id, cam_id = src.ints(lineno, [f[0], f[8]], "IMAGE_ID CAMERA_ID")
        pose = src.floats(lineno, f[1:8], "QW QX QY QZ TX TY TZ")
        if lineno >= len(src.lines) or (lineno == len(src.lines) - 1 and not src.lines[lineno]):
            raise src.error(lineno, f"image {f[9]!r} has no POINTS2D line after it (the file is truncated)")
        points = src.lines[lineno].strip()
        n_fields = len(points.split(" ")) if points else 0
        if n_fields % 3:
            raise src.error(lineno + 1, f"POINTS2D of image {f[9]!r} has {n_fields} fields, not (X, Y, POINT3D_ID) "
                                        "triples")
        _add(out.images, image_id, (cam_id, f[9], n_fields // 3, pose[:4], pose[4:]), src.path,
             f"(line {lineno}) image")
        src.lines[lineno] = "#"  # the POINTS2D line is consumed; the generator skips it as a comment


def _txt_points(src: _Lines, out: _Parsed) -> None:
    for lineno, f in src.data():
        src.need(lineno, f, 8, "a 3D point line (POINT3D_ID X Y Z R G B ERROR TRACK[])")
        (point_id,) = src.ints(lineno, f[:1], "POINT3D_ID", high=2**63 - 1)
        xyz = src.floats(lineno, f[1:4] + f[7:8], "X Y Z ERROR")[:3]
        src.ints(lineno, f[4:7], "R G B", high=255)
        if (len(f) - 8) % 2:
            raise src.error(lineno, "the track of a 3D point must be (IMAGE_ID, POINT2D_IDX) pairs")
        track = src.ints(lineno, f[8:], "track elements")
        _add(out.points, point_id, (xyz, list(zip(track[::2], track[1::2]))), src.path, f"(line {lineno}) 3D point")


def _txt_rigs(src: _Lines, out: _Parsed) -> None:
    out.rigs = {}
    for lineno, f in src.data():
        src.need(lineno, f, 2, "a rig line (RIG_ID NUM_SENSORS ...)")
        rig_id, n_sensors = src.ints(lineno, f[:2], "RIG_ID NUM_SENSORS")
        rest, sensors = f[2:], []
        for k in range(n_sensors):
            width = 2 if k == 0 else 3
            if len(rest) < width:
                raise src.error(lineno, f"rig {rig_id} claims {n_sensors} sensors but the line ends at sensor {k}")
            sensors.append((rest[0], src.ints(lineno, rest[1:2], "SENSOR_ID")[0]))
            has_pose = k > 0 and rest[2] == "1"
            if has_pose:
                src.floats(lineno, rest[3:10], "a sensor pose")
            rest = rest[width + (7 if has_pose else 0):]
        _add(out.rigs, rig_id, _sensor_cameras(sensors, functools.partial(src.error, lineno)), src.path, "rig")


def _txt_frames(src: _Lines, out: _Parsed) -> None:
    out.frames = {}
    for lineno, f in src.data():
        src.need(lineno, f, 10, "a frame line (FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...)")
        frame_id, rig_id, n_data = src.ints(lineno, [f[0], f[1], f[9]], "FRAME_ID RIG_ID NUM_DATA_IDS")
        src.floats(lineno, f[2:9], "RIG_FROM_WORLD")
        if len(f) != 10 + 3 * n_data:
            raise src.error(lineno, f"frame {frame_id} claims {n_data} data ids but has {len(f) - 10} fields for them")
        error = functools.partial(src.error, lineno)
        kinds = [_sensor_type(k, error) for k in f[10::3]]
        ids = src.ints(lineno, f[12::3], "DATA_IDs", high=2**63 - 1)
        src.ints(lineno, f[11::3], "SENSOR_IDs")
        _add(out.frames, frame_id, (rig_id, [i for k, i in zip(kinds, ids) if k == "CAMERA"]), src.path, "frame")


_BINARY = {"cameras": _bin_cameras, "images": _bin_images, "points3D": _bin_points, "rigs": _bin_rigs,
           "frames": _bin_frames}
_TEXT = {"cameras": _txt_cameras, "images": _txt_images, "points3D": _txt_points, "rigs": _txt_rigs,
         "frames": _txt_frames}


def model_format(sparse_dir: Path) -> str:
    """``".bin"`` or ``".txt"``: the files pycolmap reads (binary when all three ``.bin`` files exist)."""
    for ext in (".bin", ".txt"):
        if all((sparse_dir / f"{stem}{ext}").is_file() for stem in MODEL_FILES):
            return ext
    raise InputError(f"{sparse_dir}: the model mixes .bin and .txt files; keep one complete set of cameras, "
                     "images and points3D (`colmap model_converter` converts between them)")


def check_model(sparse_dir: Path) -> None:
    """Walk every file of the model, then its cross-references; raise :class:`InputError` naming the first fault."""
    ext = model_format(sparse_dir)
    parsed = _Parsed()
    # rigs and frames first: pycolmap reads them first, and ``_Parsed`` needs them to know if the model is legacy
    for stem in ("rigs", "cameras", "frames", "images", "points3D"):
        path = sparse_dir / f"{stem}{ext}"
        if not path.is_file():
            continue
        if ext == ".bin":
            cursor = _Cursor(path)
            _BINARY[stem](cursor, parsed)
            cursor.finish()
        else:
            _TEXT[stem](_Lines(path), parsed)
    _check_values(parsed, sparse_dir, ext)
    _check_references(parsed, sparse_dir, ext)


def _finite(values) -> bool:
    return bool(np.isfinite(np.asarray(values, dtype=np.float64)).all())


def _norm(values) -> float:
    """Euclidean norm without overflow (1e200 components square to inf)."""
    v = np.abs(np.asarray(values, dtype=np.float64))
    top = float(v.max()) if v.size else 0.0
    return top * float(np.sqrt(((v / top) ** 2).sum())) if top > 0 else 0.0


def _check_values(parsed: _Parsed, sparse_dir: Path, ext: str) -> None:
    for cam_id, (model, width, height, params) in parsed.cameras.items():
        where = f"{sparse_dir / ('cameras' + ext)}: camera {cam_id}"
        if not (0 < width < 2**31 and 0 < height < 2**31):
            raise InputError(f"{where}: image size {width}x{height} is not a positive size; {_FIX}")
        focal = params[:2] if model == "PINHOLE" else params[:1] if model == "SIMPLE_PINHOLE" else [1.0]
        if not _finite(params) or min(focal) <= 0:
            raise InputError(f"{where}: {model} parameters {list(params)} are not finite positive focal lengths "
                             f"and a finite principal point; {_FIX}")
    for image_id, (_, name, _, qvec, tvec) in parsed.images.items():
        if not (_finite(qvec) and _finite(tvec)) or not 1e-6 < _norm(qvec) < 1e6:
            raise InputError(f"{sparse_dir / ('images' + ext)}: image {image_id} ({name!r}): the pose "
                             f"q={list(qvec)} t={list(tvec)} is not a finite rotation (quaternion of norm near 1) and "
                             f"translation; {_FIX}")
    for point_id, (xyz, _) in parsed.points.items():
        if not _finite(xyz):
            raise InputError(f"{sparse_dir / ('points3D' + ext)}: 3D point {point_id} has non-finite coordinates "
                             f"{list(xyz)}; {_FIX}")


def _check_references(parsed: _Parsed, sparse_dir: Path, ext: str) -> None:
    images = sparse_dir / f"images{ext}"
    names: dict[str, int] = {}
    for image_id, (cam_id, name, _, _, _) in parsed.images.items():
        if cam_id not in parsed.cameras:
            raise InputError(f"{images}: image {image_id} ({name!r}) uses camera {cam_id}, which cameras{ext} "
                             f"does not hold; {_FIX}")
        if not name or name in names:
            raise InputError(f"{images}: image {image_id} has {'an empty' if not name else 'the same'} name "
                             f"{name!r}{f' as image {names[name]}' if name in names else ''}; {_FIX}")
        names[name] = image_id
    for point_id, (_, track) in parsed.points.items():
        for image_id, idx in track:
            if image_id not in parsed.images or idx >= parsed.images[image_id][2]:
                raise InputError(f"{sparse_dir / ('points3D' + ext)}: the track of 3D point {point_id} names "
                                 f"2D point {idx} of image {image_id}, which images{ext} does not hold; {_FIX}")
    if parsed.rigs is None and parsed.frames is None:
        return  # a legacy model: pycolmap makes one rig per camera and one frame per image
    rigs, frames = parsed.rigs or {}, parsed.frames or {}
    in_frames = {i for _, ids in frames.values() for i in ids}
    for frame_id, (rig_id, _) in frames.items():
        if rig_id not in rigs:
            raise InputError(f"{sparse_dir / ('frames' + ext)}: frame {frame_id} uses rig {rig_id}, which "
                             f"rigs{ext} does not hold; {_FIX}")
    for image_id, (_, name, _, _, _) in parsed.images.items():
        if image_id not in in_frames:
            raise InputError(f"{images}: image {image_id} ({name!r}) belongs to no frame of frames{ext}; {_FIX}")
    for rig_id, cameras in rigs.items():
        if not cameras <= parsed.cameras.keys():
            raise InputError(f"{sparse_dir / ('rigs' + ext)}: rig {rig_id} names cameras "
                             f"{sorted(cameras - parsed.cameras.keys())} that cameras{ext} does not hold; {_FIX}")
