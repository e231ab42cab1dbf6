"""ChangeSim (IROS 2021): simulated industrial indoor scenes with change segmentation, as change detection.

Layout of the release (``SAMMiCA/ChangeSim``: ``script/README.md``, ``script/dataloader.py``,
``script/visualization.py``, ``data.md``; older folder names ``Localization`` / ``Mapping`` are accepted
for ``Query`` / ``Reference``)::

    <root>/Query/Query_Seq_Test/<Warehouse_k>/Seq_<j>/    a query (post-change) sequence
        rgb/<i>.png                    640x480 query image
        depth/<i>.png
        semantic_segmentation/<i>.png
        change_segmentation/<i>.png    colour-coded change class (black = static, else a change class:
                                       new (81,38,0), missing (41,36,132), rotated (25,48,16), replaced (131,192,13))
        pose/<i>.txt                   one line ``tx ty tz qx qy qz qw``
        t0/rgb/<i>.png                 the reference (pre-change) frame paired with query frame i
        t0/depth/<i>.png
        t0/idx/<i>.txt                 index of that frame in the reference sequence
    <root>/Reference/Ref_Seq_Test/<Warehouse_k>/Seq_<j>/raw/poses.g2o   reference trajectory

Intrinsics (``data.md``): fx = fy = 320, cx = 320, cy = 240 at 640x480 (90 degree field of view).

For MV-3DCD the reference scene is the set of distinct ``t0`` frames (optionally with more frames of
the reference sequence, ``reference_dir``) and the inference scene the query frames, evaluated on
``change_segmentation`` binarised (any change class = change) with the ChangeSim protocol's two
scores, mIoU of the Change and of the Static class (:func:`change_static_scores`). Poses come from
``splatkit register`` (the pipeline also needs the SfM points): :func:`stage_sequence` writes the
images under instance names, then ``splatkit register ... --out <seq>/registered``;
:func:`load_changesim_instance` loads it with the masks attached. The raw poses are read too
(:func:`read_pose`, :func:`pose_to_camera` in ``data.md``'s NED convention) for checks and plots.
"""

from __future__ import annotations

import shutil
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from ..cameras import Camera, quaternion_to_rotation, rotation_to_quaternion
from .images import IMAGE_EXTENSIONS, save_image
from .madreal import write_renamed_instance
from .paslcd import Instance, View, load_registered_instance

