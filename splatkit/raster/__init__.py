"""Differentiable Gaussian rasterization: one front door, :func:`rasterize`.

The front door activates the parameters, evaluates spherical harmonics, projects the Gaussians
(:mod:`~splatkit.raster.projection`, shared by all backends) and hands the screen-space Gaussians
to a compositing backend:

* ``"torch"``: the readable reference (:mod:`~splatkit.raster.torch_backend`), any device;
* ``"numba"``: fast CPU kernels with a hand-written backward, tested against the reference;
* ``"gsplat"``: gsplat's CUDA rasterizer (:mod:`~splatkit.raster.gsplat_backend`), CUDA tensors
  only; it brings its own projection and binning, so the front door hands it the parameters;
* ``"auto"``: numba on CPU tensors, gsplat on CUDA tensors when it is installed, the torch
  reference otherwise; the environment variable ``SPLATKIT_RASTER_BACKEND`` overrides it.

Depth is composited as one more colour channel, so every backend gets it for free.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import scipy.sparse
import torch

from splatkit.cameras import Camera
from splatkit.errors import ConfigError
from splatkit.gaussians import Gaussians
from splatkit.raster.projection import Projected, TileBins, bin_gaussians, project_gaussians
from splatkit.raster.sh import eval_sh

BACKENDS = {
    "torch": "splatkit.raster.torch_backend",
    "numba": "splatkit.raster.numba_backend",
    "gsplat": "splatkit.raster.gsplat_backend",
}
#: Backends whose kernels run only on CPU tensors / only on CUDA tensors.
CPU_ONLY, CUDA_ONLY = ("numba",), ("gsplat",)

__all__ = ["RenderOutput", "Stream", "ViewGeometry", "ViewGeometries", "rasterize", "project_view", "blend_weights",
           "change_stream", "resolve_backend", "camera_tensors"]


@dataclass
class Stream:
    """An extra stream composited over the same geometry: per-Gaussian values and opacities.

    Attributes
    ----------
    values : (N, E) float
    opacities : (N,) float in [0, 1]
    """

    values: torch.Tensor
    opacities: torch.Tensor


@dataclass
class RenderOutput:
    """What :func:`rasterize` returns for one camera.

    Attributes
    ----------
    rgb : (3, H, W) float
        None when rendered with ``rgb=False`` (as ``alpha`` and ``depth``).
    alpha : (H, W) float
        Accumulated opacity ``1 - T_end``.
    depth : (H, W) float
        Expected depth ``Σ z_i w_i / alpha`` (0 where ``alpha`` < 1e-6); None also when rendered
        with ``depth=False``.
    extra : dict of (E, H, W) float
        One image per extra stream.
    extra_alpha : dict of (H, W) float
        Accumulated opacity of each extra stream.
    radii : (N,) int32
        Screen radius in pixels; 0 where culled.
    means2d : (N, 2) float
        Screen positions; retains its gradient (the view-space gradient for densification).
    """

    rgb: torch.Tensor | None
    alpha: torch.Tensor | None
    depth: torch.Tensor | None
    extra: dict[str, torch.Tensor] = field(default_factory=dict)
    extra_alpha: dict[str, torch.Tensor] = field(default_factory=dict)
    radii: torch.Tensor | None = None
    means2d: torch.Tensor | None = None


@dataclass(frozen=True)
class ViewGeometry:
    """The screen-space Gaussians of one camera and their tile bins, for training with frozen geometry.

    The change-only fine-tune trains the change channels of Gaussians whose means, rotations and
    scales do not move (:func:`blend_weights` takes one too): :func:`project_view` once per camera, then
    ``rasterize(..., geometry=...)`` at every step skips the projection and the binning (the same
    outputs and gradients, bit for bit; tested).

    Attributes
    ----------
    projected : Projected
        Detached (no gradient flows to the geometry).
    bins : TileBins
    width, height : int
        The camera's image size in pixels.
    """

    projected: Projected
    bins: TileBins
    width: int
    height: int


def resolve_backend(name: str, device: torch.device | str = "cpu") -> str:
    """The backend that ``name`` means for tensors on ``device``.

    ``"auto"`` honours ``SPLATKIT_RASTER_BACKEND``, then picks numba on the CPU (when importable),
    gsplat on CUDA (when installed) and the torch reference otherwise.

    Raises
    ------
    ConfigError
        Unknown name, or a backend that cannot run on ``device`` (numba on CUDA, gsplat on the CPU).
    """
    device = torch.device(device)
    source = "backend"
    if name == "auto" and os.environ.get("SPLATKIT_RASTER_BACKEND", "auto") != "auto":
        name, source = os.environ["SPLATKIT_RASTER_BACKEND"], "SPLATKIT_RASTER_BACKEND"
    if name == "auto":
        if device.type == "cpu" and _installed("numba"):
            return "numba"
        if device.type == "cuda" and _installed("gsplat"):
            return "gsplat"
        return "torch"
    if name not in BACKENDS:
        raise ConfigError(f"unknown rasterizer {source} {name!r}; choose one of {sorted(BACKENDS)} or 'auto'")
    if name in CPU_ONLY and device.type != "cpu":
        raise ConfigError(f"rasterizer {source} {name!r} runs on the CPU only, the Gaussians are on {device}; "
                          "use backend 'torch' or 'gsplat' on CUDA (or 'auto')")
    if name in CUDA_ONLY and device.type != "cuda":
        raise ConfigError(f"rasterizer {source} {name!r} needs CUDA tensors, the Gaussians are on {device}; "
                          "train with device 'cuda' (or 'auto'), or use backend 'numba' or 'torch' on the CPU")
    return name


def _installed(package: str) -> bool:
    """Whether ``package`` can be imported (looked up without importing it)."""
    try:
        return importlib.util.find_spec(package) is not None
    except (ImportError, ValueError):  # ValueError: a module in sys.modules without a spec
        return False


def camera_tensors(camera: Camera, device, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(viewmat (4, 4), K (3, 3), center (3,))`` of a camera as tensors."""
    as_t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    return as_t(camera.world_to_camera), as_t(camera.K), as_t(camera.center)


