"""Property-based fuzzing of the image, mask, mask-folder and scene.json readers.

Same contract as ``tests/test_fuzz_readers.py``: whatever the bytes, a reader returns a valid value
or raises a :class:`~splatkit.errors.SplatkitError`; the ``*_EXAMPLES`` constants are quoted by
``docs/RELIABILITY.md``.
"""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from PIL import Image
from test_fuzz_readers import damaged, fuzz_settings, valid_or_error

from splatkit.datasets.images import load_image, load_mask
from splatkit.datasets.stats import read_scene_json
from splatkit.errors import SplatkitError
from splatkit.masks import MASK_SUFFIXES, load_external_masks, read_mask
from splatkit.synth.lighting import Lighting

IMAGE_BYTES_EXAMPLES = 120
MASK_MODES_EXAMPLES = 80
NPY_BYTES_EXAMPLES = 60
MASK_FOLDER_EXAMPLES = 50
SCENE_JSON_EXAMPLES = 120

_MODES = ["1", "L", "LA", "P", "RGB", "RGBA", "I;16", "I", "F", "CMYK"]


def _encoded(mode: str, fmt: str, size=(9, 7), seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    base = Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    img = base.convert(mode) if mode not in ("I;16", "I", "F") else Image.fromarray(
        rng.integers(0, 65535, (size[1], size[0])).astype({"I;16": np.uint16, "I": np.int32, "F": np.float32}[mode]))
    buf = io.BytesIO()
    img.save(buf, format=fmt)
    return buf.getvalue()


@pytest.fixture(scope="module")
def encoded_images() -> dict[str, bytes]:
    return {"png": _encoded("RGB", "PNG"), "jpeg": _encoded("RGB", "JPEG"), "png16": _encoded("I;16", "PNG"),
            "palette": _encoded("P", "PNG"), "tiff": _encoded("F", "TIFF")}


def _check_image_readers(folder, data: bytes, suffix: str) -> None:
    path = folder / f"fuzz{suffix}"
    path.write_bytes(data)
    image = valid_or_error(load_image, path, (8, 6))
    assert image is None or (image.shape == (6, 8, 3) and image.dtype == np.float32 and 0 <= image.min()
                             and image.max() <= 1)
    mask = valid_or_error(load_mask, path)
    assert mask is None or (mask.ndim == 2 and mask.dtype == bool)
    change = valid_or_error(read_mask, path)
    assert change is None or (change.ndim == 2 and change.dtype == np.float32 and np.isfinite(change).all()
                              and 0 <= change.min() and change.max() <= 1)


@pytest.mark.filterwarnings("ignore:(Corrupt EXIF|Tag data larger|Truncated File|Possibly corrupt):UserWarning")
@fuzz_settings(IMAGE_BYTES_EXAMPLES)
@given(data=st.data(), kind=st.sampled_from(["png", "jpeg", "png16", "palette", "tiff"]))
def test_damaged_images_give_pixels_or_error(encoded_images, tmp_path_factory, data, kind):
    suffix = {"jpeg": ".jpg", "tiff": ".tif"}.get(kind, ".png")
    _check_image_readers(tmp_path_factory.getbasetemp(), data.draw(damaged(encoded_images[kind])), suffix)


@fuzz_settings(MASK_MODES_EXAMPLES)
@given(mode=st.sampled_from(_MODES), fmt=st.sampled_from(["PNG", "TIFF", "BMP", "JPEG"]),
       width=st.integers(1, 20), height=st.integers(1, 20))
def test_masks_of_any_mode_read_in_range(tmp_path_factory, mode, fmt, width, height):
    try:
        data = _encoded(mode, fmt, (width, height))
    except (OSError, ValueError, KeyError):
        return  # Pillow cannot write this mode in this format: nothing to read
    _check_image_readers(tmp_path_factory.getbasetemp(), data, {"PNG": ".png", "TIFF": ".tif", "BMP": ".bmp",
                                                                 "JPEG": ".jpg"}[fmt])


def test_alpha_of_a_grey_mask_is_ignored(tmp_path):
    """An LA mask whose alpha is opaque everywhere is not "all change"."""
    path = tmp_path / "la.png"
    Image.fromarray(np.dstack([np.zeros((4, 5), np.uint8), np.full((4, 5), 255, np.uint8)]), "LA").save(path)
    assert read_mask(path).max() == 0.0


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


@fuzz_settings(NPY_BYTES_EXAMPLES)
@given(data=st.data(), dtype=st.sampled_from(["float32", "float64", "uint8", "bool", "complex64", "int64"]))
@example(data=None, dtype="object")
@example(data=None, dtype="header-paren")  # found: numpy's header parser raised tokenize.TokenError
def test_damaged_npy_masks_give_map_or_error(tmp_path_factory, data, dtype):
    if dtype == "header-paren":
        raw = _npy_bytes(np.zeros((2, 2), np.float32)).replace(b"(2, 2)", b"((2, 2)")  # unbalanced
    elif dtype == "object":
        raw = _pickled_npy(np.array([[None]]))
    else:
        raw = _npy_bytes(np.linspace(-1, 2, 30).reshape(5, 6).astype(dtype))
    path = tmp_path_factory.getbasetemp() / "fuzz.npy"
    path.write_bytes(data.draw(damaged(raw)) if data is not None else raw)
    change = valid_or_error(read_mask, path)
    assert change is None or (change.ndim == 2 and np.isfinite(change).all() and 0 <= change.min() <= change.max() <= 1)


def _pickled_npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def test_npy_claiming_a_huge_shape_fails_at_once(tmp_path):
    raw = _npy_bytes(np.zeros((2, 2), np.float32)).replace(b"(2, 2)", b"(99999999, 99999)")
    (tmp_path / "huge.npy").write_bytes(raw)
    with pytest.raises(SplatkitError, match=r"huge\.npy.*claims.*truncated"):
        read_mask(tmp_path / "huge.npy")


_STEMS = st.sampled_from(["test_0", "test_1", "test_2", "Test_0", "test_0.old", "", "x y"])
_SUFFIXES = st.sampled_from([*MASK_SUFFIXES, ".PNG", ".txt", ".png~", ""])


@fuzz_settings(MASK_FOLDER_EXAMPLES)
@given(files=st.lists(st.tuples(_STEMS, _SUFFIXES, st.sampled_from(["mask", "empty", "garbage", "dir"])),
                      max_size=6),
       names=st.lists(st.sampled_from(["test_0.jpg", "test_1.png", "test_2", "Test_0.JPG"]), min_size=1, max_size=3))
def test_external_mask_folders_give_masks_or_error(tmp_path_factory, files, names):
    """Missing, extra, duplicated-stem, empty, undecodable and folder entries in ``--masks external:DIR``."""
    folder = tmp_path_factory.getbasetemp() / "external"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir()
    for stem, suffix, content in files:
        path = folder / f"{stem}{suffix}"
        if not path.name or path.exists():
            continue
        if content == "dir":
            path.mkdir()
        elif content == "mask" and suffix.lower() in (".png", ".bmp", ".tif", ".tiff"):
            Image.fromarray(np.eye(5, 7, dtype=np.uint8) * 255).save(path, format=suffix.lstrip(".").upper()
                                                                     .replace("TIF", "TIFF").replace("TIFFF", "TIFF"))
        elif content == "mask" and suffix == ".npy":
            np.save(path, np.eye(5, 7))
        else:
            path.write_bytes(b"" if content == "empty" else b"\x89PNG garbage")
    masks = valid_or_error(load_external_masks, folder, names, (4, 6))
    assert masks is None or (masks.shape == (len(names), 4, 6) and 0 <= masks.min() and masks.max() <= 1)


_JSON = st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
                     lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner,
                                                                                   max_size=3), max_leaves=8)
