"""Input folders: listing, decoding checks, camera-size checks, instance file names and staged copies.

Registration runs on staged copies of the photos (:func:`stage_photo`) that are upright and 8-bit RGB,
because COLMAP ignores the EXIF orientation and cannot read HEIC: the poses, the undistorted images of the
instance and the training then all see the photo as a viewer shows it.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from PIL import Image

from ..datasets.images import (
    DECODE_ERRORS,
    HEIF_EXTENSIONS,
    IMAGE_EXTENSIONS,
    ORIENTATION_TAG,
    _open,
    photo_header,
    upright_rgb8,
    upright_size,
)
from ..errors import InputError, MissingInputError
from ..io import atomic_output

#: Pillow's save options per staged format: JPEG keeps full chroma at high quality (the photo was lossy
#: already), WebP is re-encoded losslessly.
_SAVE_OPTIONS: dict[str, dict[str, object]] = {"JPEG": {"quality": 95, "subsampling": 0}, "WEBP": {"lossless": True}}
#: Formats that keep EXIF on save (focal length and camera model help COLMAP and the camera grouping).
_EXIF_FORMATS = ("JPEG", "PNG", "WEBP")


def _list_images(folder, which: str) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError(f"{which} image folder not found: {folder}")
    paths = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
    )
    need = 2 if which == "reference" else 1
    if len(paths) < need:
        raise InputError(
            f"{which} folder {folder} has {len(paths)} image(s) ({', '.join(IMAGE_EXTENSIONS)}); "
            f"SfM needs at least {need} {'(20+ overlapping views recommended)' if need > 1 else ''}"
        )
    return paths


def _image_sizes(paths: list[Path], which: str) -> dict[Path, tuple[int, int]]:
    """Upright (width, height) of each image; raises naming every file that cannot be decoded."""
    sizes, bad = {}, []
    for p in paths:
        try:
            sizes[p] = upright_size(p)  # decodes fully: a truncated file opens fine but fails here
        except InputError as err:
            if p.suffix.lower() in HEIF_EXTENSIONS and not isinstance(err.__cause__, DECODE_ERRORS):
                raise  # pillow-heif is missing: one message for the whole folder
            bad.append(f"{p.name} ({err.__cause__ or err})")
    if bad:
        raise InputError(
            f"{len(bad)} {which} image(s) in {paths[0].parent} cannot be read: {'; '.join(bad[:5])}"
            f"{' ...' if len(bad) > 5 else ''}. Remove or re-export them and run again."
        )
    return sizes


def _check_single_camera(sizes: dict[Path, tuple[int, int]], which: str) -> None:
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        examples = ", ".join(
            f"{next(p.name for p, s in sizes.items() if s == d)}: {d[0]}x{d[1]}" for d in distinct[:3]
        )
        raise InputError(
            f"--single-camera needs one image size per set, but the {which} images have "
            f"{len(distinct)} sizes ({examples}); drop --single-camera (one camera per image) "
            "or resize the images"
        )


def instance_names(ref_paths: list[Path], inf_paths: list[Path]) -> dict[Path, str]:
    """Instance file name of every input image.

    Reference names must not contain ``test`` (PASLCD marks inference images that way), so each
    ``test`` is replaced by ``tst`` (``test_view.jpg`` -> ``tst_view.jpg``); inference stems
    without ``test`` get a ``test_`` prefix (``IMG_1.jpg`` -> ``test_IMG_1.jpg``). Clashes get
    ``_2``, ``_3`` ... suffixes.
    """
    out: dict[Path, str] = {}
    taken: set[str] = set()

    def claim(path: Path, stem: str) -> None:
        suffix = staged_suffix(path)
        name, k = f"{stem}{suffix}", 2
        while name.lower() in taken:
            name, k = f"{stem}_{k}{suffix}", k + 1
        taken.add(name.lower())
        out[path] = name

    for p in ref_paths:
        claim(p, re.sub("test", "tst", p.stem, flags=re.IGNORECASE))
    for p in inf_paths:
        claim(p, p.stem if "test" in p.stem.lower() else f"test_{p.stem}")
    return out


def staged_suffix(path: Path) -> str:
    """Suffix of a photo's staged copy: ``.jpg`` for HEIC / HEIF (which COLMAP cannot read), else its own."""
    return ".jpg" if path.suffix.lower() in HEIF_EXTENSIONS else path.suffix


def stage_photo(src, dest) -> Path:
    """Write the copy of photo ``src`` that registration reads: upright (EXIF orientation applied), 8-bit RGB.

    A photo that is already upright 8-bit RGB in the format of ``dest``'s suffix is copied unchanged;
    any other (rotated, HEIC, 16-bit, grey, palette, RGBA ...) is converted by the image reader's rules
    (:mod:`splatkit.datasets.images`) and saved in that format, keeping its EXIF without the orientation.

    Parameters
    ----------
    src : path
        The photo.
    dest : path
        The staged file; its suffix (see :func:`staged_suffix`) picks the format.

    Returns
    -------
    Path
        ``dest``.

    Raises
    ------
    InputError
        ``src`` cannot be decoded (or is HEIC without pillow-heif), or ``dest`` cannot be written.
    """
    src, dest = Path(src), Path(dest)
    fmt, mode, orientation = photo_header(src)
    out_fmt = Image.registered_extensions().get(dest.suffix.lower(), fmt or "PNG")
    if mode == "RGB" and orientation == 1 and fmt == out_fmt:
        with atomic_output(dest) as tmp:
            shutil.copyfile(src, tmp)
        return dest
    img = _open(src)  # decoded upright; a turned image's EXIF has lost its orientation tag
    options: dict[str, object] = dict(_SAVE_OPTIONS.get(out_fmt, {}))
    exif = img.getexif() if out_fmt in _EXIF_FORMATS else None
    if exif:
        exif.pop(ORIENTATION_TAG, None)
        options["exif"] = exif.tobytes()
    with atomic_output(dest, keep_suffix=True) as tmp:
        upright_rgb8(img).save(tmp, format=out_fmt, **options)
    return dest
