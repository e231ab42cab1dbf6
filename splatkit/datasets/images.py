"""Image and mask I/O: float RGB in [0, 1], boolean masks, atomic PNG writes.

Every reader here applies the same rules, so registration (which stages upright copies through
:func:`upright_rgb8`) and training see the same pixels:

* **EXIF orientation** is honoured: a photo is read as a viewer shows it. The one exception is a read at a
  camera size whose aspect matches the stored pixels and not the rotated ones: that camera was posed on the
  stored pixels (COLMAP ignores the tag), so they are used as stored, with a warning.
* **Modes** are converted explicitly: grey, palette and RGBA become RGB (alpha is dropped, the colours are
  used as stored), 16-bit and 32-bit integer images are scaled by 65535, float images are clipped to [0, 1].
* **HEIC / HEIF** photos are read through pillow-heif when it is installed.
* **Large JPEGs** read at a camera size are decoded at the smallest power-of-two reduction not below that size
  (``Image.draft``), so a 48 MP photo read at 1/8 never exists at full size in memory.
"""

from __future__ import annotations

import math
import struct
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from ..errors import InputError, MissingInputError
from ..io import atomic_output

#: HEIC / HEIF photos (iPhones), read through pillow-heif.
HEIF_EXTENSIONS = (".heic", ".heif")
#: Extensions treated as images when listing a folder.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", *HEIF_EXTENSIONS)
#: What Pillow raises for a damaged or hostile file: its plugins raise SyntaxError and ValueError
#: besides OSError, struct.error from a damaged EXIF block, and DecompressionBombError for a header
#: claiming a huge size.
DECODE_ERRORS = (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError, struct.error,
                 Image.DecompressionBombError)
#: Modes holding more than 8 bits of integer grey: scaled by this, not clipped at 255.
_WIDE_INT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
_WIDE_INT_SCALE = 65535.0
#: EXIF orientations that swap width and height (rotations by 90 degrees, with or without a mirror).
_SWAPS_AXES = (5, 6, 7, 8)
#: The EXIF tag of the orientation.
ORIENTATION_TAG = 0x0112
_HEIF_REGISTERED = False


def _require_heif(path: Path) -> None:
    """Register pillow-heif's opener for a HEIC / HEIF file, or say how to install it."""
    global _HEIF_REGISTERED
    if _HEIF_REGISTERED:
        return
    try:
        import pillow_heif
    except ImportError as err:
        raise InputError(
            f"{path} is a HEIC/HEIF photo, which needs the pillow-heif plugin: pip install pillow-heif "
            "(or convert the photos to JPEG)") from err
    pillow_heif.register_heif_opener()
    _HEIF_REGISTERED = True


def _looks_like_heif(path: Path) -> bool:
    """True for an ISO media file (``ftyp`` box at byte 4), whatever its name: a HEIC saved as ``.jpg``."""
    try:
        with open(path, "rb") as f:
            return f.read(12)[4:8] == b"ftyp"
    except OSError:
        return False


def _decode_error(path: Path, err: Exception) -> InputError:
    hint = " (it is a HEIC/HEIF file: pip install pillow-heif)" if not _HEIF_REGISTERED and _looks_like_heif(
        path) else ""
    return InputError(f"cannot read image {path}: {err}{hint}; re-export it or remove it from the folder")


def _orientation(img: Image.Image) -> int:
    """The EXIF orientation (1 = as stored; 2..8 = mirrored and / or rotated), 1 where absent or invalid."""
    value = img.getexif().get(ORIENTATION_TAG, 1)
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def _posed_on_stored_pixels(stored: tuple[int, int], size: tuple[int, int] | None, orientation: int) -> bool:
    """True where a camera of ``size`` matches the stored pixels of a rotated photo better than the upright ones.

    COLMAP ignores the orientation tag, so a model made by it from rotated photos is posed on the stored
    pixels; only a rotation by 90 degrees shows in the size (a 180-degree turn cannot be told apart).
    """
    if size is None or orientation not in _SWAPS_AXES or min(*stored, *size) <= 0:
        return False
    aspect = math.log(size[0] / size[1])
    return abs(aspect - math.log(stored[0] / stored[1])) < abs(aspect - math.log(stored[1] / stored[0]))