_VALID_SCENE = {
    "environment": "indoor",
    "changes": [{"type": "add", "group": "add", "category": "structural", "object": "box"}],
    "lighting": {"ambient": [0.1, 0.1, 0.1], "lights": [{"kind": "point", "vector": [0, 1, 2],
                                                          "color": [1, 1, 1]}]},
}


@st.composite
def _edited_scene(draw) -> dict:
    """The valid scene.json with one field removed, replaced by any JSON value, or added."""
    doc = json.loads(json.dumps(_VALID_SCENE))
    where = draw(st.sampled_from([(), ("changes", 0), ("lighting",), ("lighting", "lights", 0)]))
    target = doc
    for key in where:
        target = target[key]
    key = draw(st.sampled_from(sorted(target) + ["extra"]))
    if draw(st.booleans()) and key in target:
        del target[key]
    else:
        target[key] = draw(_JSON | st.sampled_from([float("nan"), float("inf"), [1, 2], [1, "a", 3]]))
    return doc


@fuzz_settings(SCENE_JSON_EXAMPLES)
@given(doc=st.one_of(_edited_scene(), _JSON), data=st.data())
@example(doc=[], data=None)
def test_scene_json_gives_document_or_error(tmp_path_factory, doc, data):
    path = tmp_path_factory.getbasetemp() / "scene.json"
    raw = json.dumps(doc).encode()
    path.write_bytes(data.draw(damaged(raw)) if data is not None and data.draw(st.booleans()) else raw)
    meta = valid_or_error(read_scene_json, path)
    if meta is not None and isinstance(meta.get("lighting"), dict):
        lighting = valid_or_error(Lighting.from_json, meta["lighting"])
        assert lighting is None or (np.isfinite(lighting.ambient).all() and lighting.ambient.shape == (3,))
