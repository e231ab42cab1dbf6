"""Per-view candidate masks under feature-extractor variants, scored on a finished suite (no training).

    python benchmarks/scripts/feature_variants.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, the cached render of
3DGS_ref at the inference poses is compared with the inference photos again with EfficientNet-Lite0
block 10 features post-processed in several ways, and the per-view Feature Diff and F&S masks are
scored (mIoU):

- the network input side (384, 518 = splatkit's, 768 pixels);
- features L2-normalised per grid cell before the difference (a per-location cosine-like distance
  that ignores how strongly a cell responds, e.g. to brighter light);
- test-time horizontal flip (features of the mirrored image mirrored back and averaged);
- a hypercolumn of blocks 7 and 10 (both at stride 16, each L2-normalised).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch
import torch.nn.functional as F
from _results import baseline_and_fs_miou, cached_inference, variant_table_main

from splatkit.features import INPUT_SIZE, EfficientNetLite0Extractor, _resolve_efficientnet_weights
from splatkit.masks import candidate_masks


@dataclass(eq=False)
class Variant:
    """A feature extractor built from EfficientNet-Lite0 extractors and a post-processing step."""

    name: str
    features: Callable[[torch.Tensor], torch.Tensor]
    input_size: int = INPUT_SIZE

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        return self.features(images)


def _unit(f: torch.Tensor) -> torch.Tensor:
    return F.normalize(f, dim=1)


def _flip_mean(extract: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: 0.5 * (extract(x) + extract(x.flip(-1)).flip(-1))


def variants(weights: Path) -> list[Variant]:
    base = EfficientNetLite0Extractor(weights)
    block7 = EfficientNetLite0Extractor(weights, block=7)
    return [
        Variant("block 10, 518 (splatkit)", base),
        Variant("input 384", EfficientNetLite0Extractor(weights, input_size=384)),
        Variant("input 768", EfficientNetLite0Extractor(weights, input_size=768)),
        Variant("L2 per cell", lambda x: _unit(base(x))),
        Variant("flip mean", _flip_mean(base)),
        Variant("L2 per cell + flip mean", _flip_mean(lambda x: _unit(base(x)))),
        Variant("blocks 7+10, L2 each", lambda x: torch.cat([_unit(block7(x)), _unit(base(x))], dim=1)),
    ]


def scores(run: Path, instance_dir: Path, extractors: list[Variant]) -> dict[str, float]:
    rendered, real, instance = cached_inference(run, instance_dir)
    out = {}
    for variant in extractors:
        out.update(baseline_and_fs_miou(candidate_masks(rendered, real, variant), instance, variant.name))
    return out


def main(argv: list[str]) -> int:
    return variant_table_main(argv, __doc__, Path(__file__).name, "cache/rendered_inference.npy",
                              partial(scores, extractors=variants(_resolve_efficientnet_weights(None))))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