def _readable(path) -> Path:
    """``path`` as a Path once it exists and, for HEIC, once its reader is installed."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"image file not found: {path}")
    if path.suffix.lower() in HEIF_EXTENSIONS:
        _require_heif(path)
    return path


def _open(path, size: tuple[int, int] | None = None, draft: bool = False) -> Image.Image:
    """Decode ``path`` upright (see the module notes), at no less than ``size`` for a JPEG with ``draft``."""
    path = _readable(path)
    try:
        img = Image.open(path)
        orientation = _orientation(img)
        upright = orientation != 1 and not _posed_on_stored_pixels(img.size, size, orientation)
        if draft and size is not None and img.format == "JPEG":
            swap = upright and orientation in _SWAPS_AXES
            img.draft(None, (int(size[1]), int(size[0])) if swap else (int(size[0]), int(size[1])))
        img.load()
        if orientation != 1 and not upright:
            warnings.warn(f"{path} has EXIF orientation {orientation} but its camera is posed on the pixels as "
                          "stored (as COLMAP reads them): the orientation is ignored", stacklevel=3)
        return ImageOps.exif_transpose(img) if upright else img
    except DECODE_ERRORS as err:
        raise _decode_error(path, err) from err


def photo_header(path) -> tuple[str | None, str, int]:
    """(format, mode, EXIF orientation) of an image from its header, without decoding the pixels.

    Raises
    ------
    MissingInputError
        No such file.
    InputError
        The header cannot be read, or the file is HEIC without pillow-heif.
    """
    path = _readable(path)
    try:
        with Image.open(path) as img:
            return img.format, img.mode, _orientation(img)
    except DECODE_ERRORS as err:
        raise _decode_error(path, err) from err


def upright_size(path) -> tuple[int, int]:
    """(width, height) of a photo as shown (EXIF orientation applied), decoding it fully to check it.

    Raises
    ------
    MissingInputError
        No such file.
    InputError
        The file cannot be decoded, or is HEIC without pillow-heif.
    """
    with _open(path) as img:
        return img.size


def _float_channels(img: Image.Image) -> Image.Image | None:
    """A mode ``F`` image in [0, 1] for wide integer and float images (None for 8-bit modes)."""
    if img.mode in _WIDE_INT_MODES:
        return Image.fromarray(np.asarray(img, dtype=np.float32) / np.float32(_WIDE_INT_SCALE), "F")
    if img.mode == "F":
        return Image.fromarray(np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0),
                               "F")
    return None


def upright_rgb8(img: Image.Image) -> Image.Image:
    """8-bit RGB of a decoded image of any mode, by the module's rules (alpha dropped, 16 bits scaled)."""
    wide = _float_channels(img)
    if wide is None:
        return img if img.mode == "RGB" else img.convert("RGB")
    grey = Image.fromarray(to_uint8(np.asarray(wide)), "L")
    return Image.merge("RGB", (grey, grey, grey))


def _resize_filter(width: int, target: int) -> Image.Resampling:
    return Image.Resampling.BOX if width >= target else Image.Resampling.BICUBIC


def load_image(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as RGB (upright, any mode; see the module notes).

    Parameters
    ----------
    path : str or Path
    size : (width, height), optional
        Resize to this size with an antialiased (area-like) filter; a large JPEG is decoded directly
        at a reduced size first.

    Returns
    -------
    (H, W, 3) float32 in [0, 1].

    Raises
    ------
    MissingInputError
        No such file.
    InputError
        The file cannot be decoded, or is HEIC without pillow-heif.
    """
    img = _open(path, size, draft=True)
    wide = _float_channels(img)
    if wide is not None:  # resized in float so 16-bit precision survives
        if size is not None and tuple(wide.size) != tuple(size):
            wide = wide.resize((int(size[0]), int(size[1])), _resize_filter(wide.width, size[0]))
        grey = np.clip(np.asarray(wide, dtype=np.float32), 0.0, 1.0)
        return np.repeat(grey[:, :, None], 3, axis=2)
    rgb = upright_rgb8(img)
    if size is not None and tuple(rgb.size) != tuple(size):
        rgb = rgb.resize((int(size[0]), int(size[1])), _resize_filter(rgb.width, size[0]))
    return np.asarray(rgb, dtype=np.float32) / 255.0


def load_mask(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a change mask (any pixel value > 127 in the first channel is change), upright like its image.

    Parameters
    ----------
    path : str or Path
    size : (width, height), optional
        Resize with nearest-neighbour sampling.

    Returns
    -------
    (H, W) bool
    """
    img = _open(path, size).convert("L")
    if size is not None:
        img = _resize_nearest(img, size)
    return np.asarray(img) > 127


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (H, W) bool mask at ``size`` (width, height), sampled as :func:`load_mask` resizes (nearest)."""
    if mask.shape[::-1] == tuple(size):
        return mask
    return np.asarray(_resize_nearest(Image.fromarray(mask.astype(np.uint8) * 255), size)) > 127


def _resize_nearest(img: Image.Image, size: tuple[int, int]) -> Image.Image:
    if tuple(img.size) == tuple(size):
        return img
    return img.resize((int(size[0]), int(size[1])), Image.Resampling.NEAREST)


def _atomic_save(path, img: Image.Image) -> None:
    path = Path(path)
    with atomic_output(path, keep_suffix=True) as tmp:
        img.save(tmp, format=None if path.suffix else "PNG")


def to_uint8(array: np.ndarray) -> np.ndarray:
    """Float [0, 1] (or uint8) image -> uint8, rounding to nearest."""
    a = np.asarray(array)
    if a.dtype == np.uint8:
        return a
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)


def save_image(path, array: np.ndarray) -> None:
    """Write an (H, W, 3) float [0, 1] or uint8 image atomically (format from the extension).

    Raises
    ------
    InputError
        The file cannot be written (a full disk, no permission); the previous file is kept.
    """
    a = to_uint8(array)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"save_image {path}: expected (H, W, 3), got {a.shape}")
    _atomic_save(path, Image.fromarray(a))


def save_mask(path, mask: np.ndarray) -> None:
    """Write an (H, W) bool mask as a 0/255 8-bit PNG, atomically.

    Raises
    ------
    InputError
        The file cannot be written (a full disk, no permission); the previous file is kept.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"save_mask {path}: expected (H, W), got {m.shape}")
    _atomic_save(path, Image.fromarray(np.where(m > 0, 255, 0).astype(np.uint8)))
