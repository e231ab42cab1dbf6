"""Per-view candidate masks under design variants, scored on a finished suite benchmark (no training).

    python benchmarks/scripts/candidate_variants.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, the cached render of
3DGS_ref at the inference poses (``cache/rendered_inference.npy``) is compared with the inference
photos again, and the per-view Feature Diff and F&S masks are scored (mIoU) for:

- the EfficientNet-Lite0 block that gives the features: every block of the stride-16 stages (5-7:
  80 channels, 8-10: 112 channels; 10 is splatkit's) and two of the stride-32 stage (12, 14);
- M_S computed at the photos' full resolution (3DGS_ref rendered there, SSIM there, the mask
  area-pooled to the run's resolution and cut at 0.5) instead of at the run's resolution.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from _results import baseline_and_fs_miou, cached_inference, inference_miou, variant_table_main

from splatkit.change import render_views
from splatkit.datasets.paslcd import load_instance
from splatkit.features import EfficientNetLite0Extractor, _resolve_efficientnet_weights
from splatkit.gaussians import Gaussians
from splatkit.masks import THRESHOLD, candidate_masks, structure_mask

BLOCKS = (5, 6, 7, 8, 9, 10, 12, 14)
#: The block splatkit uses (``EfficientNetLite0Extractor.block``).
SPLATKIT_BLOCK = EfficientNetLite0Extractor.block


def scores(run: Path, instance_dir: Path, extractors: dict[int, EfficientNetLite0Extractor]) -> dict[str, float]:
    rendered, real, instance = cached_inference(run, instance_dir)
    n, h, w, _ = rendered.shape
    out = {}
    by_block = {block: candidate_masks(rendered, real, extractor) for block, extractor in extractors.items()}
    for block, masks in by_block.items():
        out.update(baseline_and_fs_miou(masks, instance, f"block {block}"))
    full = load_instance(instance_dir)
    rendered_full, _, _ = render_views(Gaussians.load_ply(run / "cache" / "reference.ply"),
                                       [v.camera for v in full.inference])
    structure_full = np.stack([structure_mask(rendered_full[i], full.inference[i].image(), seed=i) for i in range(n)])
    pooled = F.interpolate(torch.from_numpy(structure_full)[:, None], size=(h, w), mode="area")[:, 0].numpy()
    feature = by_block[SPLATKIT_BLOCK].feature
    out["F&S, M_S at full resolution"] = inference_miou((feature >= THRESHOLD) & (pooled >= THRESHOLD), instance)
    return out


def main(argv: list[str]) -> int:
    weights = _resolve_efficientnet_weights(None)
    extractors = {b: EfficientNetLite0Extractor(weights, block=b) for b in BLOCKS}
    return variant_table_main(argv, __doc__, Path(__file__).name, "cache/rendered_inference.npy",
                              partial(scores, extractors=extractors))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
