"""A write that fails (full disk, no permission) names the file and the fix, and loses no earlier stage file.

Failures are simulated: the rename that publishes a file raises, or the writer raises halfway through its
temporary file (as ``write`` does when the disk fills), so the tests run anywhere, as root too.
"""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from splatkit import io as atomic_io
from splatkit.change.cache import StageCache, save_array, save_masks
from splatkit.datasets.images import save_image, save_mask
from splatkit.errors import DiskError
from splatkit.io import write_json_atomic
from splatkit.masks import CandidateMasks

#: (errno, words the message must hold): what to do about each failure.
FAILURES = {errno.ENOSPC: "free space", errno.EACCES: "make it writable", errno.EROFS: "read-only disk"}


def _masks(value: float) -> CandidateMasks:
    a = np.full((2, 3, 4), value, np.float32)
    return CandidateMasks(feature_diff=a, feature=a, structure=a, combined=a)


def _writers(run):
    """Stage-file writers of a run (name -> write(version)): the stage cache's, the JSON writer, the mask PNG."""
    cache = StageCache(run)
    return {
        "rendered_inference.npy": lambda v: save_array(cache.dir / "rendered_inference.npy", np.full((2, 3), v)),
        "inference_masks.npz": lambda v: save_masks(cache.dir / "inference_masks.npz", _masks(v)),
        "candidates.json": lambda v: cache.done("candidates", f"key{v}", v),
        "metrics.json": lambda v: write_json_atomic(run / "metrics.json", {"miou": v}),
        "test_000.png": lambda v: save_mask(run / "masks" / "binary" / "test_000.png", np.eye(3) * v > 0),
        "grid.png": lambda v: save_image(run / "grid.png", np.full((2, 2, 3), v / 2)),
    }


def _snapshot(run) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def _fail_on(monkeypatch, name: str, code: int) -> None:
    """The rename publishing ``name`` fails with ``code``; every other rename works."""
    replace = os.replace

    def failing(src, dst, *args, **kwargs):
        if os.path.basename(dst) == name:
            raise OSError(code, os.strerror(code), str(src))
        return replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(atomic_io.os, "replace", failing)


#: Every file :func:`_writers` writes.
WRITTEN = ("rendered_inference.npy", "inference_masks.npz", "candidates.json", "metrics.json", "test_000.png",
           "grid.png")


@pytest.mark.parametrize("code", sorted(FAILURES))
@pytest.mark.parametrize("name", WRITTEN)
def test_failed_write_keeps_every_earlier_file_and_says_what_to_do(tmp_path, monkeypatch, name, code):
    run = tmp_path / "run"
    writers = _writers(run)
    for write in writers.values():  # a finished first run
        write(1)
    before = _snapshot(run)
    _fail_on(monkeypatch, name, code)
    with pytest.raises(DiskError) as err:
        writers[name](2)  # the re-run's write of this file fails
    message = str(err.value)
    assert name in message and str(run) in message, message
    assert FAILURES[code] in message and "run the same command again" in message, message
    assert isinstance(err.value.__cause__, OSError) and err.value.__cause__.errno == code
    assert _snapshot(run) == before, "a failed write changed or left a file"
    assert StageCache(run).hit("candidates", "key1")


def test_disk_filling_up_mid_write_removes_the_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "cache" / "rendered_inference.npy"
    save_array(path, np.zeros(3))
    before = path.read_bytes()

    def half_then_full(file, array, *args, **kwargs):
        with open(file, "wb") as f:
            f.write(b"\x93NUMPY half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("splatkit.change.cache.np.save", half_then_full)
    with pytest.raises(DiskError, match="rendered_inference.npy.*free space"):
        save_array(path, np.ones(3))
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["rendered_inference.npy"]


def test_unwritable_folder_is_named(tmp_path, monkeypatch):
    def no_mkdir(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(atomic_io.Path, "mkdir", no_mkdir)
    with pytest.raises(DiskError, match=r"cannot write .*report\.json: Permission denied; the folder cannot be"):
        write_json_atomic(tmp_path / "new" / "report.json", {"a": 1})


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder(tmp_path):
    path = tmp_path / "metrics.json"
    write_json_atomic(path, {"a": 1})
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(DiskError, match="make it writable"):
            write_json_atomic(path, {"a": 2})
    finally:
        tmp_path.chmod(0o755)
    assert json.loads(path.read_text()) == {"a": 1}


def test_keep_suffix_writes_through_a_hidden_name_with_the_suffix(tmp_path):
    """Writers that pick the format from the suffix get it; the name is hidden, and a failed write leaves
    neither it nor a changed file."""
    target = tmp_path / "figure.png"
    with atomic_io.atomic_output(target, keep_suffix=True) as tmp:
        assert tmp.parent == tmp_path and tmp.name == ".figure.tmp.png"
        tmp.write_bytes(b"png")
    assert target.read_bytes() == b"png" and [p.name for p in tmp_path.iterdir()] == ["figure.png"]
    with pytest.raises(RuntimeError), atomic_io.atomic_output(target, keep_suffix=True) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("the writer failed")
    assert target.read_bytes() == b"png" and [p.name for p in tmp_path.iterdir()] == ["figure.png"]
