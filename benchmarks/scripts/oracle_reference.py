"""Per-view masks with a perfect reference render: what 3DGS_ref's render quality costs them.

    python benchmarks/scripts/oracle_reference.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output on a synthetic suite, the
generator's pre-change scene is ray-traced again at the inference poses under the reference
capture's lighting (``scene.json``), at the photos' size and brought to the run's size as the
loader does (8 bit, box filter): the render a flawless 3DGS_ref would give. Per-view Feature Diff
and F&S are computed with it and with 3DGS_ref's cached render, each with the authors' seeded 3x3
blur of the photo before the SSIM (splatkit) and without it. Also: PSNR over the unchanged pixels
(with the oracle only the change's cast shadows and, for Instance_2, the other lighting remain) and
the fraction of them M_S marks.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from _results import cached_inference, changed_pixels, inference_miou, psnr, variant_table_main
from PIL import Image

from splatkit.datasets.images import to_uint8
from splatkit.datasets.paslcd import load_instance
from splatkit.features import get_extractor
from splatkit.masks import THRESHOLD, candidate_masks, ssim_map
from splatkit.synth import rebuild_scene
from splatkit.synth.render import Tracer, render_image
from splatkit.synth.scene import Lighting


def oracle_renders(instance_dir: Path, size: tuple[int, int]) -> np.ndarray:
    """(B, H, W, 3) float32: the pre-change scene at the inference poses, reference lighting, ``size`` = (W, H)."""
    scene, meta = rebuild_scene(instance_dir)
    pre, lighting = Tracer(scene.pre, scene.sky), Lighting.from_json(meta["lighting"]["reference"])
    out = []
    for view in load_instance(instance_dir).inference:
        img = Image.fromarray(to_uint8(render_image(pre, lighting, view.camera).image))
        out.append(np.asarray(img.resize(size, Image.Resampling.BOX), np.float32) / 255.0)
    return np.stack(out)


def scores(run: Path, instance_dir: Path, extractor) -> dict[str, float]:
    rendered, real, instance = cached_inference(run, instance_dir)
    unchanged = ~changed_pixels(instance)
    out = {}
    for label, ren in (("3DGS_ref", rendered), ("oracle", oracle_renders(instance_dir, real.shape[2:0:-1]))):
        masks = candidate_masks(ren, real, extractor)
        no_blur = np.stack([ssim_map(r, p) <= THRESHOLD for r, p in zip(ren, real)])
        out[f"PSNR unchanged (dB), {label}"] = psnr(ren, real, unchanged)
        out[f"M_S unchanged marked, {label}"] = float((masks.structure >= THRESHOLD)[unchanged].mean())
        out[f"M_S unchanged marked, {label}, no blur"] = float(no_blur[unchanged].mean())
        out[f"FD mIoU, {label}"] = inference_miou(masks.feature_diff, instance)
        out[f"F&S mIoU, {label}"] = inference_miou(masks.combined >= THRESHOLD, instance)
        out[f"F&S mIoU, {label}, no blur"] = inference_miou(masks.feature * no_blur >= THRESHOLD, instance)
    return out


def main(argv: list[str]) -> int:
    extractor = get_extractor("efficientnet_lite0")
    return variant_table_main(argv, __doc__, Path(__file__).name, "cache/rendered_inference.npy",
                              lambda run, inst: scores(run, inst, extractor), value="value")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
