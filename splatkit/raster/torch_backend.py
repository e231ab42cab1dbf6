"""Reference compositing backend in plain torch: readable, differentiable by autograd, any device.

Each tile's Gaussians are laid out front to back in a padded ``(tiles, K, 256)`` block and
composited with ``cumprod``; tiles are processed in chunks so memory stays bounded by
``max_elements`` regardless of the scene size. Faster backends are tested against this one.

Compositing rules (the rasterizer contract, docs/DESIGN.md):

* ``power = -½ dᵀ Σ⁻¹ d`` with ``d`` from the Gaussian centre to the pixel centre; the Gaussian's
  support is its 3-sigma ellipse (``power >= -4.5``), so the image does not depend on the tiling.
* ``α = min(0.99, o · exp(power))``; contributions with ``α < 1/255`` are skipped.
* Front to back, ``T_i = Π_{j<i} (1 - α_j)``; a pixel stops before the Gaussian that would take its
  transmittance below ``1e-4``. ``C = Σ c_i α_i T_i + T_end · background``.
* Every extra stream has its own opacities, its own transmittance and its own stop, over the same
  projected geometry and depth order; its background is 0.
"""

from __future__ import annotations

import torch

from splatkit.raster.projection import TILE, TileBins

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
POWER_MIN = -4.5  # 3-sigma ellipse


def _chunks(tile_ranges: torch.Tensor, max_elements: int):
    """Consecutive tile ranges ``(t0, t1, k_max)`` with ``(t1 - t0) * k_max * 256 <= max_elements``."""
    counts = (tile_ranges[1:] - tile_ranges[:-1]).tolist()
    t0, k_max = 0, 0
    for t, k in enumerate(counts):
        k_new = max(k_max, k)
        if t > t0 and (t + 1 - t0) * k_new * TILE * TILE > max_elements:
            yield t0, t, k_max
            t0, k_new = t, k
        k_max = k_new
    if counts:
        yield t0, len(counts), k_max


def _weights(alpha: torch.Tensor) -> torch.Tensor:
    """Blending weights ``α_i T_i`` of a front-to-back stack ``(..., K, P)``, with the early stop."""
    transmittance_after = torch.cumprod(1.0 - alpha, dim=-2)
    keep = (transmittance_after >= T_MIN).to(alpha.dtype)  # a prefix along K: T only decreases
    transmittance_before = torch.cat([torch.ones_like(alpha[..., :1, :]), transmittance_after[..., :-1, :]], dim=-2)
    return alpha * transmittance_before * keep


def _alpha(opacity: torch.Tensor, falloff: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    alpha = torch.clamp_max(opacity[..., None] * falloff, ALPHA_MAX)
    return torch.where(inside & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))


