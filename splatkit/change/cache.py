"""The stage cache: stage outputs under ``RUN/cache`` with a stamp of the inputs they were made from.

A stage is skipped on re-run when its JSON stamp records the same key (configuration, upstream
stage, input fingerprint). Stage files are written to a temporary name and renamed, so an
interrupted run never leaves half a file that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from splatkit.datasets.paslcd import Instance, View
from splatkit.io import atomic_output, write_json_atomic
from splatkit.masks import CandidateMasks


def views_fingerprint(views: list[View], points: np.ndarray | None = None) -> str:
    """Hash of what a stage reads from views: names, file sizes and times, cameras (and points)."""
    h = hashlib.sha256()
    for view in views:
        st = os.stat(view.image_path)
        cam = view.camera
        h.update(f"{view.name}|{st.st_size}|{st.st_mtime_ns}|{cam.fx:.6g},{cam.fy:.6g},{cam.cx:.6g},"
                 f"{cam.cy:.6g},{cam.width}x{cam.height}|".encode())
        h.update(np.round(np.r_[cam.R.ravel(), cam.t], 9).tobytes())
    if points is not None:
        h.update(np.ascontiguousarray(points, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def instance_fingerprint(instance: Instance) -> str:
    """Hash of everything the pipeline reads from an instance."""
    return views_fingerprint(instance.reference + instance.inference, instance.points)


def stage_key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class StageCache:
    """Stage outputs under ``run/cache`` with a stamp file recording the key they were made with."""

    def __init__(self, run_dir: Path):
        self.dir = run_dir / "cache"
        self.dir.mkdir(parents=True, exist_ok=True)

    def _stamp(self, stage: str) -> Path:
        return self.dir / f"{stage}.json"

    def hit(self, stage: str, key: str, *files: Path) -> bool:
        stamp = self._stamp(stage)
        if not stamp.is_file() or not all(f.is_file() for f in files):
            return False
        return json.loads(stamp.read_text()).get("key") == key

    def done(self, stage: str, key: str, seconds: float) -> None:
        """Stamp ``stage`` as finished with ``key`` (atomic; :class:`~splatkit.errors.InputError` if unwritable)."""
        write_json_atomic(self._stamp(stage), {"key": key, "seconds": round(seconds, 2)})

    def seconds(self, stage: str) -> float | None:
        stamp = self._stamp(stage)
        return json.loads(stamp.read_text()).get("seconds") if stamp.is_file() else None


def save_array(path: Path, array: np.ndarray) -> None:
    """``np.save`` through a temporary file: a stage file is replaced, never written into (seeded caches
    share files by hard link, and an interrupted run must not leave half a file).

    Raises
    ------
    InputError
        The file cannot be written (a full disk, no permission); it and every other stage file keep
        their previous content.
    """
    with atomic_output(path, path.with_name(path.stem + ".tmp.npy")) as tmp:
        np.save(tmp, array)


def save_masks(path: Path, masks: CandidateMasks) -> None:
    """The candidate masks as one compressed ``.npz``, written like :func:`save_array`."""
    with atomic_output(path, path.with_name(path.stem + ".tmp.npz")) as tmp:
        np.savez_compressed(tmp, **{k: getattr(masks, k) for k in ("feature_diff", "feature", "structure",
                                                                  "combined")})


def load_masks(path: Path) -> CandidateMasks:
    with np.load(path) as data:
        return CandidateMasks(**{k: data[k] for k in data.files})



def targets_digest(targets: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(targets, dtype=np.float32).tobytes()).hexdigest()[:16]



__all__ = ["StageCache", "stage_key", "views_fingerprint", "instance_fingerprint", "save_array", "save_masks",
           "load_masks", "targets_digest"]
