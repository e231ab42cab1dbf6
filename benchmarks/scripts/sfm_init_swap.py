"""Swap the initial point clouds of a true-pose and an SfM-pose instance (``sfm_init_diagnosis.md``).

    python benchmarks/scripts/sfm_init_swap.py Lounge/Instance_1 runs/sfm_detect_auto runs/sfm_init_swap

Writes ``OUT/<instance>/{sfm_poses_true_points, true_poses_sfm_points, sfm_plus_random}`` PASLCD
instances (images, gt_mask, sparse/0) from ``datasets/synth-paslcd/<instance>`` and the registered
``SFM_ROOT/<instance>``; the points move between frames with the Sim(3) that aligns the SfM cameras
to the true ones. Detect each with the suite settings to compare.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import open3d  # noqa: F401  (before pycolmap, see splatkit.datasets.colmap)

from splatkit.datasets.colmap import read_model, write_text_model
from splatkit.sfm.align import align_to_reference


def write_instance(dest: Path, images: Path, gt: Path, cameras, points, colors) -> None:
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    shutil.copytree(images, dest / "images")
    shutil.copytree(gt, dest / "gt_mask")
    write_text_model(dest / "sparse" / "0", cameras, points, colors)


def main(argv: list[str]) -> int:
    name, sfm_root, out = argv[0], Path(argv[1]), Path(argv[2])
    true_dir, sfm_dir = Path("datasets/synth-paslcd") / name, sfm_root / name
    truth, sfm = read_model(true_dir / "sparse" / "0"), read_model(sfm_dir / "sparse" / "0")
    scale, R, t, _ = align_to_reference(sfm.cameras, truth.cameras)  # true ~ scale R sfm + t
    registered = {c.name for c in sfm.cameras}
    lo, hi = np.percentile(sfm.points, 1, axis=0), np.percentile(sfm.points, 99, axis=0)
    extra = np.random.default_rng(0).uniform(lo, hi, size=(len(sfm.points), 3))
    variants = {
        "sfm_poses_true_points": (sfm_dir, sfm.cameras, (truth.points - t) @ R / scale, truth.colors),
        "true_poses_sfm_points": (true_dir, [c for c in truth.cameras if c.name in registered],
                                  scale * sfm.points @ R.T + t, sfm.colors),
        "sfm_plus_random": (sfm_dir, sfm.cameras, np.vstack([sfm.points, extra]),
                            np.vstack([sfm.colors, np.full((len(extra), 3), 128, np.uint8)])),
    }
    for variant, (src, cameras, points, colors) in variants.items():
        write_instance(out / name / variant, src / "images", true_dir / "gt_mask", cameras, points, colors)
        print(f"{out / name / variant}: {len(cameras)} cameras, {len(points)} points")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
