"""Property-based fuzzing of the PLY and COLMAP readers: any input gives a valid object or a SplatkitError.

Valid files are made with the project's own writers (``Gaussians.save_ply``, ``write_text_model``) and
pycolmap's binary writer, then damaged: truncated, bytes flipped / inserted / deleted, header counts
and fields replaced by wrong types, NaN / inf, out-of-range values, lines dropped or duplicated. Any
exception other than :class:`~splatkit.errors.SplatkitError` is a reader defect. The ``*_EXAMPLES``
constants are the generated cases per test; ``docs/RELIABILITY.md`` quotes them (checked by
``tests/test_reliability_doc.py``).
"""

from __future__ import annotations

import os
import shutil
import struct
import time

import numpy as np
import pycolmap
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from splatkit.cameras import Camera
from splatkit.datasets.colmap import read_model, write_text_model
from splatkit.errors import SplatkitError
from splatkit.gaussians import Gaussians

PLY_BYTES_EXAMPLES = 150
PLY_HEADER_EXAMPLES = 80
PLY_VALUES_EXAMPLES = 60
COLMAP_BYTES_EXAMPLES = 150
COLMAP_TEXT_EXAMPLES = 150
COLMAP_COUNT_EXAMPLES = 60



#: Every fuzz test: repeatable (derandomized), no time limit per example, no local example database
#: (the cases that found defects are kept as ``@example`` regression cases in the tests).
FUZZ_SETTINGS = dict(
    derandomize=True, deadline=None, database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)

#: Tokens that break a text field: wrong types, NaN/inf, out of range, empty.
BAD_TOKENS = ("nan", "inf", "-inf", "-1", "0", "1e400", "abc", "", "99999999999999999999", "1.5", "4294967296",
              "0x10", "-0", "NaN", "1e-320")


def fuzz_settings(max_examples: int):
    """``@settings`` of a fuzz test running ``max_examples`` generated cases.

    ``SPLATKIT_FUZZ_SCALE=K`` runs K times as many (a longer manual search; the counts in
    ``docs/RELIABILITY.md`` are those of K = 1, the default).
    """
    return settings(max_examples=max_examples * int(os.environ.get("SPLATKIT_FUZZ_SCALE", "1")), **FUZZ_SETTINGS)


@st.composite
def damaged(draw, data: bytes) -> bytes:
    """``data`` truncated at a random offset, with random bytes flipped, inserted or deleted."""
    kind = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "zero-tail"]))
    n = len(data)
    if kind == "truncate":
        return data[: draw(st.integers(0, max(n - 1, 0)))]
    out = bytearray(data)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, n - 1))
            out[i] ^= draw(st.integers(1, 255))
    elif kind == "insert":
        i = draw(st.integers(0, n))
        out[i:i] = draw(st.binary(min_size=1, max_size=16))
    elif kind == "delete":
        i = draw(st.integers(0, n - 1))
        del out[i : i + draw(st.integers(1, 16))]
    else:
        i = draw(st.integers(0, n - 1))
        out[i:] = bytes(n - i)
    return bytes(out)


def valid_or_error(read, *args, **kwargs):
    """``read(*args)``'s value, or None when it raised a :class:`SplatkitError` (any other exception propagates).

    The error message must name something: an empty message would tell the user nothing.
    """
    try:
        return read(*args, **kwargs)
    except SplatkitError as err:
        assert str(err).strip(), f"{type(err).__name__} without a message"
        return None


# --------------------------------------------------------------------------------------------------- PLY


def _gaussians(n: int = 6) -> Gaussians:
    g = Gaussians.from_points(np.random.default_rng(0).normal(size=(n, 3)), sh_degree=1).with_change(0)
    g.sh_rest.normal_(generator=torch.Generator().manual_seed(1))
    return g