def _chunk_falloffs(means2d: torch.Tensor, conics: torch.Tensor, bins: TileBins, max_elements: int):
    """Per chunk of tiles: ``(tiles (T,), gid (T, K), falloff (T, K, P), inside (T, K, P))``, front to back.

    ``gid`` pads each tile's depth-sorted Gaussians to the chunk's longest list (padding slots are
    not ``inside``); ``falloff = exp(min(power, 0))`` at the tile's ``P = 256`` pixel centres.
    """
    device, dtype = means2d.device, means2d.dtype
    local = torch.arange(TILE * TILE, device=device)
    pix_dx, pix_dy = (local % TILE).to(dtype) + 0.5, (local // TILE).to(dtype) + 0.5
    for t0, t1, k_max in _chunks(bins.tile_ranges, max_elements):
        if k_max == 0:
            continue
        tiles = torch.arange(t0, t1, device=device)
        start = bins.tile_ranges[t0:t1]
        count = bins.tile_ranges[t0 + 1 : t1 + 1] - start
        slot = torch.arange(k_max, device=device)
        valid = slot[None, :] < count[:, None]  # (T, K)
        index = torch.where(valid, start[:, None] + slot[None, :], torch.zeros_like(valid, dtype=torch.long))
        gid = bins.gaussian_ids[index]  # (T, K)

        px = ((tiles % bins.tiles_x) * TILE).to(dtype)[:, None] + pix_dx[None, :]  # (T, P)
        py = ((tiles // bins.tiles_x) * TILE).to(dtype)[:, None] + pix_dy[None, :]
        dx = px[:, None, :] - means2d[gid, 0][:, :, None]  # (T, K, P)
        dy = py[:, None, :] - means2d[gid, 1][:, :, None]
        a, b, c = conics[gid, 0][..., None], conics[gid, 1][..., None], conics[gid, 2][..., None]
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        inside = valid[..., None] & (power <= 0) & (power >= POWER_MIN)
        yield tiles, gid, torch.exp(torch.clamp_max(power, 0.0)), inside


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
    background: torch.Tensor,
    extra_values: torch.Tensor | None = None,
    extra_opacities: torch.Tensor | None = None,
    max_elements: int = 1 << 24,
    main: bool = True,
):
    """Alpha-composite projected Gaussians tile by tile.

    Parameters
    ----------
    means2d : (N, 2) float
        Pixel coordinates of the centres.
    conics : (N, 3) float
        Inverse 2D covariances ``(a, b, c)``.
    opacities : (N,) float
        Opacities in [0, 1].
    colors : (N, C) float
        Values composited with ``opacities``.
    bins : TileBins
        Output of :func:`~splatkit.raster.projection.bin_gaussians`.
    width, height : int
        Image size.
    background : (C,) float
        Added with weight ``T_end``.
    extra_values : (N, E) float, optional
        A second stream composited with ``extra_opacities``.
    extra_opacities : (N,) float, optional
    max_elements : int
        Bound on the size of the padded per-chunk block (memory control).
    main : bool
        False: only the extra stream is wanted (``image`` and ``alpha`` are returned as None; this
        reference still computes them, the fast backend skips them).

    Returns
    -------
    image : (H, W, C) or None
    alpha : (H, W) or None
        ``1 - T_end`` of the main stream.
    extra : (H, W, E) or None
    extra_alpha : (H, W) or None
    """
    device, dtype = means2d.device, means2d.dtype
    has_extra = extra_values is not None
    n_tiles = bins.tiles_x * bins.tiles_y
    n_pix = TILE * TILE
    channels = colors.shape[1]
    out = torch.zeros(n_tiles, n_pix, channels, device=device, dtype=dtype)
    out_alpha = torch.zeros(n_tiles, n_pix, device=device, dtype=dtype)
    if extra_values is not None:
        out_extra = torch.zeros(n_tiles, n_pix, extra_values.shape[1], device=device, dtype=dtype)
        out_extra_alpha = torch.zeros(n_tiles, n_pix, device=device, dtype=dtype)

    for tiles, gid, falloff, inside in _chunk_falloffs(means2d, conics, bins, max_elements):
        weights = _weights(_alpha(opacities[gid], falloff, inside))  # (T, K, P)
        out = out.index_put((tiles,), torch.einsum("tkp,tkc->tpc", weights, colors[gid]))
        out_alpha = out_alpha.index_put((tiles,), weights.sum(1))
        if extra_values is not None and extra_opacities is not None:
            weights_extra = _weights(_alpha(extra_opacities[gid], falloff, inside))
            out_extra = out_extra.index_put((tiles,), torch.einsum("tkp,tkc->tpc", weights_extra, extra_values[gid]))
            out_extra_alpha = out_extra_alpha.index_put((tiles,), weights_extra.sum(1))

    image = out + (1.0 - out_alpha)[..., None] * background
    results: list[torch.Tensor | None] = [_untile(image, bins, width, height), _untile(out_alpha, bins, width, height)]
    if has_extra:
        results += [_untile(out_extra, bins, width, height), _untile(out_extra_alpha, bins, width, height)]
    else:
        results += [None, None]
    if not main:
        results[:2] = [None, None]
    return tuple(results)


@torch.no_grad()
def blend_weights(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
    max_elements: int = 1 << 24,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The compositing weights ``w = α_i T_i`` of every (pixel, Gaussian) pair that contributes.

    With the geometry and opacities fixed, :func:`composite`'s image is linear in the colours:
    ``image[p] = Σ_i w[p, i] colors[i] + (1 - Σ_i w[p, i]) background``.

    Parameters
    ----------
    means2d, conics, opacities, bins, width, height, max_elements
        As :func:`composite`.

    Returns
    -------
    pixels : (nnz,) int64
        Row-major pixel index ``row * width + column``.
    gaussians : (nnz,) int64
        Gaussian index.
    weights : (nnz,) float
        Positive weights in the inputs' dtype, one per pair.
    """
    device = means2d.device
    pixels, gaussians, weights = [], [], []
    local = torch.arange(TILE * TILE, device=device)
    for tiles, gid, falloff, inside in _chunk_falloffs(means2d, conics, bins, max_elements):
        w = _weights(_alpha(opacities[gid], falloff, inside))  # (T, K, P)
        t, k, p = torch.nonzero(w > 0, as_tuple=True)
        column = (tiles[t] % bins.tiles_x) * TILE + local[p] % TILE
        row = (tiles[t] // bins.tiles_x) * TILE + local[p] // TILE
        in_image = (column < width) & (row < height)
        pixels.append((row * width + column)[in_image])
        gaussians.append(gid[t, k][in_image])
        weights.append(w[t, k, p][in_image])
    if not pixels:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return empty, empty.clone(), means2d.new_zeros(0)
    return torch.cat(pixels), torch.cat(gaussians), torch.cat(weights)


def _untile(x: torch.Tensor, bins: TileBins, width: int, height: int) -> torch.Tensor:
    """(T, 256, ...) per-tile pixels -> (H, W, ...) image cropped to the real size."""
    rest = x.shape[2:]
    x = x.reshape(bins.tiles_y, bins.tiles_x, TILE, TILE, *rest)
    x = x.transpose(1, 2).reshape(bins.tiles_y * TILE, bins.tiles_x * TILE, *rest)
    return x[:height, :width]
