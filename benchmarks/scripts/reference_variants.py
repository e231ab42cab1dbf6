"""How well 3DGS_ref renders the inference views under other reference-training settings.

    python benchmarks/scripts/reference_variants.py datasets/synth-paslcd OUT.md Scene/Instance_k ...

For each named instance, 3DGS_ref is trained again at the synthetic suite's settings (half
resolution, 1500 steps, at most 30 000 Gaussians, interpolated initial points: the README's
``splatkit bench suite`` command) and with one setting changed: SH degree 0, a budget of one
Gaussian per pixel (8160), twice the steps. Per variant: PSNR on the reference (training) views,
PSNR at the inference poses over the pixels the ground truth calls unchanged, the fraction of
those M_S marks, and the per-view Feature Diff / F&S mIoU. The structure-aware mask can only be
as selective as the second PSNR allows; the question is whether the reference's training
settings move it.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from _results import baseline_and_fs_miou, changed_pixels, psnr, write_result

from splatkit.change import DetectConfig, compare, fit_reference, render_views
from splatkit.datasets.paslcd import load_instance
from splatkit.features import get_extractor
from splatkit.masks import THRESHOLD
from splatkit.metrics import to_markdown

SUITE = DetectConfig(ref_iterations=1500, change_iterations=750, aug_iterations=500, max_gaussians=30_000)
VARIANTS = {
    "suite settings": SUITE,
    "SH degree 0": replace(SUITE, sh_degree=0),
    "8160 Gaussians": replace(SUITE, max_gaussians=8160),
    "3000 steps": replace(SUITE, ref_iterations=3000),
}


def rows(instance_dir: Path, extractor) -> list[dict]:
    instance = load_instance(instance_dir, downscale=2)
    real = np.stack([v.image() for v in instance.inference]).astype(np.float32)
    ref_real = np.stack([v.image() for v in instance.reference]).astype(np.float32)
    unchanged = ~changed_pixels(instance)
    out = []
    for name, config in VARIANTS.items():
        start = time.perf_counter()
        g = fit_reference(instance, config, progress=False)
        rendered, _, _ = render_views(g, [v.camera for v in instance.inference])
        ref_rendered, _, _ = render_views(g, [v.camera for v in instance.reference])
        masks = compare(rendered, real, config, extractor)
        row = {"instance": f"{instance_dir.parent.name}/{instance_dir.name}", "variant": name,
               "Gaussians": len(g.means), "seconds": round(time.perf_counter() - start),
               "PSNR reference views (dB)": psnr(ref_rendered, ref_real),
               "PSNR inference, unchanged (dB)": psnr(rendered, real, unchanged),
               "M_S unchanged marked": float((masks.structure >= THRESHOLD)[unchanged].mean()),
               **baseline_and_fs_miou(masks, instance, "mIoU")}
        print(row, flush=True)
        out.append(row)
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__)
        return 2
    suite, out, names = Path(argv[0]), Path(argv[1]), argv[2:]
    extractor = get_extractor(SUITE.features)
    df = pd.DataFrame([r for name in names for r in rows(suite / name, extractor)])
    mean = df.drop(columns=["instance"]).groupby("variant", sort=False).mean().reset_index()
    text = write_result(out, Path(__file__).name, argv,
                        f"Mean over {len(names)} instances:\n\n{to_markdown(mean.round(3))}\n\n"
                        f"## Per instance\n\n{to_markdown(df.round(3))}")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
