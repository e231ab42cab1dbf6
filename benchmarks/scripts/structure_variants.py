"""Per-view structure-aware masks under photometric and blur variants, scored on a finished suite.

    python benchmarks/scripts/structure_variants.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, M_S = 1(SSIM <= 0.5) is
computed again between the cached render of 3DGS_ref at the inference poses and the inference
photo with the photo prepared in other ways, and multiplied with the cached M_F (no training):

- the authors' seeded 3x3 blur (splatkit), and no blur at all;
- the blur matched per view: the Gaussian sigma (0, 0.5, 0.75, 1, 1.5, 2 or 3 px) whose blurred
  photo has the highest mean SSIM with the render (a render is smoother than a photo; how much
  varies per view);
- the render's colours matched to the photo before the SSIM: per channel, an affine map fitted by
  least squares on the 80% best-fitting pixels (three rounds), or a smooth gain field (ratio of
  the Gaussian-blurred photo and render, sigma 1/8 of the width) for shading that varies over
  the image (the other lighting of Instance_2).

Per variant: per-view F&S mIoU, and the fractions of unchanged / changed pixels M_S marks.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from _results import cached_inference, changed_pixels, inference_miou, variant_table_main
from scipy.ndimage import gaussian_filter

from splatkit.masks import THRESHOLD, blur_sigma, gaussian_blur3, ssim_map

MATCHED_SIGMAS = (0.0, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    return image if sigma == 0 else gaussian_filter(image, (sigma, sigma, 0), mode="mirror")


def affine_colours(rendered: np.ndarray, real: np.ndarray, rounds: int = 3, keep: float = 0.8) -> np.ndarray:
    """(H, W, 3) render with each channel mapped by the affine fit to the photo (trimmed least squares)."""
    out = np.empty_like(rendered)
    for c in range(3):
        x, y = rendered[..., c].ravel(), real[..., c].ravel()
        inliers = np.ones(x.shape, bool)
        for _ in range(rounds):
            a, b = np.polyfit(x[inliers], y[inliers], 1)
            residual = np.abs(a * x + b - y)
            inliers = residual <= np.quantile(residual, keep)
        out[..., c] = a * rendered[..., c] + b
    return out.clip(0.0, 1.0)


def gain_field(rendered: np.ndarray, real: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) render times the smooth per-channel gain blur(photo) / blur(render)."""
    eps = 1e-3
    gain = (_blur(real, sigma) + eps) / (_blur(rendered, sigma) + eps)
    return (rendered * gain).clip(0.0, 1.0)


def structure_masks(rendered: np.ndarray, real: np.ndarray) -> dict[str, np.ndarray]:
    """{variant: (B, H, W) bool M_S} for (B, H, W, 3) renders and photos; view k seeds the blur with k."""
    width = rendered.shape[2]
    per_view: dict[str, Callable[[np.ndarray, np.ndarray, int], np.ndarray]] = {
        "authors' 3x3 blur (splatkit)": lambda r, p, k: ssim_map(r, gaussian_blur3(p, blur_sigma(k))),
        "no blur": lambda r, p, k: ssim_map(r, p),
        "blur matched per view": lambda r, p, k: max(
            (ssim_map(r, _blur(p, s)) for s in MATCHED_SIGMAS), key=lambda m: float(m.mean())),
        "affine colour match + 3x3 blur": lambda r, p, k: ssim_map(
            affine_colours(r, p), gaussian_blur3(p, blur_sigma(k))),
        "gain field match + 3x3 blur": lambda r, p, k: ssim_map(
            gain_field(r, p, width / 8), gaussian_blur3(p, blur_sigma(k))),
    }
    return {name: np.stack([ssim(r, p, k) <= THRESHOLD for k, (r, p) in enumerate(zip(rendered, real))])
            for name, ssim in per_view.items()}


def scores(run: Path, instance_dir: Path) -> dict[str, float]:
    rendered, real, instance = cached_inference(run, instance_dir)
    feature = np.load(run / "cache" / "inference_masks.npz")["feature"]
    changed = changed_pixels(instance)
    out = {}
    for name, m_s in structure_masks(rendered, real).items():
        out[f"F&S mIoU, {name}"] = inference_miou((feature * m_s) >= THRESHOLD, instance)
        out[f"M_S unchanged marked, {name}"] = float(m_s[~changed].mean())
        out[f"M_S changed marked, {name}"] = float(m_s[changed].mean())
    return out


def main(argv: list[str]) -> int:
    return variant_table_main(argv, __doc__, Path(__file__).name, "cache/inference_masks.npz", scores,
                              value="value")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
