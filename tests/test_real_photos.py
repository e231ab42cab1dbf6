"""Real-photo inputs: EXIF orientation, HEIC, every PNG mode, odd paths and photos far larger than the training size.

The image reader (:mod:`splatkit.datasets.images`) and the staged copies registration runs on
(:func:`splatkit.sfm.inputs.stage_photo`) follow one rule set, so a rotated photo and its pixel-rotated twin give
the same pixels to COLMAP and to training.
"""

from __future__ import annotations

import shutil
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

from splatkit.datasets import images
from splatkit.datasets.images import ORIENTATION_TAG, load_image, load_mask, upright_size
from splatkit.datasets.paslcd import load_instance
from splatkit.errors import InputError
from splatkit.sfm.inputs import _image_sizes, _list_images, instance_names, stage_photo

#: Every EXIF orientation (1 = as stored).
ORIENTATIONS = tuple(range(1, 9))
#: PNG modes converted explicitly to RGB float32.
PNG_MODES = ("L", "LA", "RGBA", "P", "I;16", "1")
#: The folder name the path tests write under: non-ASCII letters of three scripts and spaces.
ODD_FOLDER = "Fotos café/с пробелом 写真"

#: Stored pixels -> what a viewer shows, per EXIF orientation (the EXIF 2.3 definitions, written out in numpy).
_UPRIGHT = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: np.rot90(a, -1)[::-1],
    8: lambda a: np.rot90(a, 1),
}