def view_directions(means: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """(N, 3) unit directions from the camera centre to each Gaussian."""
    return torch.nn.functional.normalize(means - center, dim=-1)


def change_stream(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None) -> Stream:
    """The change stream of MV-3DCD: value c̃ (SH-evaluated, ``max(SH + 0.5, 0)``) with opacity α̃."""
    change, change_logits = gaussians.change, gaussians.change_opacity_logits
    if change is None or change_logits is None:
        raise ValueError("change_stream: these Gaussians have no change channels (use Gaussians.with_change)")
    degree = gaussians.change_sh_degree if sh_degree is None else sh_degree
    _, _, center = camera_tensors(camera, gaussians.device, gaussians.means.dtype)
    dirs = view_directions(gaussians.means, center)
    values = eval_sh(degree, change[:, :, None], dirs)
    return Stream(values, torch.sigmoid(change_logits))


def expected_depth(weighted_depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """``Σ z_i w_i / alpha`` from the composited depth channel, (H, W); 0 where ``alpha`` < 1e-6."""
    return torch.where(alpha > 1e-6, weighted_depth / alpha.clamp_min(1e-6), torch.zeros_like(weighted_depth))


def rasterize(
    gaussians: Gaussians,
    camera: Camera,
    *,
    background: torch.Tensor | tuple[float, float, float] | None = None,
    sh_degree: int | None = None,
    extra: Mapping[str, Stream] | None = None,
    backend: str = "auto",
    check_finite: bool = True,
    rgb: bool = True,
    depth: bool = True,
    geometry: ViewGeometry | None = None,
) -> RenderOutput:
    """Render Gaussians into one camera.

    Parameters
    ----------
    gaussians : Gaussians
        The scene; gradients flow to every parameter tensor that requires them.
    camera : Camera
        The view (its size is the output size).
    background : (3,) float, optional
        Background colour, black by default (as the paper's 3DGS).
    sh_degree : int, optional
        SH degree to evaluate (default: all stored). Training raises it progressively.
    extra : mapping of name -> Stream, optional
        At most one extra stream, e.g. ``{"change": change_stream(g, camera)}``, composited in
        the same pass as the colour (shared projection, binning and depth order).
    backend : {"auto", "torch", "numba", "gsplat"}
        See :func:`resolve_backend`; a backend that cannot run on the Gaussians' device raises
        :class:`~splatkit.errors.ConfigError`.
    check_finite : bool
        Raise ``ValueError`` on NaN / infinite parameters (default). A full pass over every
        parameter: the training loop validates its input once and skips it per step.
    rgb : bool
        False: composite only the extra stream; ``rgb``, ``alpha`` and ``depth`` of the output are
        None and the colour SH is not evaluated (change-only training does about half the work).
    depth : bool
        False: leave out the expected depth (``depth`` of the output is None). It is composited as
        a fourth colour channel, so training, whose loss does not read it, composites a quarter
        fewer channels; ``rgb``, ``alpha`` and every gradient are the same values.
    geometry : ViewGeometry, optional
        This camera's :func:`project_view` of the same Gaussians, reused while their means,
        rotations and scales are frozen (``ValueError`` if they require a gradient, or the camera
        size or the Gaussian count differ). gsplat ignores it.

    Returns
    -------
    RenderOutput
    """
    if check_finite:
        gaussians.check_finite()
    device, dtype = gaussians.device, gaussians.means.dtype
    width, height = camera.width, camera.height
    viewmat, K, center = camera_tensors(camera, device, dtype)
    bg = torch.zeros(3, device=device, dtype=dtype) if background is None else torch.as_tensor(
        background, device=device, dtype=dtype)
    degree = gaussians.sh_degree if sh_degree is None else min(sh_degree, gaussians.sh_degree)
    extra = dict(extra or {})
    if len(extra) > 1:
        raise ValueError(f"rasterize: at most one extra stream per call, got {sorted(extra)}")
    if not rgb and not extra:
        raise ValueError("rasterize: rgb=False needs an extra stream (there would be nothing to render)")

    if len(gaussians) == 0:
        out = _empty_output(bg, width, height, extra, device, dtype)
        if not rgb:
            out.rgb = out.alpha = None
        if not (rgb and depth):
            out.depth = None
        return out

    resolved = resolve_backend(backend, device)
    if resolved == "gsplat":
        from splatkit.raster.gsplat_backend import render

        # gsplat projects, evaluates the SH and bins in its own fused kernels.
        return render(gaussians, viewmat, K, width, height, bg, degree, extra, rgb=rgb, depth=depth)
    module = importlib.import_module(BACKENDS[resolved])
    if geometry is None:
        projected, bins = _project_and_bin(module, gaussians, viewmat, K, width, height)
        if projected.means2d.requires_grad:
            projected.means2d.retain_grad()
    else:
        _check_geometry(geometry, gaussians, camera)
        projected, bins = geometry.projected, geometry.bins
    if not rgb:
        colors = projected.depths.new_zeros(len(gaussians), 3)  # not composited
    elif hasattr(module, "sh_colors"):
        colors = module.sh_colors(degree, gaussians.sh_dc, gaussians.sh_rest, gaussians.means, center)
    else:
        colors = eval_sh(degree, gaussians.sh, view_directions(gaussians.means, center))
    if rgb and depth:
        colors = torch.cat([colors, projected.depths[:, None]], dim=1)
        bg = torch.cat([bg, bg.new_zeros(1)])
    composite = module.composite

    (name, stream), = extra.items() if extra else ((None, None),)
    image, alpha, extra_image, extra_alpha = composite(
        projected.means2d, projected.conics, gaussians.opacities, colors, bins, width, height, bg,
        None if stream is None else stream.values, None if stream is None else stream.opacities, main=rgb,
    )
    out = RenderOutput(rgb=None, alpha=None, depth=None, radii=projected.radii, means2d=projected.means2d)
    if rgb:
        out.rgb = image[..., :3].permute(2, 0, 1)
        out.alpha = alpha
        if depth:
            out.depth = expected_depth(image[..., 3], alpha)
    if name is not None:
        out.extra[name] = extra_image.permute(2, 0, 1)
        out.extra_alpha[name] = extra_alpha
    return out


@torch.no_grad()
def blend_weights(gaussians: Gaussians, camera: Camera, *, backend: str = "auto",
                  geometry: ViewGeometry | None = None) -> scipy.sparse.csr_matrix:
    """The compositing weights of one view: the linear map from colours to its image.

    With the means, rotations, scales and opacities fixed, the rendered colour image is linear in
    the per-Gaussian colours: ``rgb = W @ colors + (1 - W.sum(1)) · background`` with
    ``W[p, i] = α_i T_i`` of pixel ``p`` (:func:`rasterize`'s compositing rules). A fit of colours
    alone (:mod:`splatkit.relight`) then needs one sparse product per step instead of a render.

    Parameters
    ----------
    gaussians : Gaussians
    camera : Camera
    backend : str
        As :func:`rasterize`; ``"gsplat"`` (which has no such kernel) uses the torch reference.
    geometry : ViewGeometry, optional
        This camera's :func:`project_view` of ``gaussians``.

    Returns
    -------
    (H * W, N) scipy.sparse.csr_matrix
        In the Gaussians' dtype, on the CPU; row ``p = row * W + column``. (A scipy matrix: torch's
        sparse CSR is in beta, and its product's backward is tens of times slower than the product
        with the transpose.)
    """
    width, height, n = camera.width, camera.height, len(gaussians)
    resolved = resolve_backend(backend, gaussians.device)
    module = importlib.import_module(BACKENDS["torch" if resolved == "gsplat" else resolved])
    if n == 0:
        return scipy.sparse.csr_matrix((width * height, 0), dtype=gaussians.means.detach().cpu().numpy().dtype)
    if geometry is None:
        viewmat, K, _ = camera_tensors(camera, gaussians.device, gaussians.means.dtype)
        projected, bins = _project_and_bin(module, gaussians, viewmat, K, width, height)
    else:
        _check_geometry(geometry, gaussians, camera)
        projected, bins = geometry.projected, geometry.bins
    pixels, gaussians_ids, weights = module.blend_weights(projected.means2d, projected.conics, gaussians.opacities,
                                                          bins, width, height)
    return scipy.sparse.csr_matrix((weights.cpu().numpy(), (pixels.cpu().numpy(), gaussians_ids.cpu().numpy())),
                                   shape=(width * height, n))


@torch.no_grad()
def project_view(gaussians: Gaussians, camera: Camera, *, backend: str = "auto") -> ViewGeometry:
    """Project and bin ``gaussians`` for ``camera`` once, for ``rasterize(..., geometry=...)``.

    Parameters
    ----------
    gaussians : Gaussians
        The model whose geometry stays fixed while the result is used.
    camera : Camera
    backend : str
        The backend whose projection and binning kernels are used (as :func:`rasterize`); gsplat
        brings its own and ignores the result.

    Returns
    -------
    ViewGeometry
    """
    viewmat, K, _ = camera_tensors(camera, gaussians.device, gaussians.means.dtype)
    module = importlib.import_module(BACKENDS[resolve_backend(backend, gaussians.device)])
    projected, bins = _project_and_bin(module, gaussians, viewmat, K, camera.width, camera.height)
    return ViewGeometry(projected, bins, camera.width, camera.height)


class ViewGeometries:
    """Each view's :func:`project_view` of a model whose geometry stays fixed, computed on its first use.

    The change-only fine-tune renders every view many times with the same means, rotations and
    scales: ``geometries.get(key, gaussians, camera)`` projects and bins on
    the first call for ``key`` and returns the same :class:`ViewGeometry` after.

    Parameters
    ----------
    backend : str
        As :func:`project_view`.
    """

    def __init__(self, backend: str = "auto") -> None:
        self.backend = backend
        self._views: dict[object, ViewGeometry] = {}

    def get(self, key: object, gaussians: Gaussians, camera: Camera) -> ViewGeometry:
        """The geometry of view ``key`` (``camera``), projected from ``gaussians`` on first use."""
        if key not in self._views:
            self._views[key] = project_view(gaussians, camera, backend=self.backend)
        return self._views[key]


def _project_and_bin(module, gaussians: Gaussians, viewmat, K, width: int, height: int) -> tuple[Projected, TileBins]:
    """A backend's projection and binning (its own kernels where it has them; they equal the reference's, tested)."""
    project = getattr(module, "project_gaussians", project_gaussians)
    projected = project(gaussians.means, gaussians.quats, gaussians.scales, viewmat, K, width, height)
    return projected, getattr(module, "bin_gaussians", bin_gaussians)(projected, width, height)


def _check_geometry(geometry: ViewGeometry, gaussians: Gaussians, camera: Camera) -> None:
    if (geometry.width, geometry.height) != (camera.width, camera.height):
        raise ValueError(f"rasterize: geometry was projected for a {geometry.width}x{geometry.height} camera, "
                         f"camera {camera.name!r} is {camera.width}x{camera.height}; project_view this camera")
    if geometry.projected.means2d.shape[0] != len(gaussians):
        raise ValueError(f"rasterize: geometry holds {geometry.projected.means2d.shape[0]} Gaussians, the model "
                         f"{len(gaussians)}; project_view the model again after densification or pruning")
    trained = [name for name in ("means", "quats", "log_scales") if getattr(gaussians, name).requires_grad]
    if trained:
        raise ValueError(f"rasterize: geometry= is for frozen geometry, but {', '.join(trained)} require a "
                         "gradient (it would not flow); render without geometry=")


def _empty_output(bg, width, height, extra, device, dtype) -> RenderOutput:
    zeros = torch.zeros(height, width, device=device, dtype=dtype)
    return RenderOutput(
        rgb=bg[:, None, None].expand(3, height, width).clone(),
        alpha=zeros,
        depth=zeros.clone(),
        extra={k: torch.zeros(s.values.shape[1], height, width, device=device, dtype=dtype) for k, s in extra.items()},
        extra_alpha={k: zeros.clone() for k in extra},
        radii=torch.zeros(0, dtype=torch.int32, device=device),
        means2d=torch.zeros(0, 2, device=device, dtype=dtype),
    )

