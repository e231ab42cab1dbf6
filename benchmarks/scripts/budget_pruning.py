"""3DGS_ref PSNR on the training views during a capped reference fit, per pruning variant.

Usage: ``python benchmarks/scripts/budget_pruning.py DOWNSCALE STEPS VARIANTS`` with VARIANTS a
comma-separated subset of ``base,noscreen,noworld,nosize,noreset,nocap``; e.g.
``python benchmarks/scripts/budget_pruning.py 2 5000 base,nosize`` (results:
``benchmarks/results/budget_pruning.md``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from splatkit.change import DetectConfig, reference_extent, train_views
from splatkit.datasets.paslcd import load_instance
from splatkit.gaussians import Gaussians
from splatkit.train import TrainConfig, evaluate, fit

INSTANCE = "datasets/synth-paslcd/Cantina/Instance_1"
LOGGED_STEPS = (2900, 3400)
VARIANTS = {
    "base": {},
    "noscreen": {"max_screen_size": 1e9},
    "noworld": {"max_world_size": 1e9},
    "nosize": {"max_screen_size": 1e9, "max_world_size": 1e9},
    "noreset": {"opacity_reset_every": 10**9},
    "nocap": {"max_gaussians": None},
}


def psnr_trace(init: Gaussians, views, config: TrainConfig, extent: float) -> dict[int, tuple[float, int]]:
    """``{step: (PSNR on every 4th view, Gaussian count)}`` every 1000 steps and at LOGGED_STEPS."""
    trace: dict[int, tuple[float, int]] = {}

    def record(step, g, _loss):
        if step % 1000 == 0 or step in LOGGED_STEPS:
            trace[step] = round(evaluate(g.detach(), views[::4])["psnr"], 2), len(g)

    fit(init, views, config, extent=extent, progress=False, callback=record)
    return trace


def main(downscale: float, steps: int, variants: list[str]) -> None:
    instance = load_instance(INSTANCE, downscale=downscale)
    views = train_views(instance.reference)
    init = Gaussians.from_points(instance.points, instance.colors, sh_degree=3)
    base = DetectConfig(ref_iterations=steps).resolved(instance).train_config("reference")
    for name in variants:
        start = time.perf_counter()
        trace = psnr_trace(init, views, replace(base, **VARIANTS[name]), reference_extent(instance))
        print(name, f"{time.perf_counter() - start:.0f}s", trace, flush=True)


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]), sys.argv[3].split(","))
