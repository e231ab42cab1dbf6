"""Relight a 3DGS model to another capture's lighting before the candidate masks compare it.

MV-3DCD compares a render of 3DGS_ref, which carries the reference capture's lighting, with the
inference photos. A lighting change (light direction, light colour, ambient level) then moves cast
shadows and changes the shading of every surface, and the same difference appears in every
inference view: the multi-view vote keeps it. Relighting fits the model's colours to the inference
photos with its geometry frozen, so the comparison sees the lighting of the photos and what is
left is change.

Modes (:data:`RELIGHT_MODES`):

- ``"none"``: the paper (no relighting).
- ``"affine"``: one affine colour transform per image, ``A_b · rgb + t_b`` (3x3 + 3), fitted to
  each photo: the light's colour and the ambient level, not moved shadows.
- ``"gain"`` (the default of ``DetectConfig.relight``): one grey shading gain per Gaussian,
  ``c_i -> g_i · c_i``, shared by every view and piecewise smooth over neighbouring Gaussians
  (``RelightConfig.smoothness``), plus the per-image affine. A moved shadow or changed shading is a
  per-surface brightness factor that every view agrees on; a recolour (another hue) cannot be made by
  a grey gain, and an added or removed object asks the surface behind it for different gains in
  different views. The fit still absorbs part of real changes, decals most (``DetectConfig.relight``).
- ``"sh"``: a free colour offset per Gaussian (its degree-0 SH coefficient) plus the per-image
  affine: fits shading in any colour, and therefore also absorbs recolours and decals.

The fit uses a Cauchy loss on the per-pixel colour residual, whose influence falls off for large
residuals, so that the pixels of a real change (large and inconsistent across views) pull the
shared parameters less than the many pixels of the lighting change.

The geometry and opacities are frozen, so each view's render is linear in the colours: the fit
computes every view's compositing weights once (:func:`splatkit.raster.blend_weights`) and its
unclamped SH colours once, and a step is a sparse product instead of a render
(:class:`FrozenViews`): the same image up to float32 rounding (tested), at a fraction of the cost.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import scipy.sparse
import torch

from splatkit.cameras import Camera
from splatkit.gaussians import SH_C0, Gaussians
from splatkit.raster import blend_weights, camera_tensors, rasterize, view_directions
from splatkit.raster.sh import eval_sh
from splatkit.raster.sparse import sparse_product
from splatkit.train import torch_threads

RelightMode = Literal["none", "affine", "gain", "sh"]
#: The modes of :func:`relight_renders` (see the module docstring).
RELIGHT_MODES: tuple[str, ...] = ("none", "affine", "gain", "sh")
#: Neighbours per Gaussian of the smoothness term.
NEIGHBOURS = 8
#: Torch threads of the fit on the CPU. The per-image affine's gradient sums over every pixel, and
#: torch splits a sum that long over its threads, so on the machine's own thread count the rounding,
#: the relit renders and with them the candidate masks would follow the core count. Two is the count
#: the synthetic suite's results were measured with.
FIT_TORCH_THREADS = 2


@dataclass(frozen=True)
class RelightConfig:
    """Settings of the relighting fit.

    Attributes
    ----------
    mode : {"none", "affine", "gain", "sh"}
        What is fitted (module docstring).
    iterations : int
        Optimiser steps, one image each (>= 1).
    lr_gain : float
        Adam learning rate of the per-Gaussian log-gains (``"gain"``) or colour offsets (``"sh"``,
        in colour units).
    lr_affine : float
        Adam learning rate of the per-image affine transforms.
    scale : float
        Residual scale of the Cauchy loss ``log(1 + (r / scale)²)`` (colour units in [0, 1]).
    smoothness : float
        Weight of the total variation of the per-Gaussian parameters over each Gaussian's
        :data:`NEIGHBOURS` nearest Gaussians (mean ``|p_i - p_j|`` over the pairs). Shading is
        piecewise smooth while texture is not (the Retinex assumption): the L1 penalty keeps a moved
        shadow's sharp edge but stops per-Gaussian gains from painting a texture, such as a removed
        decal, onto the surface. 0 turns it off; the default 10 is the value measured on the harsh
        synthetic instances (without it, ``"gain"`` absorbed most removed decals and half the added
        objects of Cantina/Instance_3).
    max_log_gain : float
        Bound on ``|log g_i|``: a gain between 1/e² and e² at the default 2 (shadows darken a surface
        by a factor of a few, not by orders of magnitude).
    seed : int
        Seed of the view order.
    """

    mode: RelightMode = "gain"
    iterations: int = 400
    lr_gain: float = 0.05
    lr_affine: float = 5e-3
    scale: float = 0.1
    smoothness: float = 10.0
    max_log_gain: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in RELIGHT_MODES:
            raise ValueError(f"relight mode must be one of {', '.join(RELIGHT_MODES)}; got {self.mode!r}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 1:
            raise ValueError(f"relight iterations must be an integer >= 1; got {self.iterations!r}")
        for name in ("lr_gain", "lr_affine", "scale", "max_log_gain", "smoothness"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0
                    and (value > 0 or name == "smoothness")):
                raise ValueError(f"relight {name} must be a positive number; got {value!r}")


@dataclass
class Relit:
    """The result of :func:`relight`.

    Attributes
    ----------
    gaussians : Gaussians
        The relit model (geometry, opacities and change channels unchanged; detached).
    affine : (B, 3, 4) float32 tensor
        Per-image ``[A | t]``: a relit pixel is ``A · rgb + t``.
    losses : list of float
        Loss every 10 steps.
    """

    gaussians: Gaussians
    affine: torch.Tensor
    losses: list[float]


def scaled_colors(g: Gaussians, log_gain: torch.Tensor) -> Gaussians:
    """``g`` with every colour multiplied by ``exp(log_gain)`` per Gaussian, in every view direction.

    A colour is ``SH · Y + 0.5``; ``k · colour`` is the colour of the coefficients
    ``k · dc + (k - 1) · 0.5 / C0`` (degree 0, ``Y_0 = C0``) and ``k · rest``.

    Parameters
    ----------
    g : Gaussians
    log_gain : (N,) tensor
        Natural log of the gain.
    """
    k = log_gain.exp()[:, None]
    dc = k * g.sh_dc + (k - 1) * (0.5 / SH_C0)
    return replace(g, sh_dc=dc, sh_rest=g.sh_rest * k[:, None])


def offset_colors(g: Gaussians, offset: torch.Tensor) -> Gaussians:
    """``g`` with ``offset`` (N, 3) added to every colour (its degree-0 coefficient moves by ``offset / C0``)."""
    return replace(g, sh_dc=g.sh_dc + offset / SH_C0)


def apply_affine(rgb: torch.Tensor, affine: torch.Tensor) -> torch.Tensor:
    """``A · rgb + t`` of a (3, H, W) image with ``affine = [A | t]`` (3, 4)."""
    return torch.einsum("ij,jhw->ihw", affine[:, :3], rgb) + affine[:, 3, None, None]


def cauchy_loss(pred: torch.Tensor, target: torch.Tensor, scale: float) -> torch.Tensor:
    """Mean over pixels of ``log(1 + (r / scale)²)``, ``r`` the mean absolute channel residual of (3, H, W) images."""
    r = (pred - target).abs().mean(dim=0)
    return torch.log1p((r / scale) ** 2).mean()


def neighbour_pairs(means: torch.Tensor, k: int = NEIGHBOURS) -> torch.Tensor:
    """(N * k, 2) int64 index pairs ``(i, j)``: each Gaussian with its ``k`` nearest other Gaussians (by centre)."""
    from scipy.spatial import cKDTree

    xyz = means.detach().cpu().numpy()
    k = min(k, len(xyz) - 1)
    if k < 1:
        return torch.zeros((0, 2), dtype=torch.int64, device=means.device)
    _, idx = cKDTree(xyz).query(xyz, k=k + 1)  # the first neighbour is the point itself
    pairs = np.stack([np.repeat(np.arange(len(xyz)), k), idx[:, 1:].ravel()], axis=1)
    return torch.from_numpy(pairs).to(means.device)


def total_variation(params: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """Mean ``|p_i - p_j|`` over ``pairs`` (summed over the channels of (N, C) parameters)."""
    if len(pairs) == 0:
        return params.sum() * 0
    # index_select's backward is a scatter-add, several times faster on the CPU than advanced indexing's.
    diff = (params.index_select(0, pairs[:, 0]) - params.index_select(0, pairs[:, 1])).abs()
    return (diff.sum(dim=1) if diff.ndim == 2 else diff).mean()


class FrozenViews:
    """Renders of a model whose geometry and opacities are frozen, as functions of its colours.

    For view ``b``, on first use: the compositing weights ``W_b`` (:func:`~splatkit.raster.blend_weights`)
    and the model's colours before the clamp, ``SH · Y + 0.5``, along that view's directions. A
    colour fit then renders view ``b`` as ``W_b @ max(colours, 0)`` (black background, as
    :func:`~splatkit.raster.rasterize` by default): one sparse product and its transpose per step.

    Parameters
    ----------
    g : Gaussians
        The frozen model (detached).
    cameras : sequence of Camera
    backend : str
        The rasterizer whose compositing weights are used.
    """

    def __init__(self, g: Gaussians, cameras: Sequence[Camera], backend: str = "auto") -> None:
        self.g, self.cameras, self.backend = g, cameras, backend
        self._views: dict[int, tuple[scipy.sparse.csr_matrix, torch.Tensor]] = {}

    def unclamped_colors(self, b: int) -> torch.Tensor:
        """(N, 3) colours ``SH · Y + 0.5`` of the model in view ``b``, before the ``max(·, 0)``."""
        return self._view(b)[1]

    def render(self, b: int, colors: torch.Tensor) -> torch.Tensor:
        """(3, H, W) image of view ``b`` with per-Gaussian ``colors`` (N, 3) (clamped already); differentiable."""
        matrix, _ = self._view(b)
        cam = self.cameras[b]
        return sparse_product(matrix, colors).T.reshape(3, cam.height, cam.width)

    def _view(self, b: int) -> tuple:
        if b not in self._views:
            cam = self.cameras[b]
            matrix = blend_weights(self.g, cam, backend=self.backend)
            _, _, center = camera_tensors(cam, self.g.device, self.g.means.dtype)
            unclamped = eval_sh(self.g.sh_degree, self.g.sh, view_directions(self.g.means, center), clamp=False)
            self._views[b] = (matrix, unclamped.detach())
        return self._views[b]


def fitted_colors(unclamped: torch.Tensor, params: torch.Tensor | None, config: RelightConfig) -> torch.Tensor:
    """(N, 3) colours of the relit model of ``params`` in one view, from the view's unclamped colours.

    ``"gain"``: ``max(k · colour, 0)`` (:func:`scaled_colors` scales the colour before the clamp);
    ``"sh"``: ``max(colour + offset, 0)`` (:func:`offset_colors`); otherwise ``max(colour, 0)``.
    """
    if params is None:
        return unclamped.clamp_min(0.0)
    if config.mode == "gain":
        gain = params.clamp(-config.max_log_gain, config.max_log_gain).exp()
        return (unclamped * gain[:, None]).clamp_min(0.0)
    return (unclamped + params).clamp_min(0.0)


def _model(base: Gaussians, params: torch.Tensor | None, config: RelightConfig) -> Gaussians:
    """The relit model of the current parameters (``base`` when the mode fits no per-Gaussian colour)."""
    if params is None:
        return base
    if config.mode == "gain":
        return scaled_colors(base, params.clamp(-config.max_log_gain, config.max_log_gain))
    return offset_colors(base, params)


def relight(g: Gaussians, cameras: Sequence[Camera], images: np.ndarray, config: RelightConfig, *,
            backend: str = "auto", progress: bool = False) -> Relit:
    """Fit ``g``'s colours (and a per-image colour transform) to ``images`` with its geometry frozen.

    Parameters
    ----------
    g : Gaussians
        The model to relight (3DGS_ref, or Change-3DGS_inf before augmentation); not modified.
    cameras : sequence of Camera
        The photos' cameras, in ``g``'s frame.
    images : (B, H, W, 3) float32
        The photos in [0, 1], RGB, each at its camera's size.
    config : RelightConfig
        ``mode="none"`` returns ``g`` and identity transforms without fitting.
    backend : str
        Rasterizer (see :func:`splatkit.raster.rasterize`); it runs on ``g``'s device.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    Relit
    """
    device = g.device
    base = g.detach()
    affine = torch.eye(3, 4, device=device).repeat(len(cameras), 1, 1)
    if config.mode == "none":
        return Relit(base, affine, [])
    targets = [torch.from_numpy(np.ascontiguousarray(im, dtype=np.float32)).permute(2, 0, 1).to(device)
               for im in images]
    affine.requires_grad_(True)
    groups = [{"params": [affine], "lr": config.lr_affine}]
    params = None
    if config.mode in ("gain", "sh"):
        params = torch.zeros((len(base),) if config.mode == "gain" else (len(base), 3), device=device,
                             requires_grad=True)
        groups.append({"params": [params], "lr": config.lr_gain})
    adam = torch.optim.Adam(groups, eps=1e-15)
    pairs = neighbour_pairs(base.means) if params is not None and config.smoothness > 0 else None
    losses: list[float] = []
    from tqdm.auto import tqdm

    views = FrozenViews(base, cameras, backend)
    rng = np.random.default_rng(config.seed)
    order: list[int] = []
    with torch_threads(FIT_TORCH_THREADS if device.type == "cpu" else None):
        for step in tqdm(range(config.iterations), desc="relight", disable=not progress, leave=False):
            if not order:
                order = list(rng.permutation(len(cameras)))
            b = order.pop()
            rgb = views.render(b, fitted_colors(views.unclamped_colors(b), params, config))
            loss = cauchy_loss(apply_affine(rgb, affine[b]), targets[b], config.scale)
            if pairs is not None:
                assert params is not None  # pairs exist only with per-Gaussian parameters
                loss = loss + config.smoothness * total_variation(params, pairs)
            loss.backward()
            adam.step()
            adam.zero_grad(set_to_none=True)
            if step % 10 == 0:
                losses.append(float(loss.detach()))
    with torch.no_grad():
        relit = _model(base, params, config).detach()
    return Relit(relit, affine.detach(), losses)


@torch.no_grad()
def render_relit(relit: Relit, cameras: Sequence[Camera], *, backend: str = "auto") -> np.ndarray:
    """(B, H, W, 3) float32 renders of the relit model with each image's colour transform, clipped to [0, 1]."""
    out = []
    for b, cam in enumerate(cameras):
        rgb = rasterize(relit.gaussians, cam, backend=backend).rgb
        assert rgb is not None  # rendered with rgb=True
        out.append(apply_affine(rgb, relit.affine[b]).clamp(0, 1).permute(1, 2, 0).cpu().numpy())
    return np.stack(out).astype(np.float32)


