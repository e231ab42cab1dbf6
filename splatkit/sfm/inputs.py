"""Input folders: listing, decoding checks, camera-size checks and instance file names."""

from __future__ import annotations

import re
from pathlib import Path

from ..datasets.images import DECODE_ERRORS, IMAGE_EXTENSIONS
from ..errors import InputError, MissingInputError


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
    """(width, height) of each image; raises naming every file that cannot be decoded."""
    from PIL import Image

    sizes, bad = {}, []
    for p in paths:
        try:
            with Image.open(p) as im:
                im.load()  # decode fully: a truncated file opens fine but fails here
                sizes[p] = im.size
        except DECODE_ERRORS as err:
            bad.append(f"{p.name} ({err})")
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
        name, k = f"{stem}{path.suffix}", 2
        while name.lower() in taken:
            name, k = f"{stem}_{k}{path.suffix}", k + 1
        taken.add(name.lower())
        out[path] = name

    for p in ref_paths:
        claim(p, re.sub("test", "tst", p.stem, flags=re.IGNORECASE))
    for p in inf_paths:
        claim(p, p.stem if "test" in p.stem.lower() else f"test_{p.stem}")
    return out
