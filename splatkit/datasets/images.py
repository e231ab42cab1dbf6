"""Image and mask I/O: float RGB in [0, 1], boolean masks, atomic PNG writes."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..errors import InputError, MissingInputError

#: Extensions treated as images when listing a folder.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: What Pillow raises for a damaged or hostile file: its plugins raise SyntaxError and ValueError
#: besides OSError, and DecompressionBombError for a header claiming a huge size.
DECODE_ERRORS = (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError, Image.DecompressionBombError)


def _open(path) -> Image.Image:
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"image file not found: {path}")
    try:
        img = Image.open(path)
        img.load()
    except DECODE_ERRORS as err:
        raise InputError(f"cannot read image {path}: {err}; re-export it or remove it from the folder") from err
    return img


def load_image(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as RGB.

    Parameters
    ----------
    path : str or Path
    size : (width, height), optional
        Resize to this size with an antialiased (area-like) filter.

    Returns
    -------
    (H, W, 3) float32 in [0, 1].
    """
    img = _open(path).convert("RGB")
    if size is not None and tuple(img.size) != tuple(size):
        img = img.resize(
            (int(size[0]), int(size[1])),
            Image.Resampling.BOX if img.width >= size[0] else Image.Resampling.BICUBIC,
        )
    return np.asarray(img, dtype=np.float32) / 255.0


def load_mask(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a change mask (any pixel value > 127 in the first channel is change).

    Parameters
    ----------
    path : str or Path
    size : (width, height), optional
        Resize with nearest-neighbour sampling.

    Returns
    -------
    (H, W) bool
    """
    img = _open(path)
    img = img.convert("L")
    if size is not None and tuple(img.size) != tuple(size):
        img = img.resize((int(size[0]), int(size[1])), Image.Resampling.NEAREST)
    return np.asarray(img) > 127


def _atomic_save(path, img: Image.Image) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix or ".png", dir=path.parent)
    os.close(fd)
    try:
        img.save(tmp, format=None if path.suffix else "PNG")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def to_uint8(array: np.ndarray) -> np.ndarray:
    """Float [0, 1] (or uint8) image -> uint8, rounding to nearest."""
    a = np.asarray(array)
    if a.dtype == np.uint8:
        return a
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)


def save_image(path, array: np.ndarray) -> None:
    """Write an (H, W, 3) float [0, 1] or uint8 image atomically (format from the extension)."""
    a = to_uint8(array)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"save_image {path}: expected (H, W, 3), got {a.shape}")
    _atomic_save(path, Image.fromarray(a))


def save_mask(path, mask: np.ndarray) -> None:
    """Write an (H, W) bool mask as a 0/255 8-bit PNG, atomically."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"save_mask {path}: expected (H, W), got {m.shape}")
    _atomic_save(path, Image.fromarray(np.where(m > 0, 255, 0).astype(np.uint8)))