#: Pinhole intrinsics of the ChangeSim cameras (data.md).
INTRINSICS = {"fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
#: Colours of the change classes in ``change_segmentation`` (``script/utils/idx2color.txt`` rows 0-4).
CHANGE_CLASSES = {"static": (0, 0, 0), "new": (81, 38, 0), "missing": (41, 36, 132), "rotated": (25, 48, 16),
                  "replaced": (131, 192, 13)}
REGISTERED = "registered"
_QUERY_PARENTS = ("Query", "Localization")

# Body (NED: x forward, y right, z down) -> camera (x right, y down, z forward): columns are the camera
# axes in body coordinates.
_BODY_FROM_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Frame:
    """One query frame and its paired reference frame.

    Attributes
    ----------
    stem : str
        Frame id (file stem, e.g. ``"12"``).
    rgb, change_segmentation : Path
    ref_rgb : Path or None
        ``t0/rgb/<stem>.png``.
    ref_index : str or None
        ``t0/idx/<stem>.txt`` (the reference frame's index), or the stem when absent.
    pose : (7,) float or None
        ``tx ty tz qx qy qz qw`` from ``pose/<stem>.txt``.
    """

    stem: str
    rgb: Path
    change_segmentation: Path
    ref_rgb: Path | None = None
    ref_index: str | None = None
    pose: np.ndarray | None = field(default=None, compare=False)


@dataclass
class Sequence:
    """A ChangeSim query sequence.

    Attributes
    ----------
    root : Path
        The ``Seq_<j>`` folder.
    name : str
        ``"<Warehouse>/<Seq>"``.
    frames : list[Frame]
    """

    root: Path
    name: str
    frames: list[Frame]


def read_pose(path) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` (first line of a pose file) as a (7,) float array."""
    values = Path(path).read_text().split()
    if len(values) < 7:
        raise ValueError(f"{path}: a ChangeSim pose needs 7 numbers (tx ty tz qx qy qz qw), got {len(values)}")
    return np.array([float(v) for v in values[:7]])


def pose_to_camera(pose, *, name: str = "", intrinsics: dict | None = None) -> Camera:
    """A :class:`Camera` from a ChangeSim pose, in ``data.md``'s convention.

    The position is the optical centre in the world frame, the quaternion (x, y, z, w) the body
    orientation with body axes NED (x forward, y right, z down).
    """
    k: dict[str, Any] = intrinsics or INTRINSICS
    t, q = np.asarray(pose[:3], float), np.asarray(pose[3:7], float)
    R_wb = quaternion_to_rotation([q[3], q[0], q[1], q[2]])
    R_wc = R_wb @ _BODY_FROM_CAM
    R = R_wc.T
    return Camera(k["fx"], k["fy"], k["cx"], k["cy"], k["width"], k["height"], R, -R @ t, name)


def camera_to_pose(camera: Camera) -> np.ndarray:
    """Inverse of :func:`pose_to_camera`: ``tx ty tz qx qy qz qw``."""
    R_wb = camera.R.T @ _BODY_FROM_CAM.T
    w, x, y, z = rotation_to_quaternion(R_wb)
    return np.r_[camera.center, x, y, z, w]


def change_mask(path) -> np.ndarray:
    """(H, W) bool: pixels of any change class (non-black) in a ``change_segmentation`` image."""
    from PIL import Image

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    return cast(np.ndarray, rgb.any(axis=-1))


class ChangeSimView(View):
    """A query view whose ground truth is a colour-coded ``change_segmentation`` image."""

    def gt_mask(self) -> np.ndarray | None:
        if self.mask_path is None:
            return None
        from PIL import Image

        mask = change_mask(self.mask_path)
        if mask.shape[::-1] != tuple(self.camera.size):
            mask = np.asarray(Image.fromarray(mask).resize(self.camera.size, Image.Resampling.NEAREST))
        return mask


def iter_sequences(root, split: str = "test") -> list[Path]:
    """Query sequence folders (``Seq_*`` holding ``rgb/``) of a ChangeSim root, or ``root`` itself."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ChangeSim root not found: {root}")
    if (root / "rgb").is_dir():
        return [root]
    split_dir = f"Query_Seq_{split.capitalize()}"
    found: set[Path] = set()
    for pattern in (f"{split_dir}/*/*", *(f"{p}/{split_dir}/*/*" for p in _QUERY_PARENTS)):
        found.update(p for p in root.glob(pattern) if (p / "rgb").is_dir())
    if not found:
        raise FileNotFoundError(f"{root}: no {split_dir}/<Warehouse>/<Seq>/rgb folders (expected the ChangeSim layout "
                                f"Query/{split_dir}/Warehouse_k/Seq_j/rgb)")
    return sorted(found, key=lambda p: (p.parent.name, p.name, str(p)))


def _stem_key(stem: str):
    return (0, int(stem), "") if stem.isdigit() else (1, 0, stem)


def load_sequence(seq_dir, *, stride: int = 1, max_frames: int | None = None) -> Sequence:
    """List the frames of a query sequence (every ``stride``-th, at most ``max_frames``).

    Frames without a ``change_segmentation`` image are skipped with a warning.
    """
    seq = Path(seq_dir)
    rgb_dir = seq / "rgb"
    if not rgb_dir.is_dir():
        raise FileNotFoundError(f"{seq}: no rgb/ folder (expected a ChangeSim query sequence Seq_<j>)")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    images = sorted((p for p in rgb_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS),
                    key=lambda p: _stem_key(p.stem))[::stride]
    frames, missing = [], []
    for p in images:
        seg = seq / "change_segmentation" / p.name
        if not seg.is_file():
            missing.append(p.name)
            continue
        ref = seq / "t0" / "rgb" / p.name
        idx_file = seq / "t0" / "idx" / f"{p.stem}.txt"
        ref_index = idx_file.read_text().split()[0] if idx_file.is_file() else p.stem
        pose_file = seq / "pose" / f"{p.stem}.txt"
        frames.append(Frame(p.stem, p, seg, ref if ref.is_file() else None, ref_index,
                            read_pose(pose_file) if pose_file.is_file() else None))
        if max_frames is not None and len(frames) >= max_frames:
            break
    if missing:
        warnings.warn(f"{seq}: {len(missing)} frame(s) without change_segmentation skipped, e.g. {missing[0]}",
                      stacklevel=2)
    if not frames:
        raise FileNotFoundError(f"{seq}: no frame with both rgb/ and change_segmentation/")
    return Sequence(seq, f"{seq.parent.name}/{seq.name}", frames)


def query_name(frame: Frame) -> str:
    """Instance name of a query frame (contains "test": an inference view)."""
    return f"test_{frame.stem}{frame.rgb.suffix}"


def reference_names(seq: Sequence, reference_dir=None) -> dict[str, Path]:
    """Instance name -> file of the reference views: distinct ``t0`` frames, plus ``reference_dir`` images."""
    out: dict[str, Path] = {}
    for f in seq.frames:
        if f.ref_rgb is not None:
            out.setdefault(f"ref_{f.ref_index}{f.ref_rgb.suffix}", f.ref_rgb)
    if reference_dir is not None:
        for p in sorted(Path(reference_dir).iterdir()):
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                out[f"extra_{p.stem}{p.suffix}"] = p
    if not out:
        raise FileNotFoundError(f"{seq.root}: no reference frames (t0/rgb is empty and no reference_dir given)")
    return out


def stage_sequence(seq: Sequence, out, *, reference_dir=None) -> Path:
    """Copy a sequence's reference and query images into ``out/reference`` and ``out/inference``."""
    out = Path(out)
    (out / "reference").mkdir(parents=True, exist_ok=True)
    (out / "inference").mkdir(parents=True, exist_ok=True)
    for name, path in reference_names(seq, reference_dir).items():
        shutil.copy2(path, out / "reference" / name)
    for f in seq.frames:
        shutil.copy2(f.rgb, out / "inference" / query_name(f))
    return out


def register_command(stage, registered) -> str:
    """The ``splatkit register`` call posing a staged sequence (sequential matching: a video)."""
    return (f"splatkit register --ref-images {Path(stage) / 'reference'} --inf-images {Path(stage) / 'inference'} "
            f"--out {registered} --matcher sequential --camera-model PINHOLE --keep-size")


def load_changesim_instance(seq_dir, registered_dir=None, *, stride: int = 1, max_frames: int | None = None,
                            downscale: float = 1) -> Instance:
    """Load a query sequence as an :class:`Instance` (t0 frames reference, query frames inference, GT masks).

    Parameters
    ----------
    seq_dir : path
        ``.../Query_Seq_Test/<Warehouse>/Seq_<j>``.
    registered_dir : path, optional
        Its registered instance (default ``<seq_dir>/registered``), made by :func:`stage_sequence` and
        :func:`register_command`.
    stride, max_frames : int
        The frame selection that was staged.

    Raises
    ------
    FileNotFoundError
        No registered instance (the message gives the commands).
    """
    seq = load_sequence(seq_dir, stride=stride, max_frames=max_frames)
    registered = Path(registered_dir) if registered_dir is not None else seq.root / REGISTERED
    if not (registered / "sparse" / "0").is_dir():
        stage = seq.root / "staged"
        raise FileNotFoundError(
            f"{registered}: no registered instance. Pose the sequence first:\n"
            f"  python -c \"from splatkit.datasets.changesim import load_sequence, stage_sequence; "
            f"stage_sequence(load_sequence('{seq.root}', stride={stride}), '{stage}')\"\n"
            f"  {register_command(stage, registered)}")
    inst = load_registered_instance(registered, downscale)
    masks = {query_name(f): f.change_segmentation for f in seq.frames}
    inference: list[View] = [ChangeSimView(v.camera, v.image_path, masks.get(v.name)) for v in inst.inference]
    unmatched = [v.name for v in inference if v.mask_path is None]
    if unmatched:
        warnings.warn(f"{registered}: {len(unmatched)} query view(s) are not frames of {seq.name} with the given "
                      f"stride / max_frames, e.g. {unmatched[0]!r}; they have no ground truth", stacklevel=2)
    return replace(inst, name=f"ChangeSim/{seq.name}", inference=inference)


# ---------------------------------------------------------------------------------------------- metrics
def change_static_scores(preds: dict[str, np.ndarray], gts: dict[str, np.ndarray]) -> dict[str, float]:
    """ChangeSim's binary protocol: mean over images of the IoU of the Change and of the Static class."""
    from splatkit.eval import confusion

    change, static = [], []
    for name, gt in gts.items():
        c = confusion(preds[name], gt)
        c_union = c["tp"] + c["fp"] + c["fn"]
        change.append(c["tp"] / c_union if c_union else 1.0)
        s_union = c["tn"] + c["fp"] + c["fn"]
        static.append(c["tn"] / s_union if s_union else 1.0)
    return {"n_images": len(gts), "change_iou": float(np.mean(change)), "static_iou": float(np.mean(static))}


# ---------------------------------------------------------------------------------------------- example data
def write_example_sequence(instance: Instance, root, warehouse: str = "Warehouse_6", seq: str = "Seq_0") -> Path:
    """Write a PASLCD-layout instance as a ChangeSim query sequence with a ready registered instance.

    Inference views become the query frames (``rgb/``, ``change_segmentation/`` coloured as class
    "new", ``pose/``), each paired in ``t0/`` with the reference view nearest to it; the other reference
    views go to ``<root>/Reference/Ref_Seq_Test/<warehouse>/<seq>/rgb``. The registered instance holds the
    known poses as if staged with ``reference_dir`` = that folder (reference names ``extra_<k>``).
    Returns the query sequence folder.
    """
    base = Path(root) / "Query" / "Query_Seq_Test" / warehouse / seq
    ref_dir = Path(root) / "Reference" / "Ref_Seq_Test" / warehouse / seq / "rgb"
    centres = np.stack([v.camera.center for v in instance.reference])
    names: dict[str, str] = {}
    for k, v in enumerate(instance.reference):
        dest = ref_dir / f"{k}.png"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(v.image_path, dest)
        names[v.name] = f"extra_{k}.png"
    for i, v in enumerate(instance.inference):
        stem = str(i)
        for sub in ("rgb", "change_segmentation", "pose", "t0/rgb", "t0/idx"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy2(v.image_path, base / "rgb" / f"{stem}.png")
        gt = v.gt_mask()
        seg = np.zeros(gt.shape + (3,), np.uint8) if gt is not None else None
        if seg is not None:
            seg[gt] = CHANGE_CLASSES["new"]
            save_image(base / "change_segmentation" / f"{stem}.png", seg)
        (base / "pose" / f"{stem}.txt").write_text(" ".join(f"{x:.9g}" for x in camera_to_pose(v.camera)) + "\n")
        j = int(np.argmin(np.linalg.norm(centres - v.camera.center, axis=1)))
        shutil.copy2(instance.reference[j].image_path, base / "t0" / "rgb" / f"{stem}.png")
        (base / "t0" / "idx" / f"{stem}.txt").write_text(f"{j}\n")
        names[v.name] = f"test_{stem}.png"
    write_renamed_instance(instance, base / REGISTERED, names)
    return base


__all__ = [
    "CHANGE_CLASSES", "ChangeSimView", "Frame", "INTRINSICS", "REGISTERED", "Sequence", "camera_to_pose",
    "change_mask", "change_static_scores", "iter_sequences", "load_changesim_instance", "load_sequence",
    "pose_to_camera", "query_name", "read_pose", "reference_names", "register_command", "stage_sequence",
    "write_example_sequence",
]
