"""Loader for PASLCD-layout scene instances (the real dataset and the synthetic suite alike).

::

    <root>/<Scene>/Instance_k/
        images/     reference + inference images (inference names contain "test")
        sparse/0/   COLMAP model with both sets (.bin or .txt)
        gt_mask/    change masks named after the inference images (matched by stem)

A plain COLMAP folder (``images/`` + ``sparse/0``) loads too: all views are reference views.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..errors import ConfigError, InputError, MissingInputError
from .colmap import read_model
from .images import DECODE_ERRORS, IMAGE_EXTENSIONS, load_image, load_mask


def is_inference_name(name: str) -> bool:
    """True for inference images: their file name contains "test" (any case), as in PASLCD."""
    return "test" in Path(name).name.lower()


@dataclass
class View:
    """One posed image.

    Attributes
    ----------
    camera : Camera
        Pose and intrinsics at the loaded (downscaled) size.
    image_path : Path
    mask_path : Path or None
        Ground-truth change mask (inference views only).
    """

    camera: Camera
    image_path: Path
    mask_path: Path | None = None
    _warned: list = field(default_factory=list, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.camera.name

    def image(self) -> np.ndarray:
        """(H, W, 3) float32 in [0, 1] at the camera's size (loaded on each call)."""
        return load_image(self.image_path, self.camera.size)

    def gt_mask(self) -> np.ndarray | None:
        """(H, W) bool at the camera's size (nearest resize), or None without a mask."""
        if self.mask_path is None:
            return None
        native = _image_size(self.mask_path)
        if native != self.camera.size and not self._warned:
            full = _image_size(self.image_path)
            if native != full:  # masks of the image's own size are just downscaled: no surprise
                warnings.warn(
                    f"gt mask {self.mask_path} is {native[0]}x{native[1]} but image {self.image_path.name} "
                    f"is {full[0]}x{full[1]}: resizing the mask with nearest neighbour",
                    stacklevel=2,
                )
            self._warned.append(True)
        return load_mask(self.mask_path, self.camera.size)


@dataclass
class Instance:
    """A change-detection instance.

    Attributes
    ----------
    root : Path
    name : str
        ``"<Scene>/<Instance>"``, e.g. ``"Cantina/Instance_1"``.
    reference, inference : list[View]
        Views sorted by name.
    points : (P, 3) float64
    colors : (P, 3) uint8
        The model's sparse point cloud.
    """

    root: Path
    name: str
    reference: list[View]
    inference: list[View]
    points: np.ndarray
    colors: np.ndarray

    @property
    def scene(self) -> str:
        return self.name.split("/")[0]

    @property
    def cameras(self) -> list[Camera]:
        return [v.camera for v in self.reference + self.inference]


def _positive_number(value) -> bool:
    try:
        return math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
        return False


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file's header, raising :class:`InputError` for an unreadable file."""
    from PIL import Image

    if not path.is_file():
        raise MissingInputError(f"image file not found: {path}")
    try:
        with Image.open(path) as im:
            return im.size
    except DECODE_ERRORS as err:
        raise InputError(f"cannot read image {path}: {err}; re-export it or remove it from the folder") from err


def _find_masks(folder: Path) -> dict[str, Path]:
    """Mask files of ``gt_mask/`` by stem; two files of one stem (``a.png``, ``a.jpg``) are ambiguous."""
    if not folder.is_dir():
        return {}
    found: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTENSIONS or p.name.startswith("."):
            continue
        if p.stem in found:
            raise InputError(f"{folder}: two masks for {p.stem!r}: {found[p.stem].name} and {p.name}; remove one")
        found[p.stem] = p
    return found


