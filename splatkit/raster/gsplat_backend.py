"""The gsplat backend: splatkit's :func:`~splatkit.raster.rasterize` contract on ``gsplat.rasterization``.

gsplat (the rasterizer of nerfstudio and of the MV-3DCD authors' code) projects, evaluates the SH,
bins and composites in fused CUDA kernels. This module only maps arguments and results:

* colour: one call with the SH coefficients (``sh_degree``), ``render_mode="RGB+D"`` and the
  background; the expected depth is formed here with the reference's rule (0 where ``alpha`` <= 1e-6);
* change stream: a second call with the same means, quaternions and scales, α̃ as the opacities
  and the evaluated c̃ as ``(N, E)`` colours (as the authors' code does), background 0;
* ``means2d``: gsplat's projected centres are in pixels with pixel centres at +0.5, as splatkit's,
  so their gradient is the same quantity; with two calls the Gaussians' screen positions feed both
  streams, and the returned ``means2d.grad`` is the sum of both calls' gradients (what the single
  shared projection of the other backends accumulates);
* ``radii``: splatkit's ``ceil(3 sqrt(λ_max))`` of the dilated 2D covariance (recovered from gsplat's
  conics) for every Gaussian gsplat drew, 0 elsewhere. gsplat's own radii differ between versions
  (per axis and opacity-aware from 1.5 on) and would shift the screen-size pruning.

Where the contracts differ (gsplat kernels, classic mode): gsplat clamps α at 0.999 instead of
0.99 and has no 3-sigma cut-off inside a Gaussian's tiles, so a Gaussian with opacity above
``255⁻¹ e^{4.5}`` ≈ 0.35 also paints pixels just beyond its 3-sigma ellipse. Both skip α < 1/255,
add the 0.3 px² dilation (``eps2d``) and stop a pixel when its transmittance would fall below
1e-4. Renders therefore equal the reference's (to float32 rounding) for opacities below 0.35 and
α below 0.99; otherwise they differ by those faint fringes, as gsplat differs from Inria's 3DGS.

gsplat is imported on first use; without it (or without CUDA) :func:`load_gsplat` raises a
:class:`~splatkit.errors.ConfigError` that says how to install it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

import torch

from splatkit.errors import ConfigError
from splatkit.gaussians import Gaussians
from splatkit.raster import RenderOutput, Stream, expected_depth
from splatkit.raster.projection import DILATION, NEAR_PLANE, SIGMA_EXTENT

INSTALL_HINT = ("install it with `pip install splatkit-cd[gpu]` on a machine with CUDA and a CUDA build of "
                "PyTorch (gsplat compiles its CUDA extension on first use)")


def load_gsplat() -> Any:
    """The ``gsplat`` module.

    Raises
    ------
    ConfigError
        gsplat is not installed or fails to import.
    """
    try:
        return importlib.import_module("gsplat")
    except ImportError as err:
        raise ConfigError(f"rasterizer backend 'gsplat' needs the gsplat package ({err}); {INSTALL_HINT}") from err


def render(
    gaussians: Gaussians,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor,
    sh_degree: int,
    extra: Mapping[str, Stream],
    *,
    rgb: bool = True,
    depth: bool = True,
) -> RenderOutput:
    """Render one camera with gsplat (called by :func:`~splatkit.raster.rasterize`).

    Parameters
    ----------
    gaussians : Gaussians
        float32 parameters on a CUDA device.
    viewmat : (4, 4) float
        World-to-camera matrix.
    K : (3, 3) float
        Intrinsics in pixels.
    width, height : int
        Image size in pixels.
    background : (3,) float
        Background colour of the RGB stream.
    sh_degree : int
        SH degree evaluated for the colours.
    extra : mapping of name -> Stream
        At most one extra stream (checked by the front door).
    rgb : bool
        False: render only the extra stream.
    depth : bool
        False: leave out the expected depth (``render_mode="RGB"``).

    Returns
    -------
    RenderOutput
        As the other backends; ``means2d`` is 0 for the Gaussians gsplat culled.
    """
    gsplat = load_gsplat()
    if gaussians.means.dtype != torch.float32:
        raise ConfigError(f"rasterizer backend 'gsplat' renders float32 Gaussians, got {gaussians.means.dtype}; "
                          "convert them or use backend 'torch'")
    common = dict(means=gaussians.means, quats=gaussians.quats, scales=gaussians.scales, viewmats=viewmat[None],
                  Ks=K[None], width=width, height=height, near_plane=NEAR_PLANE, eps2d=DILATION, radius_clip=0.0,
                  packed=False, rasterize_mode="classic")
    out = RenderOutput(rgb=None, alpha=None, depth=None)
    metas = []
    if rgb:
        image, alpha, meta = gsplat.rasterization(
            opacities=gaussians.opacities, colors=gaussians.sh[:, : (sh_degree + 1) ** 2], sh_degree=sh_degree,
            backgrounds=background[None], render_mode="RGB+D" if depth else "RGB", **common)
        alpha = alpha[0, ..., 0]
        out.rgb = image[0, ..., :3].permute(2, 0, 1)
        out.alpha = alpha
        if depth:
            out.depth = expected_depth(image[0, ..., 3], alpha)
        metas.append(meta)
    for name, stream in extra.items():
        values, alpha_extra, meta = gsplat.rasterization(
            opacities=stream.opacities, colors=stream.values, sh_degree=None, backgrounds=None, render_mode="RGB",
            **common)
        out.extra[name] = values[0].permute(2, 0, 1)
        out.extra_alpha[name] = alpha_extra[0, ..., 0]
        metas.append(meta)
    # The colour call's visibility when there is one: gsplat >= 1.5 also culls by opacity, and α̃ is not the opacity
    # the densification statistics are about.
    out.radii = screen_radii(metas[0]["conics"][0], metas[0]["radii"][0])
    out.means2d = _summed_grad_leaf([m["means2d"] for m in metas])
    return out


def screen_radii(conics: torch.Tensor, gsplat_radii: torch.Tensor) -> torch.Tensor:
    """splatkit's screen radius ``ceil(3 sqrt(λ_max(Σ')))`` from gsplat's conics, 0 where gsplat culled.

    Parameters
    ----------
    conics : (N, 3) float
        Inverse dilated 2D covariances ``(a, b, c)`` of ``[[a, b], [b, c]]``, 1/pixels².
    gsplat_radii : (N,) or (N, 2) int
        gsplat's radii (scalar before 1.5, per axis after); only ``> 0`` (drawn) is used.

    Returns
    -------
    (N,) int32
    """
    with torch.no_grad():
        drawn = gsplat_radii > 0 if gsplat_radii.ndim == 1 else (gsplat_radii > 0).all(dim=-1)
        a, b, c = conics.unbind(-1)
        det_conic = a * c - b * b
        det_conic = torch.where(drawn & (det_conic > 0), det_conic, torch.ones_like(det_conic))
        # Σ' = conic⁻¹ = [[c, -b], [-b, a]] / det; the eigenvalue bound as in projection.project_gaussians.
        mid = 0.5 * (a + c) / det_conic
        lambda_max = mid + torch.sqrt(torch.clamp_min(mid * mid - 1.0 / det_conic, 0.1))
        radius = torch.ceil(SIGMA_EXTENT * torch.sqrt(lambda_max))
        return torch.where(drawn, radius, torch.zeros_like(radius)).to(torch.int32)


def _summed_grad_leaf(taps: list[torch.Tensor]) -> torch.Tensor:
    """(N, 2) screen positions whose ``.grad`` becomes the sum of the gradients reaching every tap.

    Parameters
    ----------
    taps : list of (1, N, 2) float
        gsplat's ``meta["means2d"]`` of each call (camera axis first).

    Notes
    -----
    gsplat's projected centres are intermediate tensors of its own graph, one per call; hooks on
    them add each call's gradient into one leaf, so the densification statistics read one
    gradient per Gaussian as with the other backends.
    """
    leaf = taps[0].detach()[0].clone()
    if not any(t.requires_grad for t in taps):
        return leaf
    leaf.requires_grad_(True)

    def accumulate(grad: torch.Tensor) -> None:
        g = grad.detach()[0]
        leaf.grad = g.clone() if leaf.grad is None else leaf.grad + g

    for tap in taps:
        if tap.requires_grad:
            tap.register_hook(accumulate)
    return leaf


__all__ = ["render", "load_gsplat", "screen_radii", "INSTALL_HINT"]
