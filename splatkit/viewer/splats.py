"""What the viewer draws for a model: splat arrays, colours per display mode, and boxes.

Pure numpy (no viser), so the colour rules are testable without a browser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from splatkit.change_instances import changed_mask
from splatkit.export import colormap_rgb, heatmap_gaussians
from splatkit.gaussians import SH_C0, Gaussians
from splatkit.raster.projection import quat_to_rotmat

#: Display modes of the change model: key -> GUI label.
MODES = {"rgb": "RGB", "heatmap": "Change heat-map", "highlight": "RGB + changed highlighted"}
#: Colour of the changed Gaussians in "highlight" mode: magenta is rare in scenes and in the heat-map.
HIGHLIGHT_RGB = (1.0, 0.0, 1.0)
#: Box colours of detected instances (matplotlib's tab10) and of true boxes.
TRUE_BOX_RGB = (0, 200, 0)


@dataclass
class SplatArrays:
    """The arrays ``viser``'s ``add_gaussian_splats`` takes.

    Attributes
    ----------
    centers : (N, 3) float32
        World units.
    covariances : (N, 3, 3) float32
        ``R diag(s²) Rᵀ`` of each Gaussian, world units squared.
    rgbs : (N, 3) float32 in [0, 1]
    opacities : (N, 1) float32 in [0, 1]
    """

    centers: np.ndarray
    covariances: np.ndarray
    rgbs: np.ndarray
    opacities: np.ndarray


def _dc_colours(g: Gaussians) -> np.ndarray:
    return torch.clamp(SH_C0 * g.sh_dc.detach() + 0.5, 0.0, 1.0).cpu().numpy().astype(np.float32)


def splat_arrays(g: Gaussians) -> SplatArrays:
    """Centres, covariances and the view-independent (degree-0) colours and opacities of ``g``."""
    with torch.no_grad():
        rot = quat_to_rotmat(g.quats)
        var = g.scales.square()
        cov = rot @ torch.diag_embed(var) @ rot.transpose(1, 2)
        return SplatArrays(g.means.cpu().numpy().astype(np.float32), cov.cpu().numpy().astype(np.float32),
                           _dc_colours(g), g.opacities[:, None].cpu().numpy().astype(np.float32))


def mode_colours(g: Gaussians, mode: str, threshold: float = 0.5, cmap: str = "inferno",
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Colours and opacities of the change model in a display mode.

    Parameters
    ----------
    g : Gaussians
        The change-aware model.
    mode : {"rgb", "heatmap", "highlight"}
        ``rgb``: the model's colours. ``heatmap``: ``cmap(c̃)`` with the change opacity α̃ where
        ``c̃ > threshold`` and the others dimmed (:func:`splatkit.export.heatmap_gaussians`).
        ``highlight``: the model's colours with the changed Gaussians
        (:func:`splatkit.change_instances.changed_mask`) in :data:`HIGHLIGHT_RGB`, at least half opaque.
    threshold : float
        Change value above which a Gaussian is changed.
    cmap : str
        Matplotlib colour map of the heat-map.

    Returns
    -------
    rgbs : (N, 3) float32 in [0, 1]
    opacities : (N, 1) float32 in [0, 1]
    """
    if mode not in MODES:
        raise ValueError(f"unknown display mode {mode!r}; choose one of {sorted(MODES)}")
    opacity = g.opacities.detach().cpu().numpy().astype(np.float32)
    if mode == "rgb":
        return _dc_colours(g), opacity[:, None]
    if mode == "heatmap":
        heat = heatmap_gaussians(g, cmap=cmap, threshold=threshold)
        return _dc_colours(heat), heat.opacities.detach().cpu().numpy().astype(np.float32)[:, None]
    changed = changed_mask(g, threshold)
    rgbs = _dc_colours(g)
    rgbs[changed] = HIGHLIGHT_RGB
    opacity[changed] = np.maximum(opacity[changed], 0.5)
    return rgbs, opacity[:, None]


def instance_colour(index: int) -> tuple[int, int, int]:
    """(r, g, b) uint8 colour of instance ``index`` (tab10)."""
    rgb = colormap_rgb(np.array([((index % 10) + 0.5) / 10]), "tab10")[0]
    return int(rgb[0] * 255), int(rgb[1] * 255), int(rgb[2] * 255)