def load_instance(path, downscale: float = 1, *, skip_unposed: bool = False) -> Instance:
    """Load one instance folder.

    Parameters
    ----------
    path : str or Path
        The instance folder (holding ``images/`` and ``sparse/0``).
    downscale : float
        Images and cameras are ``downscale`` times smaller (8 gives the paper's 1/8 resolution).
    skip_unposed : bool
        Images in ``images/`` without a pose in the model are skipped with a warning instead of
        raising.

    Raises
    ------
    MissingInputError
        No ``sparse/0`` or ``images/``, or an image of the model is missing on disk.
    InputError
        An image on disk has no pose (unless ``skip_unposed``), the model is damaged or has lens
        distortion, or ``gt_mask/`` holds two masks of one name.
    ConfigError
        ``downscale`` is not a positive finite number.
    """
    root = Path(path)
    if not root.is_dir():
        raise MissingInputError(f"instance folder not found: {root}")
    if not _positive_number(downscale):
        raise ConfigError(f"downscale must be a positive number, got {downscale!r}")
    sparse = root / "sparse" / "0"
    if not sparse.is_dir():
        hint = (
            " (found sparse/ without 0/: move the model into sparse/0)" if (root / "sparse").is_dir() else ""
        )
        raise MissingInputError(
            f"{root}: no COLMAP model folder sparse/0{hint}; run SfM first "
            "(`splatkit register`) or point to a PASLCD instance folder"
        )
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise MissingInputError(f"{root}: no images/ folder; put the photos of the model in {images_dir}")
    model = read_model(sparse)
    posed = {c.name for c in model.cameras}
    for cam in model.cameras:
        if not (images_dir / cam.name).is_file():
            raise MissingInputError(
                f"{root}: image {cam.name!r} is in the COLMAP model but missing on disk "
                f"({images_dir / cam.name}); restore it or register the images again"
            )
    on_disk = sorted(
        p.relative_to(images_dir).as_posix()
        for p in images_dir.rglob("*")
        if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
    )
    unposed = [n for n in on_disk if n not in posed]
    if unposed:
        msg = (
            f"{root}: {len(unposed)} image(s) in images/ have no pose in sparse/0, e.g. {unposed[0]!r}; "
            "register them (`splatkit register`) or remove them"
        )
        if not skip_unposed:
            raise InputError(msg + " (or pass skip_unposed=True)")
        warnings.warn(msg + "; skipping them", stacklevel=2)
    masks = _find_masks(root / "gt_mask")
    reference, inference, missing = [], [], []
    warned: list = []  # shared by the views: a size mismatch is reported once per instance
    for cam in model.cameras:
        cam_s = cam.resized(1 / downscale) if downscale != 1 else cam
        if is_inference_name(cam.name):
            mask = masks.get(Path(cam.name).stem)
            if mask is None:
                missing.append(cam.name)
            inference.append(View(cam_s, images_dir / cam.name, mask, warned))
        else:
            reference.append(View(cam_s, images_dir / cam.name))
    if missing:
        where = "in gt_mask/" if (root / "gt_mask").is_dir() else "(there is no gt_mask/ folder)"
        warnings.warn(
            f"{root}: {len(missing)} of {len(inference)} inference image(s) have no gt mask {where}, "
            f"e.g. {missing[0]!r}; they are loaded without ground truth",
            stacklevel=2,
        )
    name = f"{root.parent.name}/{root.name}" if root.name.lower().startswith("instance") else root.name
    return Instance(root, name, reference, inference, model.points, model.colors)


def iter_instance_dirs(root) -> list[Path]:
    """Instance folders ``<root>/<Scene>/Instance_k`` sorted by scene then instance (or ``root`` itself)."""
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"dataset root not found: {root}")
    if (root / "sparse").is_dir():
        return [root]
    dirs = sorted(
        p for p in root.glob("*/*") if p.is_dir() and (p / "sparse").is_dir() and not p.name.startswith(".")
    )
    if not dirs:
        raise MissingInputError(
            f"{root}: no <Scene>/<Instance>/sparse folders found (expected PASLCD layout)"
        )
    return dirs


def iter_instances(root, downscale: float = 1) -> Iterator[Instance]:
    """Load every instance under a PASLCD-layout root, in order."""
    for d in iter_instance_dirs(root):
        yield load_instance(d, downscale)


def load_registered_instance(path, downscale: float = 1) -> Instance:
    """An instance written by ``splatkit register`` for a dataset with its own mask layout.

    Unregistered images are skipped and gt masks are attached by the caller, so the loader's
    warnings about both are expected here and silenced.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*have no gt mask.*")
        warnings.filterwarnings("ignore", message=".*have no pose in sparse/0.*")
        return load_instance(path, downscale, skip_unposed=True)
