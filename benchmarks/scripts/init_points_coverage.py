"""How close interpolated initial points lie to the true surfaces, and how much of them they cover.

    python benchmarks/scripts/init_points_coverage.py Lounge/Instance_1 runs/sfm_detect_auto

Loads the registered instance ``SFM_ROOT/<instance>`` at ``--downscale 2`` (the suite settings), computes
:func:`splatkit.init_points.interpolated_points` (all candidates, no cap), maps SfM's and the new points into
the true frame (Sim(3) of the cameras) and prints their median / 90th-percentile distance to the generator's
surface samples and the fraction of those samples with a point within 2% of the scene extent
(``sfm_init_diagnosis.md``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import open3d  # noqa: F401  (before pycolmap, see splatkit.datasets.colmap)
from scipy.spatial import cKDTree

from splatkit.datasets.colmap import read_model
from splatkit.datasets.paslcd import load_instance
from splatkit.init_points import interpolated_points
from splatkit.sfm.align import align_to_reference


def main(argv: list[str]) -> int:
    name, sfm_root = argv[0], Path(argv[1])
    sfm = load_instance(sfm_root / name, downscale=2)
    truth = read_model(Path("datasets/synth-paslcd") / name / "sparse" / "0")
    scale, R, t, _ = align_to_reference(sfm.cameras, truth.cameras)
    views = sfm.reference
    new, _ = interpolated_points(sfm.points, [v.camera for v in views], [v.image() for v in views],
                                 max_points=sys.maxsize)
    extent = np.ptp(truth.points, axis=0).max()
    to_true = lambda p: scale * p @ R.T + t  # noqa: E731
    print(f"{name}: {len(sfm.points)} SfM points, {len(new)} interpolated candidates")
    samples = cKDTree(truth.points)
    for label, pts in (("SfM", sfm.points), ("interpolated", new)):
        d, _ = samples.query(to_true(pts))
        print(f"{label:>13} distance to the surface samples / extent: median {np.median(d) / extent:.4f}, "
              f"90% {np.percentile(d, 90) / extent:.4f}")
    for label, pts in (("SfM", sfm.points), ("SfM + interp.", np.vstack([sfm.points, new]))):
        d, _ = cKDTree(to_true(pts)).query(truth.points)
        print(f"{label:>13} covers {np.mean(d < 0.02 * extent):.3f} of the surface samples within 2% of the extent")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
