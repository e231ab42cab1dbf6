"""The five stages of MV-3DCD, each a plain function of typed inputs.

1. :func:`fit_reference` — 3DGS_ref on the reference views.
2. :func:`inference_candidates` — render 3DGS_ref at the inference poses, candidate masks per view.
3. :func:`fit_change` — Change-3DGS_inf: 3DGS_ref plus change channels (c̃, α̃) and seed Gaussians
   where the candidate masks put added structure (:mod:`splatkit.change_seeds`), optimised on the
   inference images (RGB) and the candidate masks (change stream) jointly, densification on.
4. :func:`augment` — render Change-3DGS_inf at the reference poses, candidate masks against the
   reference images, fine-tune only the change channels on both mask sets.
5. :func:`render_masks` — change map, alpha (3DGS_ref's) and binary mask for any camera.

Images are (B, H, W, 3) float32 RGB in [0, 1]; masks and maps (B, H, W) float32.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import cast

import numpy as np
import torch

from splatkit.cameras import Camera, camera_extent
from splatkit.change.config import MASK_KINDS, DetectConfig
from splatkit.datasets.paslcd import Instance, View
from splatkit.errors import InputError
from splatkit.eval import THRESHOLD
from splatkit.gaussians import Gaussians
from splatkit.masks import CandidateMasks, candidate_masks, image_features, load_external_masks
from splatkit.raster import change_stream, rasterize
from splatkit.train import TrainView, fit


@dataclass
class ChangeMaps:
    """Rendered change masks for a list of cameras, each (B, H, W) float32.

    Attributes
    ----------
    change : continuous change map (the change stream).
    alpha : accumulated RGB opacity used by the filter (3DGS_ref's when given, see :func:`render_masks`).
    binary : ``1(change >= 0.5) · 1(alpha >= 0.5)`` (or without the alpha term).
    names : camera names.
    """

    change: np.ndarray
    alpha: np.ndarray
    binary: np.ndarray
    names: list[str] = field(default_factory=list)


def train_views(views: list[View], targets: np.ndarray | None = None, with_images: bool = True) -> list[TrainView]:
    """Training views of loaded views: images (3, H, W) and, optionally, (B, H, W) change targets."""
    out = []
    for i, view in enumerate(views):
        image = torch.from_numpy(view.image()).permute(2, 0, 1).contiguous() if with_images else None
        target = None if targets is None else torch.from_numpy(np.ascontiguousarray(targets[i], dtype=np.float32))
        out.append(TrainView(view.camera, image, target))
    return out


def fit_reference(instance: Instance, config: DetectConfig, *, progress=True) -> Gaussians:
    """Stage 1: 3DGS_ref from the instance's point cloud, trained on the reference views."""
    check_capture(instance)
    config = config.resolved(instance)
    views = train_views(instance.reference)
    points, colors = instance.points, instance.colors
    if config.init_points == "interpolated":
        from splatkit.init_points import interpolated_points

        images = [cast(torch.Tensor, v.image).permute(1, 2, 0).numpy() for v in views]  # with_images: set
        extra, extra_colors = interpolated_points(points, [v.camera for v in views], images, seed=config.seed)
        points, colors = np.vstack([points, extra]), np.vstack([colors, extra_colors])
    init = Gaussians.from_points(points, colors, sh_degree=config.sh_degree)
    cfg = config.train_config("reference")
    return fit(init, views, cfg, extent=reference_extent(instance),
               progress="1/4 reference 3DGS" if progress else False).gaussians


def reference_extent(instance: Instance) -> float:
    """Scene extent of the reference capture (also used for the change model: one frame)."""
    return camera_extent([v.camera for v in instance.reference])


def _on_device(g: Gaussians, device: str) -> Gaussians:
    """``g`` on the torch device a ``device`` setting names (no copy when it is already there)."""
    from splatkit.train import resolve_device

    target = resolve_device(device)
    return g if g.means.device == target else g.to(target)


@torch.no_grad()
def render_views(g: Gaussians, cameras: list[Camera], *, backend="auto", change=False, device: str = "cpu"):
    """RGB (B, H, W, 3), alpha (B, H, W) and, with ``change``, change (B, H, W) renders, as NumPy arrays.

    The model is rendered on ``device`` (``"cpu"``, ``"cuda"``, ``"auto"``) and the images come back to the CPU.
    """
    g = _on_device(g, device)
    rgbs, alphas, changes = [], [], []
    for cam in cameras:
        out = rasterize(g, cam, extra={"change": change_stream(g, cam)} if change else None, backend=backend,
                        depth=False)
        assert out.rgb is not None and out.alpha is not None  # rendered with rgb=True
        rgbs.append(out.rgb.clamp(0, 1).permute(1, 2, 0).cpu().numpy())
        alphas.append(out.alpha.cpu().numpy())
        if change:
            changes.append(out.extra["change"][0].clamp(0, 1).cpu().numpy())
    return np.stack(rgbs), np.stack(alphas), (np.stack(changes) if change else None)


def _stack_images(views: list[View]) -> np.ndarray:
    return np.stack([v.image() for v in views])


def config_extractor(config: DetectConfig):
    """The feature extractor ``config`` names (``features``, ``weights``, ``feature_size``)."""
    from splatkit.features import get_extractor

    return get_extractor(config.features, weights=config.weights, input_size=config.feature_size)


def compare(rendered: np.ndarray, real: np.ndarray, config: DetectConfig, extractor=None,
            real_features=None) -> CandidateMasks:
    """Candidate masks of pose-aligned (rendered, real) image pairs, (B, H, W, 3) each.

    ``real_features``: the photos' ``image_features``, when they are compared with a second render.
    """
    return candidate_masks(rendered, real, extractor or config_extractor(config), seed=config.seed,
                           real_features=real_features)


def inference_candidates(g_ref: Gaussians, instance: Instance, config: DetectConfig, extractor=None):
    """Stage 2: 3DGS_ref rendered at the inference poses and the candidate masks of each view.

    Returns
    -------
    rendered : (B, H, W, 3) float32
    alpha : (B, H, W) float32
    masks : CandidateMasks
    """
    cameras = [v.camera for v in instance.inference]
    rendered, alpha, _ = render_views(g_ref, cameras, backend=config.backend, device=config.device)
    real = _stack_images(instance.inference)
    extractor = extractor or config_extractor(config)
    real_features = image_features(real, extractor)
    masks = compare(rendered, real, config, extractor, real_features)
    if config.relight != "none":
        # The Feature Difference baseline stays the paper's: the plain render against the photo.
        relit = _relit(g_ref, cameras, real, config)
        masks = replace(compare(relit, real, config, extractor, real_features), feature_diff=masks.feature_diff)
    return rendered, alpha, masks


def _relit(g: Gaussians, cameras: list[Camera], images: np.ndarray, config: DetectConfig) -> np.ndarray:
    """(B, H, W, 3) renders of ``g`` relit to the lighting of ``images`` (``config.relight``)."""
    from splatkit.relight import relight_renders

    return relight_renders(_on_device(g, config.device), cameras, images, config.relight, seed=config.seed,
                           backend=config.backend)


def change_targets(masks: np.ndarray, config: DetectConfig) -> np.ndarray:
    """(B, H, W) float32 targets of the change stream from (B, H, W) masks (``config.change_target``)."""
    if config.change_target == "binary":
        return (masks >= THRESHOLD).astype(np.float32)
    return np.asarray(masks, dtype=np.float32)


def supervision(masks: CandidateMasks, config: DetectConfig, views: list[View]) -> np.ndarray:
    """(B, H, W) change targets: the selected candidate masks, or external masks by stem."""
    if config.masks.startswith("external:"):
        h, w = masks.combined.shape[1:]
        external = load_external_masks(config.masks.split(":", 1)[1], [Path(v.name).stem for v in views], (h, w))
        return change_targets(external, config)
    return change_targets(masks.select(config.masks), config)


def fit_change(g_ref: Gaussians, instance: Instance, targets: np.ndarray, config: DetectConfig, *, progress=True):
    """Stage 3: Change-3DGS_inf from 3DGS_ref, RGB on the inference images + change on ``targets``."""
    init = g_ref.with_change(config.change_sh_degree, value=config.change_value_init,
                             opacity=config.change_opacity_init)
    if config.hull_seeds:
        init = add_hull_seeds(init, instance, targets, config)
    return fit(init, train_views(instance.inference, targets), config.resolved(instance).train_config("change"),
               extent=reference_extent(instance), progress="2/4 change 3DGS" if progress else False).gaussians


@torch.no_grad()
def add_hull_seeds(init: Gaussians, instance: Instance, targets: np.ndarray, config: DetectConfig) -> Gaussians:
    """``init`` plus Gaussians at the free-space hull of the marked silhouettes (``config.hull_seeds``)."""
    from splatkit.change_seeds import added_structure_seeds

    cameras = [v.camera for v in instance.inference]
    on_device = _on_device(init, config.device)
    renders = [rasterize(on_device, cam, backend=config.backend) for cam in cameras]
    # rendered with rgb=True: depth and alpha are set
    depths = np.stack([cast(torch.Tensor, r.depth).cpu().numpy() for r in renders])
    alphas = np.stack([cast(torch.Tensor, r.alpha).cpu().numpy() for r in renders])
    if not (alphas >= THRESHOLD).any():
        warnings.warn(f"{instance.name}: 3DGS_ref renders nothing opaque at the inference poses (are they registered "
                      "in the reference's frame?); no hull seeds", stacklevel=3)
        return init
    means = init.means.numpy()
    bounds = np.stack([np.percentile(means, 0.5, axis=0), np.percentile(means, 99.5, axis=0)])
    points, colors = added_structure_seeds(cameras, _stack_images(instance.inference), targets, depths, alphas,
                                           bounds)
    if len(points) == 0:
        return init
    seeds = Gaussians.from_points(points, colors, sh_degree=init.sh_degree).with_change(
        config.change_sh_degree, value=config.change_value_init, opacity=config.change_opacity_init)
    return Gaussians.concat([init, seeds])


def augment(
    g_change: Gaussians, instance: Instance, inf_targets: np.ndarray, config: DetectConfig, *, extractor=None,
    progress=True,
):
    """Stage 4: masks at the reference poses (Change-3DGS_inf vs I_ref), change-only fine-tune on both sets.

    Returns
    -------
    g_aug : Gaussians
    ref_masks : CandidateMasks
        The candidate masks of the reference views (what augmentation added).
    """
    cameras = [v.camera for v in instance.reference]
    rendered, _, _ = render_views(g_change, cameras, backend=config.backend, device=config.device)
    if config.relight != "none":
        rendered = _relit(g_change, cameras, _stack_images(instance.reference), config)
    ref_masks = compare(rendered, _stack_images(instance.reference), config, extractor)
    ref_targets = change_targets(ref_masks.select(config.masks if config.masks in MASK_KINDS else "fs"), config)
    views = train_views(instance.inference, inf_targets, with_images=False)
    views += train_views(instance.reference, ref_targets, with_images=False)
    g_aug = fit(g_change, views, config.resolved(instance).train_config("augment"), extent=reference_extent(instance),
                progress="3/4 augmented change" if progress else False).gaussians
    return g_aug, ref_masks


def render_masks(g: Gaussians, cameras: list[Camera], *, alpha_filter: bool = True, reference: Gaussians | None = None,
                 backend="auto", device: str = "cpu") -> ChangeMaps:
    """Stage 5: the multi-view change masks of any cameras (inference, held-out or a camera path).

    Parameters
    ----------
    g : Gaussians
        The change-aware model (Change-3DGS).
    cameras : list of Camera
    alpha_filter : bool
        Keep change only where the alpha is >= 0.5 (the paper's ``M = M_ren · 1(A_ren >= 0.5)``).
    reference : Gaussians, optional
        3DGS_ref. Its alpha is the paper's ``A_ren``, rendered alongside the reference image: it is
        low where the reference capture saw nothing, which is what the filter removes. Without it
        the change model's own alpha is used; that one is also low where an object was removed and
        the surface behind it was not reconstructed, and the filter then cuts true changes.
    backend, device : str
        Rasterizer and torch device (see :class:`DetectConfig`).

    Returns
    -------
    ChangeMaps
        ``alpha`` is the alpha the filter used.
    """
    if not g.has_change:
        raise InputError("render_masks needs a change-aware model (Gaussians with change channels), e.g. "
                         "RUN/change_3dgs.ply of a detect run")
    if not cameras:
        return ChangeMaps(np.zeros((0, 1, 1), np.float32), np.zeros((0, 1, 1), np.float32),
                          np.zeros((0, 1, 1), np.float32))
    _, alpha, change = render_views(g, cameras, backend=backend, change=True, device=device)
    if reference is not None:
        _, alpha, _ = render_views(reference, cameras, backend=backend, device=device)
    binary = change >= THRESHOLD
    if alpha_filter:
        binary &= alpha >= THRESHOLD
    return ChangeMaps(change.astype(np.float32), alpha.astype(np.float32), binary.astype(np.float32),
                      [c.name for c in cameras])


def check_capture(instance: Instance) -> None:
    """Reject, before any training, an instance the pipeline cannot take.

    Candidate masks are computed on batches of one size, so each capture (reference, inference)
    must have one image size.

    Raises
    ------
    InputError
        No reference or inference views, no 3D points, or several image sizes in one capture; the
        message names the images and the fix.
    """
    if not instance.reference:
        raise InputError(f"{instance.root}: no reference images (file names without 'test' in images/)")
    if not instance.inference:
        raise InputError(f"{instance.root}: no inference images (file names containing 'test' in images/)")
    if len(instance.points) == 0:
        raise InputError(f"{instance.root}: the COLMAP model has no 3D points to initialise the Gaussians")
    for which, views in (("reference", instance.reference), ("inference", instance.inference)):
        sizes: dict[tuple[int, int], list[str]] = {}
        for v in views:
            sizes.setdefault(v.camera.size, []).append(v.name)
        if len(sizes) > 1:
            listing = "; ".join(f"{w}x{h}: {', '.join(names[:3])}{' ...' if len(names) > 3 else ''}"
                                for (w, h), names in sorted(sizes.items()))
            raise InputError(
                f"{instance.root}: the {which} images have {len(sizes)} sizes after undistortion ({listing}); the "
                "change pipeline needs one size per capture. Photos from one camera register to one size with "
                "registration.camera_sharing='auto' or 'single' (--camera-sharing); otherwise resize them to one size")


__all__ = [
    "ChangeMaps", "train_views", "fit_reference", "reference_extent", "render_views", "compare",
    "inference_candidates", "change_targets", "supervision", "fit_change", "augment", "render_masks",
    "check_capture", "add_hull_seeds",
]