def relight_renders(g: Gaussians, cameras: Sequence[Camera], images: np.ndarray, mode: str | RelightConfig, *,
                    seed: int = 0, backend: str = "auto", progress: bool = False) -> np.ndarray:
    """Renders of ``g`` at ``cameras`` relit to the lighting of ``images`` (the stage-2 / stage-4 entry point).

    Parameters
    ----------
    g : Gaussians
        3DGS_ref (stage 2, against the inference photos) or Change-3DGS_inf (stage 4, against the
        reference photos).
    cameras : sequence of Camera
    images : (B, H, W, 3) float32
        The photos the renders are compared with, in [0, 1].
    mode : {"none", "affine", "gain", "sh"} or RelightConfig
        :data:`RELIGHT_MODES` at the default settings, or the full settings; ``"none"`` renders ``g`` as
        it is.
    seed : int
        Seed of the fit's view order.
    backend : str
        Rasterizer.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    (B, H, W, 3) float32
        Relit renders in [0, 1].
    """
    config = replace(mode, seed=seed) if isinstance(mode, RelightConfig) else RelightConfig(mode=mode, seed=seed)  # type: ignore[arg-type]
    relit = relight(g, cameras, images, config, backend=backend, progress=progress)
    return render_relit(relit, cameras, backend=backend)


__all__ = ["RELIGHT_MODES", "RelightConfig", "Relit", "FrozenViews", "fitted_colors", "relight", "render_relit",
           "relight_renders", "scaled_colors", "offset_colors", "apply_affine", "cauchy_loss", "neighbour_pairs",
           "total_variation", "NEIGHBOURS"]