@pytest.fixture(scope="module")
def ply_files(tmp_path_factory) -> dict[str, bytes]:
    """A valid 3DGS PLY, binary and ASCII, as bytes."""
    from plyfile import PlyData

    folder = tmp_path_factory.mktemp("ply")
    binary = _gaussians().save_ply(folder / "g.ply")
    ply = PlyData.read(str(binary))
    ply.text = True
    ply.write(str(folder / "ascii.ply"))
    return {"binary": binary.read_bytes(), "ascii": (folder / "ascii.ply").read_bytes()}


def _load_ply_bytes(folder, data: bytes):
    path = folder / "fuzz.ply"
    path.write_bytes(data)
    g = valid_or_error(Gaussians.load_ply, path)
    if g is not None:  # a file that loads holds usable Gaussians
        g.check_finite()
        assert not bool((g.quats.abs().sum(1) == 0).any())
    return g


def test_valid_ply_files_load(ply_files, tmp_path):
    for data in ply_files.values():
        g = _load_ply_bytes(tmp_path, data)
        assert g is not None and len(g) == 6 and g.has_change and g.sh_degree == 1
        np.testing.assert_allclose(g.means.numpy(), _gaussians().means.numpy(), rtol=1e-6)


@fuzz_settings(PLY_BYTES_EXAMPLES)
@given(data=st.data(), layout=st.sampled_from(["binary", "ascii"]))
def test_damaged_ply_gives_gaussians_or_error(ply_files, tmp_path_factory, data, layout):
    _load_ply_bytes(tmp_path_factory.getbasetemp(), data.draw(damaged(ply_files[layout])))


def _with_count(ply: bytes, count: int) -> bytes:
    head, sep, body = ply.partition(b"end_header\n")
    lines = [b"element vertex %d" % count if line.startswith(b"element vertex") else line
             for line in head.split(b"\n")]
    return b"\n".join(lines) + sep + body


@fuzz_settings(PLY_HEADER_EXAMPLES)
@given(layout=st.sampled_from(["binary", "ascii"]), count=st.one_of(st.integers(0, 64), st.integers(0, 10**15)))
@example(layout="binary", count=10**12)
@example(layout="ascii", count=10**12)
def test_ply_header_counts_are_checked_before_reading(ply_files, tmp_path_factory, layout, count):
    started = time.perf_counter()
    g = _load_ply_bytes(tmp_path_factory.getbasetemp(), _with_count(ply_files[layout], count))
    assert g is None or len(g) == count
    assert time.perf_counter() - started < 2.0  # fails at once, allocates nothing from the claim


def test_ply_claiming_a_trillion_vertices_names_the_claim(ply_files, tmp_path):
    path = tmp_path / "huge.ply"
    path.write_bytes(_with_count(ply_files["binary"], 10**12)[:1024])
    with pytest.raises(SplatkitError, match=r"huge\.ply.*claims 1000000000000 vertex records"):
        Gaussians.load_ply(path)


_PLY_HEADER_NAMES = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                     "rot_0", "rot_1", "rot_2", "rot_3", "f_rest_0", "change_0", "change_opacity"]
_PLY_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                        st.sampled_from([0.0, float("nan"), float("inf"), -float("inf"), 3.4e38]))


