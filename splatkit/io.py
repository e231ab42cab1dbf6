"""Atomic file writes: a crash mid-write never leaves a complete-looking, truncated file.

A write goes to a temporary name beside the target and is renamed into place only once complete, so
a failure (a full disk, a read-only folder, a kill) leaves the previous file, and every other file,
as it was. A failed write raises :class:`~splatkit.errors.DiskError` naming the file and what to do.
"""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from splatkit.errors import DiskError, SplatkitError

#: errno values of a full disk (or quota), and of a folder that cannot be written.
_NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_NO_PERMISSION = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})


def write_error(path: str | os.PathLike, err: OSError) -> DiskError:
    """The error for a write of ``path`` that failed with ``err``: names the file and what to do.

    Parameters
    ----------
    path : path
        The file that could not be written (not its temporary name).
    err : OSError
        What the system said.

    Returns
    -------
    DiskError
    """
    if err.errno in _NO_SPACE:
        what = "the disk is full (or over quota): free space on it or choose an output folder on another disk"
    elif err.errno in _NO_PERMISSION:
        what = ("the folder cannot be written (permissions, or a read-only disk): make it writable or choose "
                "another output folder")
    else:
        what = "check the disk and the folder"
    reason = err.strerror or str(err) or type(err).__name__
    return DiskError(f"cannot write {path}: {reason}; {what}, then run the same command again "
                      "(files written before this one are kept)")


def _discard(tmp: Path) -> None:
    # best effort: the folder may be the very thing that cannot be written
    with suppress(OSError):
        tmp.unlink(missing_ok=True)


@contextmanager
def atomic_output(path: str | os.PathLike, tmp: str | os.PathLike | None = None, *,
                  keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path to write ``path`` through; renamed to ``path`` when the block ends without error.

    Parameters
    ----------
    path : path
        The file to write (its folder is created).
    tmp : path, optional
        The temporary name (beside ``path``); ``path`` + ``.tmp`` by default.
    keep_suffix : bool
        Write through ``.<stem>.tmp<suffix>`` beside ``path`` instead: hidden, and with ``path``'s
        suffix, for writers that pick the format from it (Pillow, matplotlib, Open3D). One name per
        file, so the next write of a file replaces what a killed one left behind.

    Yields
    ------
    Path
        The temporary name to write.

    Raises
    ------
    DiskError
        The folder, the temporary file or the rename failed (a full disk, no permission); the
        temporary file is removed and ``path`` keeps its previous content.
    """
    path = Path(path)
    if tmp is not None:
        tmp = Path(tmp)
    elif keep_suffix:
        tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    else:
        tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        os.replace(tmp, path)
    except SplatkitError:  # MissingInputError is an OSError too: already says what is wrong
        _discard(tmp)
        raise
    except OSError as err:
        _discard(tmp)
        raise write_error(path, err) from err
    except BaseException:
        _discard(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to a temporary name beside ``path``, then rename it into place.

    Raises
    ------
    DiskError
        The file cannot be written (see :func:`atomic_output`).
    """
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def write_json_atomic(path: str | os.PathLike, obj) -> Path:
    """Atomic, indented JSON; numpy scalars and other numbers become floats."""
    return write_text_atomic(path, json.dumps(obj, indent=2, default=float))
