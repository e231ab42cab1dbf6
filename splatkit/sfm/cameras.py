"""Which photos share one camera model during registration.

Photos taken with one camera at one size share their intrinsics, and sharing them is what makes
undistortion give every such photo the same size (one camera per photo undistorts each to its own
crop, which the change pipeline cannot batch). ``"auto"`` groups a capture's photos by
(size, EXIF make, model, focal length); photos without EXIF are grouped by size alone.
"""

from __future__ import annotations

from pathlib import Path

from splatkit.errors import InputError

#: EXIF tags: Make, Model (IFD0) and FocalLength (Exif IFD).
_MAKE, _MODEL, _EXIF_IFD, _FOCAL = 0x010F, 0x0110, 0x8769, 0x920A


def exif_camera(path: Path) -> tuple[str, str, str]:
    """(make, model, focal length) from a photo's EXIF, empty strings where a tag is absent."""
    from PIL import Image

    with Image.open(path) as im:
        exif = im.getexif()
        focal = exif.get_ifd(_EXIF_IFD).get(_FOCAL, "") if exif else ""
        return (str(exif.get(_MAKE, "")).strip(), str(exif.get(_MODEL, "")).strip(), str(focal))


def camera_groups(sizes: dict[Path, tuple[int, int]], sharing: str, which: str) -> list[list[Path]]:
    """Photos of one capture grouped by the camera model they share, in input order.

    Parameters
    ----------
    sizes : dict[Path, (int, int)]
        (width, height) of each photo, in input order.
    sharing : {"auto", "single", "per_image"}
        See :class:`splatkit.change.RegistrationConfig`.
    which : str
        ``"reference"`` or ``"inference"``, for messages.

    Returns
    -------
    list of list of Path
        One list per camera model.

    Raises
    ------
    InputError
        ``sharing="single"`` with photos of several sizes.
    """
    paths = list(sizes)
    if sharing == "per_image":
        return [[p] for p in paths]
    if sharing == "single":
        distinct = sorted(set(sizes.values()))
        if len(distinct) > 1:
            examples = ", ".join(f"{next(p.name for p, s in sizes.items() if s == d)}: {d[0]}x{d[1]}"
                                 for d in distinct[:3])
            raise InputError(
                f"camera_sharing='single' needs one image size per set, but the {which} images have {len(distinct)} "
                f"sizes ({examples}); use camera_sharing='auto' (--camera-sharing auto) or resize the images")
        return [paths]
    groups: dict[tuple, list[Path]] = {}
    for p in paths:
        groups.setdefault((sizes[p], *exif_camera(p)), []).append(p)
    return list(groups.values())


__all__ = ["camera_groups", "exif_camera"]
