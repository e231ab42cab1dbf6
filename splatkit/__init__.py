"""splatkit: find what changed in a scene between two photo captures, with a change-aware 3D Gaussian Splatting.

The MV-3DCD method (CVPR 2025) as a library::

    import splatkit
    result = splatkit.detect("before/", "after/", out="runs/mine")   # raw photos: registered first
    result.maps.binary                                               # (B, H, W) final masks

Public names are loaded on first use, so ``import splatkit`` is quick and sets nothing in the
process environment. Image layout everywhere in the public API: (H, W, 3) float32 RGB in [0, 1];
masks (H, W) float32; batches (B, H, W[, 3]).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Public name -> module that defines it.
_EXPORTS = {
    "Camera": "splatkit.cameras",
    "Gaussians": "splatkit.gaussians",
    "Instance": "splatkit.datasets.paslcd",
    "View": "splatkit.datasets.paslcd",
    "load_instance": "splatkit.datasets.paslcd",
    "DetectConfig": "splatkit.change",
    "RegistrationConfig": "splatkit.change",
    "ChangeMaps": "splatkit.change",
    "Pipeline": "splatkit.change",
    "render_masks": "splatkit.change",
    "render_views": "splatkit.change",
    "detect": "splatkit.api",
    "DetectResult": "splatkit.api",
    "rasterize": "splatkit.raster",
    "evaluate_masks": "splatkit.eval",
    "summarize": "splatkit.eval",
    "register": "splatkit.sfm",
    "SplatkitError": "splatkit.errors",
    "ConfigError": "splatkit.errors",
    "InputError": "splatkit.errors",
    "MissingInputError": "splatkit.errors",
    "DiskError": "splatkit.errors",
}
_OPTIONAL = {"view": "splatkit.viewer", "batch": "splatkit.batching", "sweep": "splatkit.batching"}

__all__ = [
    "Camera", "ChangeMaps", "ConfigError", "DetectConfig", "DetectResult", "DiskError", "Gaussians", "InputError",
    "Instance", "MissingInputError", "Pipeline", "RegistrationConfig", "SplatkitError", "View", "__version__",
    "batch", "detect", "evaluate_masks", "load_instance", "rasterize", "register", "render_masks", "render_views",
    "summarize", "sweep", "view",
]

if TYPE_CHECKING:
    from splatkit.api import DetectResult, detect
    from splatkit.cameras import Camera
    from splatkit.change import ChangeMaps, DetectConfig, Pipeline, RegistrationConfig, render_masks, render_views
    from splatkit.datasets.paslcd import Instance, View, load_instance
    from splatkit.errors import ConfigError, DiskError, InputError, MissingInputError, SplatkitError
    from splatkit.eval import evaluate_masks, summarize
    from splatkit.gaussians import Gaussians
    from splatkit.raster import rasterize
    from splatkit.sfm import register


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name) or _OPTIONAL.get(name)
    if module is None:
        raise AttributeError(f"module 'splatkit' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
