"""3DGS densification (Kerbl et al. 2023): clone small and split large high-gradient Gaussians, prune
transparent and oversized ones, reset opacities; within a Gaussian budget when one is set.

The view-space gradient is measured in 3DGS's normalised device units (the pixel-space gradient times
``(W/2, H/2)``), so the paper's threshold 2e-4 applies unchanged. The optimiser passed in is
:class:`splatkit.train.Optimiser`, whose Adam moments follow every clone, split and prune.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import torch

from splatkit.gaussians import Gaussians, logit
from splatkit.raster.projection import quat_to_rotmat

if TYPE_CHECKING:
    from splatkit.train import Optimiser, TrainConfig


class DensifyStats:
    """Per-Gaussian view-space gradient sums, visibility counts and largest screen radius since the last
    densification (what :func:`densify_and_prune` reads)."""

    def __init__(self, n: int, device: torch.device | str = "cpu"):
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radius = torch.zeros(n, device=device)

    def add(self, means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> None:
        # Dense updates (adding 0 / taking the max with 0 where invisible) instead of boolean
        # indexing: the same values without the gathers and scatters.
        visible = radii > 0
        to_ndc = torch.tensor([width / 2.0, height / 2.0], device=means2d_grad.device)
        ndc_norm = (means2d_grad.detach() * to_ndc).norm(dim=-1)
        self.grad_sum += torch.where(visible, ndc_norm, 0.0)
        self.count += visible
        self.max_radius = torch.maximum(self.max_radius, torch.where(visible, radii.float(), 0.0))


def split_samples(g: Gaussians, generator: torch.Generator, n_samples: int = 2) -> Gaussians:
    """``n_samples`` Gaussians drawn inside each of ``g`` with scales / 1.6 (3DGS split)."""
    rep = g.subset(torch.arange(len(g), device=g.device).repeat(n_samples))
    scales = rep.scales.detach()
    # Drawn on the CPU generator whatever the device: a seed gives the same splits on every device.
    offsets = torch.randn(scales.shape, generator=generator).to(scales.device) * scales
    means = rep.means.detach() + (quat_to_rotmat(rep.quats.detach()) @ offsets[..., None])[..., 0]
    return replace(rep, means=means, log_scales=torch.log(scales / (0.8 * n_samples)))


def within_budget(hot: torch.Tensor, grads: torch.Tensor, room: int) -> torch.Tensor:
    """The ``room`` highest-gradient Gaussians of ``hot`` (all of them when they fit).

    A clone or a split adds one Gaussian, so densifying ``room`` of them fills the budget exactly;
    the pruning after each round frees room again, so a capped model keeps splitting and cloning
    where the view-space gradient is largest instead of freezing its layout (skipping a round that
    does not fit would: at 240x135, where most Gaussians are "hot", the model would never grow beyond
    its SfM initialisation and then only lose Gaussians to pruning).
    """
    n_hot = int(hot.sum())
    if n_hot <= room:
        return hot
    keep = torch.zeros_like(hot)
    if room > 0:
        keep[torch.topk(torch.where(hot, grads, torch.full_like(grads, -math.inf)), room).indices] = True
    return keep


def densify_and_prune(
    opt: Optimiser, stats: DensifyStats, config: TrainConfig, extent: float, step: int, generator: torch.Generator,
    *, prune_oversized: bool = True,
) -> bool:
    """Clone small / split large high-gradient Gaussians, then prune transparent and oversized ones.

    ``prune_oversized=False`` keeps Gaussians above the screen / world size limits (see
    ``TrainConfig.max_gaussians``).

    Returns
    -------
    bool
        True when ``config.max_gaussians`` left some high-gradient Gaussians undensified.
    """
    g = opt.gaussians
    n = len(g)
    grads = torch.nan_to_num(stats.grad_sum / stats.count, nan=0.0)
    max_scale = g.scales.detach().max(dim=1).values
    hot = grads >= config.densify_grad_threshold
    capped = False
    if config.max_gaussians is not None:
        room = config.max_gaussians - n
        capped = int(hot.sum()) > room
        hot = within_budget(hot, grads, room)
    small = max_scale <= config.percent_dense * extent
    clone, split = hot & small, hot & ~small
    if bool(clone.any() | split.any()):
        appended = Gaussians.concat([g.subset(clone).detach(), split_samples(g.subset(split).detach(), generator)])
        opt.rebuild(torch.nonzero(~split)[:, 0], appended)
        g = opt.gaussians
        grow = len(g) - (n - int(split.sum()))
        stats.max_radius = torch.cat([stats.max_radius[~split], stats.max_radius.new_zeros(grow)])

    prune = g.opacities.detach() < config.prune_opacity
    if g.change_opacity_logits is not None:
        prune &= torch.sigmoid(g.change_opacity_logits.detach()) < config.prune_opacity
    if step > config.opacity_reset_every and prune_oversized:
        prune |= stats.max_radius > config.max_screen_size
        prune |= g.scales.detach().max(dim=1).values > config.max_world_size * extent
    if bool(prune.any()) and not bool(prune.all()):
        opt.rebuild(torch.nonzero(~prune)[:, 0])
    return capped


def reset_opacities(opt: Optimiser, ceiling: float = 0.01) -> None:
    """Clamp opacity (and change opacity) to at most ``ceiling`` (3DGS opacity reset)."""
    cap = logit(ceiling)
    for name in ("opacity_logits", "change_opacity_logits"):
        if name in opt.names:
            opt.reset(name, torch.clamp_max(getattr(opt.gaussians, name).detach(), cap))


__all__ = ["DensifyStats", "densify_and_prune", "reset_opacities", "split_samples", "within_budget"]
