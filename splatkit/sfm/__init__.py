"""Structure-from-motion with pycolmap: poses for two raw photo folders in one frame.

MV-3DCD (Sec. 3.1-3.2) reconstructs the *reference* capture with COLMAP and then registers the
*inference* capture into that same reconstruction, so both sets share a frame while the
reference poses (and thus the reference 3DGS) never depend on the changed scene. This module does
exactly that with pycolmap (>= 4):

1. stage the images under their instance names (inference names contain ``test``),
2. SIFT extraction (CPU) and matching of *all* images in one database
   (exhaustive | sequential | vocabtree),
3. mapping restricted to the reference images: incremental SfM, or also global SfM (``mapper="auto"``), the
   model with more registered images kept, the global one on a tie (incremental SfM can bend around a
   360-degree loop it fails to close), and a warning when the two disagree by more than a degree,
4. a second incremental-mapping pass started from that model with ``fix_existing_frames`` and the
   reference cameras held constant: inference images get registered (PnP + bundle adjustment of
   their own poses) but cannot move a reference pose or intrinsic,
5. 3D points seen by fewer than two reference images are dropped (they may lie on objects that
   only exist after the change and would seed the *reference* 3DGS with them),
6. undistortion to PINHOLE and a PASLCD-layout instance folder (``images/``, ``sparse/0/``,
   ``registration.json``), written atomically.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from .align import align_to_reference
from .cameras import camera_groups
from .inputs import _image_sizes, _list_images, instance_names, stage_photo
from .report import ImageReport, RegistrationResult, _check_outcome, _say, _summarise, _write_report
from .stages import (
    MAPPERS,
    MATCHERS,
    _extract,
    _map_reference,
    _match,
    _prune_inference_points,
    _quiet_colmap,
    _reference_drift,
    _register_inference,
    _reports,
    _undistort,
    _verified_inliers,
)

__all__ = [
    "MAPPERS",
    "MATCHERS",
    "ImageReport",
    "RegistrationResult",
    "align_to_reference",
    "instance_names",
    "register",
]


def register(
    ref_images,
    inf_images,
    out,
    *,
    matcher: str = "exhaustive",
    mapper: str = "incremental",
    camera_model: str = "SIMPLE_RADIAL",
    camera_sharing: str = "auto",
    progress: bool = True,
    max_features: int = 8192,
    vocab_tree: str | None = None,
    num_threads: int = -1,
    seed: int = 0,
    mapper_tries: int = 3,
    keep_size: bool = False,
    overwrite: bool = False,
) -> RegistrationResult:
    """Reconstruct ``ref_images``, register ``inf_images`` into it, write a PASLCD instance at ``out``.

    Parameters
    ----------
    ref_images, inf_images : str or Path
        Folders of photos before and after the change (``.png .jpg ...``; other files ignored).
    out : str or Path
        Instance folder to create (``images/``, ``sparse/0/`` PINHOLE, ``registration.json``).
    matcher : {"exhaustive", "sequential", "vocabtree"}
        Pair selection (vocabtree needs ``vocab_tree``, a COLMAP vocabulary tree file).
    mapper : {"auto", "incremental", "global"}
        Reference reconstruction: COLMAP's incremental mapper, its global mapper (GLOMAP), or both with
        the model with more registered reference images kept, the global one on a tie; their median
        rotation disagreement is reported (and warned about above one degree) in ``registration.json``.
    camera_model : str
        COLMAP model estimated before undistortion (``SIMPLE_RADIAL``, ``OPENCV``, ``PINHOLE`` ...).
    camera_sharing : {"auto", "single", "per_image"}
        Which photos of a set share one camera model: ``"auto"`` the photos of one size taken with one
        camera (EXIF make, model and focal length; size alone without EXIF), ``"single"`` all photos of a
        set (one size needed), ``"per_image"`` none. Photos that share a camera undistort to one size.
    progress : bool
        Print stage progress to stderr.
    max_features : int
        SIFT features per image.
    num_threads : int
        -1 uses all cores.
    seed : int
        RANSAC / mapper seed, for repeatable runs.
    mapper_tries : int
        Incremental reference mapping attempts (seeds ``seed, seed + 1, ...``) while some reference image is
        unregistered.
    keep_size : bool
        Undistorted images keep the input size (else COLMAP crops to valid pixels).
    overwrite : bool
        Replace an existing ``out``.

    Returns
    -------
    RegistrationResult

    Raises
    ------
    FileNotFoundError
        A folder is missing.
    ValueError
        Too few or unreadable images, mixed sizes with ``camera_sharing="single"``, a reference set that does
        not reconstruct, no inference image registered, or ``out`` exists without ``overwrite``.
    """
    import pycolmap

    out = Path(out)
    if matcher not in MATCHERS:
        raise ValueError(f"unknown matcher {matcher!r}; choose one of {', '.join(MATCHERS)}")
    if mapper not in MAPPERS:
        raise ValueError(f"unknown mapper {mapper!r}; choose one of {', '.join(MAPPERS)}")
    if matcher == "vocabtree" and not (vocab_tree and Path(vocab_tree).is_file()):
        # checked again by the matcher; here so a long extraction is not wasted first
        raise FileNotFoundError(
            f"--matcher vocabtree needs a vocabulary tree file (--vocab-tree PATH), got {vocab_tree!r}")
    if out.exists() and not overwrite:
        raise ValueError(f"output folder {out} already exists; choose another --out or pass --overwrite")
    if camera_sharing not in ("auto", "single", "per_image"):
        raise ValueError(f"unknown camera_sharing {camera_sharing!r}; choose auto, single or per_image")
    ref_paths, inf_paths = _list_images(ref_images, "reference"), _list_images(inf_images, "inference")
    groups = {which: camera_groups(_image_sizes(paths, which), camera_sharing, which)
              for paths, which in ((ref_paths, "reference"), (inf_paths, "inference"))}
    names = instance_names(ref_paths, inf_paths)
    ref = [names[p] for p in ref_paths]
    inf = [names[p] for p in inf_paths]
    pycolmap.set_random_seed(seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.sfm.", dir=out.parent))
    timings: dict[str, float] = {}
    try:
        staged = work / "input"
        staged.mkdir()
        for src, name in names.items():
            stage_photo(src, staged / name)
        db = work / "database.db"
        with _quiet_colmap(2):
            t = time.perf_counter()
            for label in ("reference", "inference"):
                _extract(
                    db,
                    staged,
                    [[names[p] for p in group] for group in groups[label]],
                    camera_model=camera_model,
                    shared=camera_sharing != "per_image",
                    max_features=max_features,
                    num_threads=num_threads,
                    progress=progress,
                    label=label,
                )
            timings["extract"] = time.perf_counter() - t
            t = time.perf_counter()
            _say(progress, f"matching ({matcher}) {len(names)} images")
            _match(db, work, matcher, ref, inf, num_threads=num_threads, vocab_tree=vocab_tree)
            timings["match"] = time.perf_counter() - t
            t = time.perf_counter()
            ref_rec, ref_dir, mapping = _map_reference(
                db,
                staged,
                work,
                ref,
                mapper=mapper,
                num_threads=num_threads,
                seed=seed,
                tries=mapper_tries,
                progress=progress,
            )
            timings["map_reference"] = time.perf_counter() - t
            t = time.perf_counter()
            rec = _register_inference(
                db, staged, work, ref_rec, ref_dir, inf, num_threads=num_threads, seed=seed, progress=progress
            )
            timings["register_inference"] = time.perf_counter() - t
        drift = _reference_drift(ref_rec, rec)
        inliers = _verified_inliers(db)
        reports = _reports(rec, names, set(ref), inliers)
        _check_outcome(reports)
        n_pruned = _prune_inference_points(rec, set(ref))
        final_dir = work / "final_model"
        final_dir.mkdir()
        rec.write(final_dir)
        t = time.perf_counter()
        _say(progress, "undistorting to PINHOLE")
        inst = work / "instance"
        inst.mkdir()
        with _quiet_colmap(2):
            _undistort(rec, final_dir, staged, [r.name for r in reports if r.registered], inst, keep_size)
        timings["undistort"] = time.perf_counter() - t
        n_points = rec.num_points3D()
        _write_report(
            inst / "registration.json",
            reports,
            n_points,
            n_pruned,
            drift,
            timings,
            matcher=matcher,
            mapper=mapper,
            camera_model=camera_model,
            camera_sharing=camera_sharing,
            reference_mapping=mapping,
        )
        _replace_dir(inst, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = RegistrationResult(out, reports, n_points, timings, drift, mapping)
    _summarise(result, progress)
    return result


def _replace_dir(src: Path, dest: Path) -> None:
    """Move the finished ``src`` to ``dest``, replacing it only once ``src`` is complete."""
    if dest.exists():
        old = dest.with_name(f".{dest.name}.old.{os.getpid()}")
        os.replace(dest, old)
        os.replace(src, dest)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, dest)