def _photo(width: int = 24, height: int = 16, seed: int = 0, cell: int = 4) -> np.ndarray:
    """A smooth random RGB photo (uint8): random colours every ``cell`` pixels, interpolated."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(height // cell, 1), max(width // cell, 1), 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(small).resize((width, height), Image.Resampling.BICUBIC))


def _save_with_orientation(path, pixels: np.ndarray, orientation: int, **options) -> None:
    img = Image.fromarray(pixels)
    exif = img.getexif()
    exif[ORIENTATION_TAG] = orientation
    exif[0x010F] = "SplatkitTestCam"  # Make: must survive staging (camera grouping reads it)
    img.save(path, exif=exif.tobytes(), **options)


def _stored(path) -> np.ndarray:
    """The pixels as stored, ignoring the orientation tag (how COLMAP reads a file)."""
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_exif_orientation_is_applied(tmp_path, orientation):
    path = tmp_path / "rotated.jpg"
    _save_with_orientation(path, _photo(), orientation, quality=95)
    expected = _UPRIGHT[orientation](_stored(path)).astype(np.float32) / 255
    got = load_image(path)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    assert upright_size(path) == (expected.shape[1], expected.shape[0])


def test_rotated_jpeg_and_its_pixel_rotated_twin_read_the_same(tmp_path):
    """Orientation 6 (a portrait phone photo): the reader and the staged copy both match the turned pixels."""
    rotated = tmp_path / "IMG_1.jpg"
    _save_with_orientation(rotated, _photo(24, 16), 6, quality=95)
    twin = tmp_path / "twin.png"
    Image.fromarray(np.rot90(_stored(rotated), -1).copy()).save(twin)  # turned by hand, no tag
    np.testing.assert_array_equal(load_image(rotated), load_image(twin))
    np.testing.assert_array_equal(load_image(rotated, (12, 18)), load_image(twin, (12, 18)))
    np.testing.assert_array_equal(load_mask(rotated), load_mask(twin))
    # registration reads staged copies: upright, the tag gone, the rest of the EXIF kept
    np.testing.assert_array_equal(load_image(stage_photo(rotated, tmp_path / "staged.png")), load_image(twin))
    staged_jpeg = stage_photo(rotated, tmp_path / "staged.jpg")
    with Image.open(staged_jpeg) as img:
        assert img.size == (16, 24) and img.format == "JPEG"
        assert ORIENTATION_TAG not in img.getexif() and img.getexif()[0x010F] == "SplatkitTestCam"
    assert np.abs(load_image(staged_jpeg) - load_image(twin)).mean() < 2 / 255  # one JPEG re-encode at q95
    assert _image_sizes([rotated], "reference") == {rotated: (16, 24)}


def test_upright_rgb_photos_are_staged_byte_for_byte(tmp_path):
    src = tmp_path / "a.jpg"
    Image.fromarray(_photo()).save(src, quality=90)
    assert stage_photo(src, tmp_path / "staged.jpg").read_bytes() == src.read_bytes()


def test_a_camera_posed_on_the_stored_pixels_reads_them_as_stored(tmp_path):
    """COLMAP ignores the orientation tag: a camera of the stored size gets the stored pixels, with a warning."""
    path = tmp_path / "rotated.jpg"
    _save_with_orientation(path, _photo(24, 16), 6, quality=95)
    with pytest.warns(UserWarning, match="EXIF orientation 6"):
        as_stored = load_image(path, (24, 16))
    np.testing.assert_array_equal(as_stored, _stored(path).astype(np.float32) / 255)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_image(path, (16, 24)).shape == (24, 16, 3)


def _modes() -> dict[str, tuple[Image.Image, np.ndarray]]:
    """Image of each mode -> the RGB float32 the reader must give."""
    rgb = _photo(6, 4)
    grey = rgb[..., 0]
    rgba = np.dstack([rgb, np.arange(24, dtype=np.uint8).reshape(4, 6) * 10])
    palette = Image.fromarray(rgb).quantize(8)
    wide = (np.arange(24, dtype=np.uint16).reshape(4, 6) * 2849)  # 0 .. 65527: mostly above 255
    as_float = [
        ("L", Image.fromarray(grey), np.repeat(grey[..., None], 3, 2) / 255),
        ("LA", Image.fromarray(np.dstack([grey, grey[::-1]]), "LA"), np.repeat(grey[..., None], 3, 2) / 255),
        ("RGBA", Image.fromarray(rgba, "RGBA"), rgb / 255),  # alpha dropped, colours as stored
        ("P", palette, np.asarray(palette.convert("RGB")) / 255),
        ("I;16", Image.fromarray(wide), np.repeat(wide[..., None], 3, 2) / 65535),  # scaled, not clipped
        ("1", Image.fromarray(grey > 127), np.repeat((grey > 127)[..., None], 3, 2).astype(float)),
    ]
    return {mode: (img, np.float32(expected)) for mode, img, expected in as_float}


@pytest.mark.parametrize("mode", PNG_MODES)
def test_png_modes_are_converted_explicitly(tmp_path, mode):
    img, expected = _modes()[mode]
    path = tmp_path / f"{mode.replace(';', '_')}.png"
    img.save(path)
    got = load_image(path)
    assert got.dtype == np.float32 and got.shape == (4, 6, 3)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    staged = stage_photo(path, tmp_path / "staged.png")
    with Image.open(staged) as im:
        assert im.mode == "RGB"
    np.testing.assert_allclose(load_image(staged), expected, rtol=0, atol=0.5 / 255 + 1e-6)


def test_16_bit_grey_keeps_its_precision_when_resized(tmp_path):
    path = tmp_path / "wide.png"
    Image.fromarray(np.full((8, 8), 1000, np.uint16)).save(path)  # 1000 / 65535: would be white if clipped at 255
    np.testing.assert_allclose(load_image(path, (4, 4)), np.float32(1000 / 65535), rtol=1e-6)


def _heif_encoder_or_skip():
    pillow_heif = pytest.importorskip("pillow_heif")
    pillow_heif.register_heif_opener()
    return pillow_heif


def test_heic_is_read_and_staged_as_jpeg(tmp_path):
    _heif_encoder_or_skip()
    path = tmp_path / "IMG_0001.HEIC"
    pixels = _photo(64, 48, cell=16)  # smooth: HEIC subsamples chroma
    try:
        Image.fromarray(pixels).save(path, format="HEIF", quality=95)
    except (OSError, KeyError, ValueError) as err:  # a libheif build without an encoder
        pytest.skip(f"cannot encode HEIF here: {err}")
    assert np.abs(load_image(path) - pixels / 255).mean() < 4 / 255
    names = instance_names([path], [])
    assert names[path] == "IMG_0001.jpg"
    staged = stage_photo(path, tmp_path / names[path])
    with Image.open(staged) as img:
        assert img.format == "JPEG" and img.size == (64, 48)


def test_heic_without_pillow_heif_names_the_file_and_the_fix(tmp_path, monkeypatch):
    path = tmp_path / "IMG_0002.heic"
    path.write_bytes(b"\x00\x00\x00\x18ftypheic" + bytes(64))
    monkeypatch.setitem(sys.modules, "pillow_heif", None)  # import fails as if not installed
    monkeypatch.setattr(images, "_HEIF_REGISTERED", False)
    for read in (load_image, upright_size, lambda p: _image_sizes([p], "reference")):
        with pytest.raises(InputError, match="pip install pillow-heif") as err:
            read(path)
        assert str(path) in str(err.value)
    renamed = tmp_path / "IMG_0003.jpg"  # a HEIC saved under a JPEG name still gets the hint
    shutil.copyfile(path, renamed)
    with pytest.raises(InputError, match="pip install pillow-heif"):
        load_image(renamed)


def test_paths_with_spaces_and_non_ascii_letters(tmp_path, tiny_suite):
    folder = tmp_path / ODD_FOLDER
    folder.mkdir(parents=True)
    for i, name in enumerate(["été 1.jpg", "фото 2.png", "写真 3.jpg"]):
        Image.fromarray(_photo(seed=i)).save(folder / name)
    paths = _list_images(folder, "reference")
    assert len(paths) == 3 and set(_image_sizes(paths, "reference").values()) == {(24, 16)}
    names = instance_names(paths, [])
    staged = tmp_path / "staged ü"
    staged.mkdir()
    for p in paths:
        np.testing.assert_array_equal(load_image(stage_photo(p, staged / names[p])), load_image(p))
    instance = tmp_path / ODD_FOLDER / "Instance_1"
    shutil.copytree(tiny_suite / "Tiny" / "Instance_1", instance)
    view = load_instance(instance).inference[0]
    assert view.image().shape == (view.camera.height, view.camera.width, 3)
    assert view.gt_mask() is not None


def test_large_jpeg_is_decoded_reduced(tmp_path):
    """A 4000x3000 photo read at 500x375 is decoded at 1/8 (never 12 MP in memory) and matches a full decode."""
    path = tmp_path / "large.jpg"
    _save_with_orientation(path, _photo(4000, 3000), 6, quality=90)  # portrait: 3000x4000 upright
    with images._open(path, (375, 500), draft=True) as img:
        assert img.size == (375, 500)
    reduced = load_image(path, (375, 500))
    with Image.open(path) as full:
        reference = np.asarray(np.rot90(np.asarray(full.convert("RGB")), -1))
    full_then_box = np.asarray(Image.fromarray(reference.copy()).resize((375, 500), Image.Resampling.BOX)) / 255
    assert reduced.shape == (500, 375, 3)
    assert np.abs(reduced - full_then_box).mean() < 0.01