@fuzz_settings(PLY_VALUES_EXAMPLES)
@given(
    names=st.lists(st.sampled_from(_PLY_HEADER_NAMES + ["f_rest_1", "f_rest_9", "change_x", "x", "nx"]),
                   min_size=1, max_size=24),
    kind=st.sampled_from(["float", "double", "uchar", "int", "list uchar float"]),
    rows=st.lists(st.lists(_PLY_VALUES, min_size=24, max_size=24), min_size=0, max_size=4),
)
@example(names=_PLY_HEADER_NAMES[:14], kind="float", rows=[[0.0] * 24])  # zero quaternion
@example(names=_PLY_HEADER_NAMES[:14], kind="float", rows=[[float("nan")] * 24])
@example(names=_PLY_HEADER_NAMES[:14] + ["x"], kind="float", rows=[[1.0] * 24])  # a duplicated property
@example(names=_PLY_HEADER_NAMES[:14] + ["f_rest_1"], kind="float", rows=[[1.0] * 24])  # f_rest_0 missing
@example(names=["x", "y", "z", "f_dc_0", "f_dc_1"], kind="uchar", rows=[[-1.0] * 24])  # found: OverflowError
def test_ply_fields_and_values_give_gaussians_or_error(tmp_path_factory, names, kind, rows):
    """Missing, extra, duplicated, list-typed and non-finite properties in an ASCII PLY."""
    header = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"]
    header += [f"property {kind} {name}" for name in names]
    body = []
    for row in rows:
        values = row[: len(names)]
        if kind.startswith("list"):
            body.append(" ".join(f"1 {v!r}" for v in values))
        elif kind in ("uchar", "int"):
            body.append(" ".join(str(int(v)) if np.isfinite(v) and abs(v) < 2**31 else "7" for v in values))
        else:
            body.append(" ".join(repr(float(v)) for v in values))
    data = ("\n".join(header + ["end_header"] + body) + "\n").encode()
    _load_ply_bytes(tmp_path_factory.getbasetemp(), data)


# --------------------------------------------------------------------------------------------------- COLMAP


def _model_cameras() -> list[Camera]:
    return [Camera.look_at((2 * np.cos(a), 2 * np.sin(a), 1.0), (0, 0, 0.2), width=64, height=36, name=f"im_{i}.png")
            for i, a in enumerate(np.linspace(0, 2, 3))]


@pytest.fixture(scope="module")
def colmap_models(tmp_path_factory) -> dict[str, dict[str, bytes]]:
    """A valid text model (splatkit's writer) and binary model (pycolmap's, with rigs and frames), as bytes."""
    folder = tmp_path_factory.mktemp("colmap")
    cams = _model_cameras()
    pts = np.random.default_rng(0).normal(scale=0.3, size=(8, 3))
    obs = {c.name: np.column_stack([*c.project(pts[:4])[0].T, np.arange(4)]) for c in cams}
    write_text_model(folder / "txt", cams, pts, np.full((8, 3), 200, np.uint8), obs)
    (folder / "bin").mkdir()
    pycolmap.Reconstruction(str(folder / "txt")).write_binary(str(folder / "bin"))
    return {kind: {p.name: p.read_bytes() for p in sorted((folder / kind).iterdir())} for kind in ("txt", "bin")}


def _read_model_files(folder, files: dict[str, bytes]):
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    model = valid_or_error(read_model, folder)
    if model is not None:  # a model that loads has finite cameras with unique names
        assert len({c.name for c in model.cameras}) == len(model.cameras)
        assert all(np.isfinite(c.K).all() and np.isfinite(c.t).all() and c.fx > 0 and c.fy > 0 for c in model.cameras)
        assert all(np.allclose(c.R @ c.R.T, np.eye(3), atol=1e-6) for c in model.cameras)  # a rotation
        assert np.isfinite(model.points).all()
    return model


def test_valid_colmap_models_load(colmap_models, tmp_path):
    for files in colmap_models.values():
        model = _read_model_files(tmp_path / "m", files)
        assert model is not None and [c.name for c in model.cameras] == ["im_0.png", "im_1.png", "im_2.png"]
        assert len(model.points) == 8


@fuzz_settings(COLMAP_BYTES_EXAMPLES)
@given(data=st.data(), kind=st.sampled_from(["txt", "bin"]))
def test_damaged_colmap_model_gives_model_or_error(colmap_models, tmp_path_factory, data, kind):
    files = dict(colmap_models[kind])
    name = data.draw(st.sampled_from(sorted(files)))
    files[name] = data.draw(damaged(files[name]))
    _read_model_files(tmp_path_factory.getbasetemp() / "colmap_bytes", files)


