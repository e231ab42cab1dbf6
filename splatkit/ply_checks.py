"""Checked reading of PLY files: the header is compared with the file size before anything is allocated.

plyfile trusts the header's record counts; a header claiming 10^12 vertices in a 1 kB file would make
it try to map or parse them. :func:`ply_vertices` parses the header itself first, and
:func:`ply_columns` rejects NaN and infinity naming the vertex, so every damaged file raises
:class:`~splatkit.errors.InputError` naming the file and what is wrong.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from splatkit.errors import InputError

#: Bytes of each PLY scalar type.
_PLY_TYPE_BYTES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}
#: A header longer than this is not a splat file (3DGS headers are about 2 kB).
_PLY_HEADER_LIMIT = 1 << 20
#: The fix every PLY error message ends with.
PLY_FIX = (
    "re-export the file from the tool that made it (a 3DGS PLY: x y z f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3)"
)


def _ply_header(path: Path) -> tuple[str, list[tuple[str, int, int, int]], int]:
    """``(format, [(element, count, least bytes per record, properties)], header length)`` of a PLY file.

    Parsed here, not by plyfile, so that counts can be compared with the file size before anything
    is allocated from them.
    """
    with open(path, "rb") as f:
        head = f.read(_PLY_HEADER_LIMIT)
    if not head.startswith(b"ply"):
        raise InputError(f"{path}: not a readable PLY file: it does not start with 'ply'; {PLY_FIX}")
    end = head.find(b"end_header")
    newline = head.find(b"\n", end)
    if end < 0 or newline < 0:
        raise InputError(f"{path}: not a readable PLY file: no end_header line in the first {_PLY_HEADER_LIMIT} "
                         f"bytes (truncated, or not a PLY file); {PLY_FIX}")
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a readable PLY file: the header is not ASCII text; {PLY_FIX}") from None
    fmt = ""
    elements: list[list[Any]] = []  # [name, count, least bytes per binary record, properties]
    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if words[:1] == ["format"] and len(words) == 3:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0, 0])
        elif words[:1] == ["property"] and elements and _ply_property_bytes(words):
            elements[-1][2] += _ply_property_bytes(words)
            elements[-1][3] += 1
        elif words[:1] not in (["comment"], ["obj_info"], []):
            raise InputError(f"{path}: not a readable PLY file: header line {lineno} is not valid: {line[:80]!r}; "
                             f"{PLY_FIX}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: not a readable PLY file: the header has no valid 'format' line; {PLY_FIX}")
    return fmt, [(str(name), int(count), int(size), int(props)) for name, count, size, props in elements], newline + 1


def _ply_property_bytes(words: list[str]) -> int:
    """Least bytes of one property in a binary record (a list counts its length field only); 0 if invalid."""
    if len(words) == 5 and words[1] == "list" and words[3] in _PLY_TYPE_BYTES:
        return _PLY_TYPE_BYTES.get(words[2], 0)
    return _PLY_TYPE_BYTES.get(words[1], 0) if len(words) == 3 else 0


def _check_ply_size(path: Path) -> None:
    """Fail at once when the header claims more records than the file can hold."""
    fmt, elements, header_bytes = _ply_header(path)
    available = path.stat().st_size - header_bytes
    if fmt == "ascii":  # at least one character and one separator per property (none after the last)
        need = sum(count * 2 * props for _, count, _, props in elements) - 1
    else:
        need = sum(count * size for _, count, size, _ in elements)
    if need > available:
        claims = ", ".join(f"{count} {name}" for name, count, _, _ in elements)
        raise InputError(f"{path}: the PLY header claims {claims} records (at least {need} bytes) but only "
                         f"{available} bytes follow it: the file is truncated or its header is wrong; {PLY_FIX}")


def ply_vertices(path: Path) -> np.ndarray:
    """The vertex records of a PLY file as a structured array (raising :class:`InputError`)."""
    from plyfile import PlyData, PlyParseError

    _check_ply_size(path)
    try:
        ply = PlyData.read(str(path))
    except (PlyParseError, ValueError, TypeError, OverflowError) as err:  # the kinds plyfile raises for damaged files
        raise InputError(f"{path}: not a readable PLY file ({err}); {PLY_FIX}") from err
    if "vertex" not in ply:
        raise InputError(f"{path}: the PLY file has no 'vertex' element; {PLY_FIX}")
    return ply["vertex"].data


def ply_indexed(path: Path, names, prefix: str) -> int:
    """How many ``{prefix}0 .. {prefix}K-1`` attributes there are (raising when some index is missing)."""
    found = sorted(int(n[len(prefix):]) for n in names if n.startswith(prefix) and n[len(prefix):].isdigit())
    if found != list(range(len(found))):
        raise InputError(f"{path}: the {prefix}* attributes are not numbered 0..{len(found) - 1} (got {found[:20]}); "
                         f"{PLY_FIX}")
    return len(found)


def ply_columns(path: Path, vertex: np.ndarray, keys: list[str]) -> np.ndarray:
    """(N, len(keys)) float32 of the named vertex attributes; raises naming a vertex with NaN or infinity."""
    for key in keys:
        if vertex.dtype[key].kind not in "biuf" or vertex.dtype[key].shape:
            raise InputError(f"{path}: vertex attribute {key!r} is a list or non-numeric property; {PLY_FIX}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range doubles become inf, reported below
        values = np.stack([np.asarray(vertex[k], dtype=np.float32) for k in keys], axis=1)
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(f"{path}: vertex {row} has a non-finite {keys[col]} ({values[row, col]}), as have "
                         f"{int(bad.any(1).sum())} of {len(values)} vertices: training would fail on them; {PLY_FIX}")
    return values
