"""``splatkit register``: poses for two raw photo folders (pycolmap SfM) as a PASLCD instance."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "register",
        help="reconstruct the reference photos and register the inference photos into them (pycolmap)",
        description="Structure-from-motion for raw photos: SIFT features, matching, incremental mapping of the "
        "reference images, then registration of the inference images into that model with the reference poses "
        "held fixed, undistortion to PINHOLE. Writes a PASLCD-layout instance (images/ with inference names "
        "containing 'test', sparse/0/, registration.json) that the rest of splatkit reads unchanged. "
        "Unregistered images are listed and left out.",
    )
    p.add_argument("--ref-images", required=True, help="folder of reference (before) photos")
    p.add_argument("--inf-images", required=True, help="folder of inference (after) photos")
    p.add_argument("--out", required=True, help="instance folder to write")
    p.add_argument(
        "--matcher",
        choices=["exhaustive", "sequential", "vocabtree"],
        default="exhaustive",
        help="image pairs to match (default: %(default)s; sequential for videos, vocabtree for 300+ images)",
    )
    p.add_argument(
        "--mapper",
        choices=["auto", "incremental", "global"],
        default="incremental",
        help="reference reconstruction: COLMAP's incremental (default) or global (GLOMAP) mapper, or auto: both, "
        "keeping the model with more registered reference images, the global one on a tie, and warning when the "
        "two disagree by more than 1 deg",
    )
    p.add_argument(
        "--vocab-tree", default=None, help="COLMAP vocabulary tree file (needed by --matcher vocabtree)"
    )
    p.add_argument(
        "--camera-model",
        default="SIMPLE_RADIAL",
        help="COLMAP camera model estimated before undistortion (default: %(default)s; e.g. OPENCV, PINHOLE)",
    )
    p.add_argument(
        "--camera-sharing",
        choices=["auto", "single", "per_image"],
        default="auto",
        help="which photos share one camera model: auto (default: photos of one size from one camera, by EXIF), "
        "single (all photos of a set; one size needed) or per_image",
    )
    p.add_argument(
        "--max-features", type=int, default=8192, help="SIFT features per image (default: %(default)s)"
    )
    p.add_argument(
        "--keep-size",
        action="store_true",
        help="undistorted images keep the input size (default: crop to valid pixels, as COLMAP does)",
    )
    p.add_argument("--threads", type=int, default=-1, help="CPU threads (default: all)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--no-progress", action="store_true", help="print only the summary")
    p.set_defaults(func=handler)
    return p


def handler(args) -> int:
    from splatkit.sfm import register

    result = register(
        args.ref_images,
        args.inf_images,
        args.out,
        matcher=args.matcher,
        mapper=args.mapper,
        camera_model=args.camera_model,
        camera_sharing=args.camera_sharing,
        progress=not args.no_progress,
        max_features=args.max_features,
        vocab_tree=args.vocab_tree,
        num_threads=args.threads,
        seed=args.seed,
        keep_size=args.keep_size,
        overwrite=args.overwrite,
    )
    print(f"{'image':<32} {'set':<10} {'registered':<10} {'inliers':>7} {'reproj px':>9}")
    for r in result.reports:
        inl = "-" if r.n_inliers is None else str(r.n_inliers)
        err = "-" if r.reprojection_error is None else f"{r.reprojection_error:.3f}"
        print(f"{r.name:<32} {r.set:<10} {'yes' if r.registered else 'NO':<10} {inl:>7} {err:>9}")
    skipped = result.unregistered("all")
    if skipped:
        print(f"skipped {len(skipped)} unregistered image(s): {', '.join(skipped)} (see registration.json)")
    print(
        f"wrote {result.instance_dir}: {len(result.reports) - len(skipped)} posed images, {result.n_points} points"
    )
    return 0