@st.composite
def _edited_text(draw, text: str) -> str:
    """A text model file with one line dropped or duplicated, or one field replaced, added or removed."""
    lines = text.split("\n")
    data_rows = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")] or [0]
    i = draw(st.sampled_from(data_rows))
    fields = lines[i].split(" ")
    kind = draw(st.sampled_from(["drop-line", "duplicate-line", "replace", "append", "remove-field"]))
    if kind == "drop-line":
        del lines[i]
    elif kind == "duplicate-line":
        lines.insert(i, lines[i])
    elif kind == "replace":
        fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(BAD_TOKENS))
        lines[i] = " ".join(fields)
    elif kind == "append":
        lines[i] += " " + draw(st.sampled_from(BAD_TOKENS))
    else:
        del fields[draw(st.integers(0, len(fields) - 1))]
        lines[i] = " ".join(fields)
    return "\n".join(lines)


@fuzz_settings(COLMAP_TEXT_EXAMPLES)
@given(data=st.data())
def test_edited_text_model_gives_model_or_error(colmap_models, tmp_path_factory, data):
    files = dict(colmap_models["txt"])
    name = data.draw(st.sampled_from(sorted(files)))
    files[name] = data.draw(_edited_text(files[name].decode())).encode()
    _read_model_files(tmp_path_factory.getbasetemp() / "colmap_text", files)


def _count_offsets(files: dict[str, bytes]) -> list[tuple[str, int, str]]:
    """(file, byte offset, struct format) of the count fields of a binary model."""
    offsets = [(name, 0, "<Q") for name in files]
    data = files["images.bin"]
    pos = 8
    for _ in range(struct.unpack_from("<Q", data)[0]):
        end = data.index(b"\0", pos + 64)
        offsets.append(("images.bin", end + 1, "<Q"))
        pos = end + 9 + 24 * struct.unpack_from("<Q", data, end + 1)[0]
    offsets.append(("points3D.bin", 8 + 51 - 8, "<Q"))  # the first point's track length
    return offsets


@fuzz_settings(COLMAP_COUNT_EXAMPLES)
@given(data=st.data(), count=st.one_of(st.integers(0, 20), st.integers(0, 2**64 - 1)))
def test_binary_model_counts_are_checked(colmap_models, tmp_path_factory, data, count):
    """A count field (cameras, images, points3D, rigs, frames, 2D points, track length) set to any uint64."""
    files = dict(colmap_models["bin"])
    name, offset, fmt = data.draw(st.sampled_from(_count_offsets(files)))
    edited = bytearray(files[name])
    struct.pack_into(fmt, edited, offset, count)
    files[name] = bytes(edited)
    started = time.perf_counter()
    _read_model_files(tmp_path_factory.getbasetemp() / "colmap_counts", files)
    assert time.perf_counter() - started < 5.0


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_quaternion_far_from_unit_length_is_refused(colmap_models, tmp_path, scale):
    """Found by fuzzing: a quaternion of 1e200 components overflowed the norm and gave a zero rotation matrix."""
    lines = colmap_models["txt"]["images.txt"].decode().split("\n")
    fields = lines[1].split(" ")
    fields[1:5] = [repr(float(f) * scale) for f in fields[1:5]]
    lines[1] = " ".join(fields)
    files = {**colmap_models["txt"], "images.txt": "\n".join(lines).encode()}
    with pytest.raises(SplatkitError, match=r"images\.txt: image 1 .*not a finite rotation"):
        read_model(_write_files(tmp_path / "m", files))


def test_truncated_image_name_fails_at_once(colmap_models, tmp_path):
    """pycolmap loops forever on an images.bin that ends inside a name: the check must stop it first."""
    files = dict(colmap_models["bin"])
    # one image whose name never ends: 100 bytes without a NUL after its fixed fields
    files["images.bin"] = struct.pack("<Q", 1) + files["images.bin"][8 : 8 + 64] + b"x" * 100
    with pytest.raises(SplatkitError, match=r"images\.bin: at byte \d+: the file ends inside the name"):
        read_model(_write_files(tmp_path / "m", files))


def _write_files(folder, files: dict[str, bytes]):
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder



