"""The pycolmap stages: extraction, matching, reference mapping, inference registration, undistortion."""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets.colmap import reconstruction_cameras
from .align import align_to_reference
from .report import ImageReport, _say

MATCHERS = ("exhaustive", "sequential", "vocabtree")
#: Reference mappers; ``auto`` runs both and keeps the better model (:func:`_model_rank`).
MAPPERS = ("auto", "incremental", "global")
#: ``auto`` warns when its two reference models differ by more than this median rotation (deg). On the
#: synthetic suite, where both were within 0.6 deg of the truth they agreed within 0.45 deg on 7 of 8
#: instances (Garden/Instance_2: 1.8); where one was off by 1-50 deg they disagreed by 1.7-40 deg.
DISAGREEMENT_WARN_DEG = 1.0
#: The two models are compared only when they share at least this fraction of the reference images.
MIN_COMPARED_FRACTION = 0.5

#: Minimum reference observations for a 3D point to be kept in the final model.
MIN_REF_OBSERVATIONS = 2

#: Sequential matching: each reference image is matched with this many following ones.
SEQUENTIAL_OVERLAP = 10


@contextlib.contextmanager
def _quiet_colmap(level: int):
    """Raise glog's threshold for the duration (COLMAP logs every step at INFO)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def _open_db(db: Path):
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        yield d
    finally:
        d.close()


def _extract(
    db: Path,
    images: Path,
    groups: list[list[str]],
    *,
    camera_model: str,
    shared: bool,
    max_features: int,
    num_threads: int,
    progress: bool,
    label: str,
) -> None:
    """SIFT features of every image in ``groups`` on the CPU, in chunks so progress can be shown.

    With ``shared``, the images of one group share one camera (the first chunk creates it, the
    later chunks reuse it); otherwise every image gets its own camera.
    """
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = num_threads
    opts.sift.max_num_features = max_features
    # Below COLMAP's 0.0067: low-texture or low-resolution captures keep more keypoints; large photos
    # are capped by max_num_features anyway.
    opts.sift.peak_threshold = 0.004
    chunk, done, total = 8, 0, sum(len(g) for g in groups)
    for names in groups if shared else [[n for g in groups for n in g]]:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
        for i in range(0, len(names), chunk):
            pycolmap.extract_features(
                db,
                images,
                image_names=names[i : i + chunk],
                camera_mode=mode,
                reader_options=reader,
                extraction_options=opts,
                device=pycolmap.Device.cpu,
            )
            if shared and i == 0:
                with _open_db(db) as d:
                    reader.existing_camera_id = d.read_image_with_name(names[0]).camera_id
            done += len(names[i : i + chunk])
            _say(progress, f"features: {label} {done}/{total}")


def _sequential_pairs(ref: list[str], inf: list[str]) -> list[tuple[str, str]]:
    """Reference images with their next ``SEQUENTIAL_OVERLAP``; inference with every reference and
    with their neighbours (plain name order would never pair the two sets)."""
    pairs = [(a, b) for i, a in enumerate(ref) for b in ref[i + 1 : i + 1 + SEQUENTIAL_OVERLAP]]
    pairs += [(a, b) for a in inf for b in ref]
    pairs += [(a, b) for i, a in enumerate(inf) for b in inf[i + 1 : i + 1 + SEQUENTIAL_OVERLAP]]
    return pairs


def _match(
    db: Path,
    work: Path,
    matcher: str,
    ref: list[str],
    inf: list[str],
    *,
    num_threads: int,
    vocab_tree: str | None,
) -> None:
    import pycolmap

    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = num_threads
    dev = pycolmap.Device.cpu
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=opts, device=dev)
    elif matcher == "sequential":
        pair_file = work / "pairs.txt"
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in _sequential_pairs(ref, inf)))
        pycolmap.match_image_pairs(
            db,
            matching_options=opts,
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_file)),
            device=dev,
        )
    elif matcher == "vocabtree":
        if not vocab_tree or not Path(vocab_tree).is_file():
            raise FileNotFoundError(
                f"--matcher vocabtree needs a vocabulary tree file (--vocab-tree PATH), got "
                f"{vocab_tree!r}; download one from https://demuc.de/colmap/ on a machine with "
                "network access, or use --matcher exhaustive (fine below ~300 images)"
            )
        pycolmap.match_vocabtree(
            db,
            matching_options=opts,
            device=dev,
            pairing_options=pycolmap.VocabTreePairingOptions(vocab_tree_path=str(vocab_tree)),
        )
    else:
        raise ValueError(f"unknown matcher {matcher!r}; choose one of {', '.join(MATCHERS)}")


def _mapper_options(names: list[str], num_threads: int, seed: int):
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.image_names = names
    o.num_threads = num_threads
    o.random_seed = seed
    o.multiple_models = False  # one frame for everything; a split capture is reported, not merged
    o.min_model_size = 3
    # Change-detection captures are small (PASLCD: 20-40 views, often low resolution): COLMAP's
    # defaults (100 inliers to start, 30 per new image, 16 deg initial triangulation angle) reject them.
    o.mapper.init_min_num_inliers = 30
    o.mapper.init_min_tri_angle = 4.0
    o.mapper.abs_pose_min_num_inliers = 15
    return o


def _verified_inliers(db: Path) -> dict[tuple[str, str], int]:
    """Inlier match count of every geometrically verified pair, keyed by both name orders."""
    import pycolmap

    with _open_db(db) as d:
        names = {im.image_id: im.name for im in d.read_all_images()}
        ids, geoms = d.read_two_view_geometries()
    out = {}
    for pid, g in zip(ids, geoms):
        a, b = (names[i] for i in pycolmap.pair_id_to_image_pair(pid))
        out[(a, b)] = out[(b, a)] = len(g.inlier_matches)
    return out


def _best_match(name: str, targets: set[str], inliers: dict[tuple[str, str], int]) -> int:
    return max((n for (a, b), n in inliers.items() if a == name and b in targets), default=0)


def _map_incremental(db: Path, images: Path, work: Path, ref: list[str], *, num_threads: int, seed: int,
                     tries: int, progress: bool):
    """Incremental mapping of the reference images only; the best of ``tries`` seeds (None if none).

    Incremental SfM on a few small images depends on the initial pair RANSAC picks, so a model that
    misses reference images is retried with the next seed (stopping as soon as all register).
    """
    import pycolmap

    best = None
    for k in range(tries):
        out = work / f"sparse_ref_{k}"
        out.mkdir()
        count = [0]

        def on_image(count=count, k=k):
            count[0] += 1
            _say(progress, f"mapping reference (incremental, try {k + 1}): {count[0] + 1}/{len(ref)} images registered")

        recs = pycolmap.incremental_mapping(
            db, images, out, _mapper_options(ref, num_threads, seed + k), next_image_callback=on_image
        )
        rec = max(recs.values(), key=lambda r: r.num_reg_images(), default=None)
        if rec is not None and (best is None or rec.num_reg_images() > best.num_reg_images()):
            best = rec
        if best is not None and best.num_reg_images() == len(ref):
            break
    return best


def _map_global(db: Path, images: Path, work: Path, ref: list[str], *, seed: int, progress: bool):
    """Global SfM (GLOMAP in COLMAP: rotation averaging, then global positioning and bundle adjustment) of
    the reference images only; None when it fails."""
    import pycolmap

    _say(progress, f"mapping reference (global): {len(ref)} images")
    out = work / "sparse_ref_global"
    out.mkdir()
    opts = pycolmap.GlobalPipelineOptions()
    opts.image_names = ref
    # One thread whatever the caller's count: with several, the same inputs and seed gave different
    # models from run to run (3.1 vs 58.7 deg on Playground/Instance_1); it takes seconds anyway.
    opts.num_threads = 1
    opts.random_seed = seed
    try:
        recs = pycolmap.global_mapping(db, images, out, opts)
    except Exception as err:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors; auto mode goes on without it
        _say(progress, f"global mapping failed: {err}")
        return None
    return max(recs.values(), key=lambda r: r.num_reg_images(), default=None)


def _model_rank(mapper: str, rec) -> tuple[int, int]:
    """Sort key, best first: more registered reference images, then the global model.

    On the synthetic suite (docs/DESIGN.md, "What the diagnostics taught") the global mapper registered every
    reference image of 17 of 20 instances, the incremental one of 11; where both registered all, the
    global model had the lower true rotation error on 8 of 11 instances, while incremental mapping bent
    around 360-degree loops it failed to close (1.2 deg on Lounge/Instance_1, 50 deg on
    Lounge/Instance_2). Reprojection errors do not tell them apart: the global pipeline filters its
    tracks harder, so its error is the lower one on every instance, right or wrong.
    """
    return -rec.num_reg_images(), 0 if mapper == "global" else 1


def _disagreement_deg(a, b, min_shared: int = 3) -> float | None:
    """Median rotation difference (deg) of the images two reconstructions share, after a Sim(3) alignment.

    None when they share fewer than ``min_shared`` images: a partial model agrees or disagrees with a
    whole one on its few images by chance (a 3-image fragment measured 179° against a right model).
    """
    cams_a, cams_b = (reconstruction_cameras(r, pinhole_part=True) for r in (a, b))
    if len({c.name for c in cams_a} & {c.name for c in cams_b}) < max(min_shared, 3):
        return None
    try:
        *_, errors = align_to_reference(cams_a, cams_b)
    except ValueError:  # degenerate centres
        return None
    return float(np.median([e["rotation_deg"] for e in errors.values()]))


def _map_reference(db: Path, images: Path, work: Path, ref: list[str], *, mapper: str = "incremental", num_threads: int,
                   seed: int, tries: int, progress: bool):
    """Reconstruct the reference images with ``mapper`` (``auto``: both, keep the better by :func:`_model_rank`,
    warn when they disagree by more than :data:`DISAGREEMENT_WARN_DEG`).

    Returns
    -------
    rec : pycolmap.Reconstruction
    model_dir : Path
        ``rec`` written to disk (the inference registration continues from it).
    summary : dict
        Per mapper tried: registered images and mean reprojection error (px); which was chosen; with both,
        their ``disagreement_deg`` and a ``warning`` when it is large.
    """
    if mapper not in MAPPERS:
        raise ValueError(f"unknown mapper {mapper!r}; choose one of {', '.join(MAPPERS)}")
    models = {}
    if mapper in ("auto", "incremental"):
        models["incremental"] = _map_incremental(db, images, work, ref, num_threads=num_threads, seed=seed,
                                                 tries=tries, progress=progress)
    if mapper in ("auto", "global"):
        models["global"] = _map_global(db, images, work, ref, seed=seed, progress=progress)
    usable = {k: r for k, r in models.items() if r is not None and r.num_reg_images() >= 2}
    summary: dict[str, Any] = {k: None if r is None else _model_summary(r) for k, r in models.items()}
    if not usable:
        inliers = _verified_inliers(db)
        pairs = sorted(
            {tuple(sorted(k)) for k, n in inliers.items() if k[0] in ref and k[1] in ref and n >= 30}
        )
        with _open_db(db) as d:
            kps = [d.num_keypoints_for_image(d.read_image_with_name(n).image_id) for n in ref]
        raise ValueError(
            f"the {len(ref)} reference images do not reconstruct: {int(np.median(kps))} SIFT features per image "
            f"(median), {len(pairs)} reference image pairs with >= 30 verified matches. Needed: overlapping views "
            "(each scene point in 3+ photos), textured surfaces, sideways camera motion rather than rotation on "
            "the spot, and sharp images; add more reference photos"
        )
    chosen = min(usable, key=lambda k: _model_rank(k, usable[k]))
    summary["chosen"] = chosen
    if len(usable) > 1:
        min_shared = math.ceil(MIN_COMPARED_FRACTION * len(ref))
        disagreement = _disagreement_deg(usable["incremental"], usable["global"], min_shared)
        summary["disagreement_deg"] = None if disagreement is None else round(disagreement, 3)
        if disagreement is None:
            summary["disagreement_note"] = (f"not compared: the models share fewer than {min_shared} of the "
                                            f"{len(ref)} reference images, or their centres are degenerate")
        _say(progress, "reference models: " + ", ".join(
            f"{k} {v['registered']}/{len(ref)} images, "
            + ("no 3D points" if v["reprojection_error_px"] is None else f"{v['reprojection_error_px']:.3f} px")
            for k, v in summary.items() if isinstance(v, dict)) + f" -> {chosen}")
        if disagreement is not None and disagreement > DISAGREEMENT_WARN_DEG:
            summary["warning"] = (
                f"the incremental and the global reference models disagree by {disagreement:.2f} deg (median "
                f"rotation after a Sim(3) alignment): at least one is wrong by about that much, which misaligns "
                "renders and change masks; more overlapping reference photos, or --mapper to force one")
            warnings.warn(summary["warning"], UserWarning, stacklevel=3)
    rec = usable[chosen]
    model_dir = work / "sparse_ref_best"
    model_dir.mkdir()
    rec.write(model_dir)
    return rec, model_dir, summary


def _register_inference(
    db: Path,
    images: Path,
    work: Path,
    ref_model,
    ref_model_dir: Path,
    inf: list[str],
    *,
    num_threads: int,
    seed: int,
    progress: bool,
):
    """Continue the reference model with the inference images, reference frames and cameras fixed."""
    import pycolmap

    ref_names = [im.name for im in ref_model.images.values() if im.has_pose]
    opts = _mapper_options(ref_names + inf, num_threads, seed)
    opts.fix_existing_frames = True
    opts.constant_cameras = {im.camera_id for im in ref_model.images.values()}
    count = [0]

    def on_image():
        count[0] += 1
        _say(progress, f"registering inference: {count[0]} images registered")

    out = work / "sparse_all"
    out.mkdir()
    recs = pycolmap.incremental_mapping(
        db, images, out, opts, input_path=ref_model_dir, next_image_callback=on_image
    )
    if not recs:
        return pycolmap.Reconstruction(str(ref_model_dir))
    return max(recs.values(), key=lambda r: r.num_reg_images())


def _center(image) -> np.ndarray:
    return np.asarray(image.projection_center(), dtype=np.float64)


def _reference_drift(before, after) -> float:
    by_name = {im.name: im for im in after.images.values() if im.has_pose}
    d = [
        np.linalg.norm(_center(im) - _center(by_name[im.name]))
        for im in before.images.values()
        if im.has_pose and im.name in by_name
    ]
    return float(max(d, default=0.0))


def _model_summary(rec) -> dict[str, Any]:
    """Registered images and mean reprojection error (px; None for a model without 3D points) of a model."""
    error = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() > 0 else math.nan
    return {"registered": rec.num_reg_images(),
            "reprojection_error_px": round(error, 4) if math.isfinite(error) else None}


def _image_stats(rec, image) -> tuple[int, float | None]:
    """(number of 2D-3D correspondences, mean reprojection error in px or None without any) of a registered image."""
    pts = [p for p in image.points2D if p.has_point3D()]
    if not pts:
        return 0, None
    xy = np.array([p.xy for p in pts], dtype=np.float64)
    xyz = np.array([rec.points3D[p.point3D_id].xyz for p in pts], dtype=np.float64)
    proj = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * xyz, check_cheirality=False)
    return len(pts), float(np.linalg.norm(proj - xy, axis=1).mean())


def _prune_inference_points(rec, ref_names: set[str]) -> int:
    """Delete points with fewer than ``MIN_REF_OBSERVATIONS`` reference observations; returns how many."""
    is_ref = {i: im.name in ref_names for i, im in rec.images.items()}
    doomed = [
        pid
        for pid, p in rec.points3D.items()
        if sum(is_ref[el.image_id] for el in p.track.elements) < MIN_REF_OBSERVATIONS
    ]
    for pid in doomed:
        rec.delete_point3D(pid)
    return len(doomed)


def _reports(rec, names: dict[Path, str], ref_set: set[str], inliers: dict) -> list[ImageReport]:
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    registered = set(by_name)
    reports = []
    for src, name in names.items():
        which = "reference" if name in ref_set else "inference"
        if name in by_name:
            n, err = _image_stats(rec, by_name[name])
            reports.append(ImageReport(name, which, True, n, err, str(src)))
        else:
            best = _best_match(name, registered, inliers)
            note = (
                "no verified matches with any registered image (does it show the same scene?)"
                if best == 0
                else f"only {best} verified matches with a registered image; too few 2D-3D inliers for a pose"
            )
            reports.append(ImageReport(name, which, False, None, None, str(src), note))
    return reports


def _undistort(rec, model_dir: Path, images: Path, names: list[str], dest: Path, keep_size: bool) -> None:
    """Undistort the registered images and the model to PINHOLE into ``dest/{images,sparse/0}``.

    COLMAP crops to the valid pixels by default (a 256x144 image may become 255x143); ``keep_size``
    pins the output scale to 1 so images stay pixel-aligned with masks drawn on the originals.
    """
    import pycolmap

    und = dest.parent / "undistorted"
    opts = pycolmap.UndistortCameraOptions()
    if keep_size:
        opts.min_scale = opts.max_scale = 1.0
    pycolmap.undistort_images(
        und, model_dir, images, image_names=names, output_type="COLMAP", undistort_options=opts
    )
    os.replace(und / "images", dest / "images")
    (dest / "sparse").mkdir()
    model = pycolmap.Reconstruction(str(und / "sparse"))
    (dest / "sparse" / "0").mkdir()
    model.write_text(dest / "sparse" / "0")
    shutil.rmtree(und)
