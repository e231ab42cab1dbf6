"""Fast CPU compositing backend: numba tile kernels with a hand-written backward.

Same API, outputs and compositing rules as the readable reference
:func:`splatkit.raster.torch_backend.composite` (read its docstring for the rules); this module only
changes *how* they are evaluated:

* **Forward** (:func:`_forward_kernel`), parallel over 16x16 tiles (``prange``): each tile walks its
  depth-sorted Gaussians front to back and, for each, touches only the pixels of the tile inside
  its footprint -- the ellipse where ``o·exp(power) >= 1/255`` and ``power >= -4.5``, solved
  row by row (:func:`_footprint`, once per Gaussian and call; :func:`_row_span`) and padded by the rounding error of
  ``power``, so the exact per-pixel tests still decide. Each row's falloffs come first, in one loop that LLVM
  vectorises (:func:`_row_falloffs`: the power and an inlined ``exp`` with the C library's bits,
  :mod:`splatkit.raster.numba_expf`), and the compositing loop over the row's pixels reads them: its chain of
  dependent operations per pixel no longer waits on a call to ``expf``. Where gradients will be needed it stores
  every ``exp(power)`` it evaluates (-1 where ``power`` is out of range), in one block per
  intersection (the cells of the Gaussian's pixel box in the tile), for the backward. Per-pixel
  state (transmittance, accumulated colour, "done" flags) of both streams lives in small per-tile
  arrays; a tile stops as soon as every pixel of both streams has stopped. It keeps, per pixel, the final
  transmittance and the index of the Gaussian where the pixel stopped -- everything the
  backward needs; nothing of size (pixels x Gaussians).
* **Backward** (:func:`_backward_kernel`), again parallel over tiles, walks each tile back to
  front from the final transmittance as 3DGS does (``T_i = T_{i+1} / (1 - α_i)``) with the
  colour "behind" each Gaussian accumulated on the way. It reads the forward's stored falloffs
  instead of evaluating ``exp`` again (a third of its time; the values are the same bits, and every
  pixel it visits the forward visited), and a saved -1 tells it where the forward's power test
  failed, without computing the power again. The tile's upstream gradients are copied
  into one contiguous per-tile block first, and each Gaussian's colour gradients are summed in a
  small local vector that is written to its buffer row once (in the same order, so bit for bit
  the same sums): per-pixel read-modify-writes of the shared buffer, which the compiler cannot keep
  in registers (it cannot rule out aliasing), cost a third of the backward.
  Where neither ``means2d`` nor ``conics`` needs a gradient (the fine-tune of the change channels
  alone) the geometry gradient is not computed.
* **Only live intersections, packed Gaussians** (:func:`_live_intersections`, :func:`_first_seen_order`).
  The bins give a Gaussian every tile its 3-sigma square touches; its pixel box, bounded by its
  opacity as well, reaches fewer (about 40% of a trained model's intersections see no pixel of their
  tile). Those are dropped before the kernels run -- they composite nothing and their gradients are
  0 -- and the Gaussians left are copied, in the order the tiles first meet them, into packed
  arrays, so a tile's next Gaussian is mostly near its last one in memory. Outputs and gradients are
  the same bits as on the full bins in the model's order (tested).
* **Race-free gradients: per-intersection buffers.** A tile writes the gradient contributions of
  its Gaussians into the rows of an ``(intersections, D)`` buffer that belong to that tile (row
  ``k`` is live intersection ``k``, of exactly one tile), so no two threads ever write the same
  memory and no atomics are needed. One serial pass (:func:`_reduce_kernel`, a few ms) then sums
  the rows into the model's per-Gaussian gradients in intersection order, so the result is
  deterministic and independent of the thread count and schedule (per-thread buffers would not
  be once tiles are handed out dynamically, and would cost ``threads x N x D``).
* **Load balance**: tiles differ in cost by orders of magnitude (sky vs clutter), so the kernels
  run under ``numba.parallel_chunksize(1)`` (dynamic, one tile at a time) instead of numba's
  default static split.
* **Unsigned indices in the per-pixel loops.** numba wraps a negative signed index (Python's
  ``a[-1]``): a compare and a select on every array access. The cells' pixel, falloff and column
  indices and the Gaussian's row are cast to ``np.uint64``, which has no such branch: the same
  bits, fewer instructions per cell (benchmarks/README.md, "Training step against a baseline
  revision"). They are cast where they index, never mixed into arithmetic with signed integers
  (numba would promote the sum to float64).
* **Channel counts and flags are compile-time constants** (:func:`_channel_token`, :func:`_flag`): the
  per-pixel loops over the colour and extra channels are unrolled in one specialisation per count, and
  each combination of streams and saved state compiles without the code it does not run (the one-stream
  compositing of the reference stage gains most; benchmarks/README.md, "Training step against a
  baseline revision").

Precision follows the reference exactly where it decides something: ``power``, ``exp`` and ``α``
are computed in the inputs' dtype (float32 on the production path, float64 in gradchecks; the
kernels are compiled for both), the transmittance is accumulated in float64 and rounded to the
dtype before the ``T >= 1e-4`` test -- which is what ``torch.cumprod`` does on the CPU -- so
both backends include the same Gaussians in every pixel. Sums and all gradient arithmetic are in
float64 and the results are cast back to the inputs' dtype. The forward is compiled without fast-math
(its inclusion tests must see the reference's bits); the backward with it (``_JIT_BACKWARD``): its float64
sums may be contracted and reordered, and its gradients stay within about 1e-15 of the exact order's
(tested against the reference at 1e-12 of each gradient's scale).
"""

from __future__ import annotations

import math
import threading

import numba
import numpy as np
import torch
from numba import njit, prange
from numba.extending import overload
from numba.np import numpy_support

from splatkit.raster.numba_expf import exp_like
from splatkit.raster.numba_project import project_gaussians, sh_colors
from splatkit.raster.numba_threads import configure_numba
from splatkit.raster.projection import TILE, Projected, TileBins
from splatkit.raster.torch_backend import ALPHA_MAX, ALPHA_MIN, POWER_MIN, T_MIN

configure_numba()

# The front door picks up project_gaussians / sh_colors / bin_gaussians from a backend module.
__all__ = ["composite", "blend_weights", "bin_gaussians", "project_gaussians", "sh_colors"]

_JIT = dict(cache=True, fastmath=False, nogil=True)
# The backward takes its decisions from the forward's saved state (stop indices, falloffs) and
# repeats only single-operation tests (``o·G >= 1/255``) that fast-math cannot change, so LLVM may
# contract and reorder its float64 sums: 1.12x, gradients within ~1e-15 relative of the exact order.
# The forward stays exact: reordering its arithmetic moves its inclusion tests off the reference's.
_JIT_BACKWARD = dict(_JIT, fastmath=True)

_NO_LIMIT = 1 << 40  # pixel coordinates are clamped far inside int64 before rounding

# Index of each constant in the ``consts`` array handed to the kernels in the inputs' dtype
# (numba would promote a float32 expression with a Python float literal to float64).
_HALF, _POWER_MIN, _ALPHA_MAX, _ALPHA_MIN, _T_MIN, _ONE = range(6)


def _constants(dtype: np.dtype) -> np.ndarray:
    return np.array([0.5, POWER_MIN, ALPHA_MAX, ALPHA_MIN, T_MIN, 1.0], dtype=dtype)


@njit(**_JIT)
def _footprint(a, b, c, opacity, eps):
    """Squared-Mahalanobis bound ``level`` of the pixels that can see a Gaussian, and its extents.

    A pixel sees a Gaussian only where ``power >= -4.5`` (3-sigma) and ``o·exp(power) >= 1/255``,
    i.e. inside the ellipse ``dᵀQd <= 2 level`` with ``level = min(4.5, ln(255 o))``. The level is
    padded by the rounding error of ``power`` in the inputs' dtype (``eps`` times the size of its
    terms at the ellipse's extremes) so the pruning never drops a pixel the exact per-pixel tests
    would keep. Returns ``(ex, ey, w0, w1, shear)``: the half-extents of the padded ellipse and
    the terms of its row half-width ``sqrt(w0 - w1 dy²)`` about the centre ``mx - shear·dy`` of
    the row at offset ``dy`` (:func:`_row_span`). ``ex < 0`` means nothing is seen, ``ex = inf`` a
    degenerate conic (non-positive determinant after rounding) that gets the whole tile.
    Float64: it only prunes.
    """
    a, b, c, opacity = np.float64(a), np.float64(b), np.float64(c), np.float64(opacity)
    if not (opacity * 255.0 >= 1.0 - 1e-6):
        return -1.0, -1.0, 0.0, 0.0, 0.0
    level = min(-POWER_MIN, math.log(255.0 * opacity))
    det = a * c - b * b
    if not (det > 0.0) or not (a > 0.0) or not (c > 0.0):
        return np.inf, np.inf, 0.0, 0.0, 0.0
    ex2, ey2 = 2.0 * level * c / det, 2.0 * level * a / det
    terms = a * ex2 + c * ey2 + 2.0 * abs(b) * math.sqrt(ex2 * ey2)
    two_level = 2.0 * (level + 1e-4 + 8.0 * eps * terms)
    ex, ey = math.sqrt(two_level * c / det), math.sqrt(two_level * a / det)
    return ex, ey, two_level / a, det / (a * a), b / a


@njit(parallel=True, **_JIT)
def _footprints_kernel(means2d, conics, opacities, x_opacities, has_main, has_extra, eps, out, boxes):
    """:func:`_footprint` of every Gaussian into ``out`` (N, 5) float64: ``(ex, ey, w0, w1, shear)``,
    and its pixel box into ``boxes`` (N, 4) int64: columns ``[x0, x1)``, rows ``[y0, y1)``.

    Bounded by the larger opacity of the streams that composite. Once per call, not once per
    (Gaussian, tile) pair: a Gaussian touches about three tiles; :func:`_live_intersections` reads
    the boxes, the kernels the packed copies of both.
    """
    zero = opacities.dtype.type(0.0)
    for g in prange(conics.shape[0]):
        o = opacities[g] if has_main else zero
        xo = x_opacities[g] if has_extra else zero
        ex, ey, out[g, 2], out[g, 3], out[g, 4] = _footprint(conics[g, 0], conics[g, 1], conics[g, 2], max(o, xo), eps)
        out[g, 0], out[g, 1] = ex, ey
        if ex < 0.0:
            boxes[g, 0] = boxes[g, 1] = boxes[g, 2] = boxes[g, 3] = 0
        else:
            boxes[g, 0], boxes[g, 1] = _span(means2d[g, 0] - ex, means2d[g, 0] + ex, 0, _NO_LIMIT)
            boxes[g, 2], boxes[g, 3] = _span(means2d[g, 1] - ey, means2d[g, 1] + ey, 0, _NO_LIMIT)


@njit(**_JIT)
def _span(lo, hi, start, size):
    """Indices ``[j0, j1)`` (from ``start``, within ``[0, size)``) of the pixel centres ``j + 0.5`` in ``[lo, hi]``.

    Infinite or huge bounds are clamped first (an infinite extent spans everything).
    """
    lo, hi = max(lo, -1e12), min(hi, 1e12)
    j0 = max(0, int(math.ceil(lo - 0.5)) - start)
    j1 = min(size, int(math.floor(hi - 0.5)) + 1 - start)
    return j0, max(j0, j1)


@njit(**_JIT)
def _tile_box(boxes, g, tx0, ty0, tw, th):
    """Tile-local rows ``[y0, y1)`` and columns ``[x0, x1)`` of Gaussian ``g``'s pixel box."""
    x0, y0 = max(0, boxes[g, 0] - tx0), max(0, boxes[g, 2] - ty0)
    x1, y1 = min(tw, boxes[g, 1] - tx0), min(th, boxes[g, 3] - ty0)
    return y0, max(y0, y1), x0, max(x0, x1)


@njit(**_JIT)
def _tile_origin(tile, tiles_x, width, height):
    """Pixel origin ``(tx0, ty0)`` and size ``(tw, th)`` of ``tile`` (row-major; edge tiles are cut)."""
    tx0, ty0 = (tile % tiles_x) * TILE, (tile // tiles_x) * TILE
    return tx0, ty0, min(TILE, width - tx0), min(TILE, height - ty0)


@njit(parallel=True, **_JIT)
def _live_kernel(gids, tile_ranges, tiles_x, width, height, boxes, live_ranges, live_gids, cells, fill):
    """The intersections whose pixel box reaches into their tile, in their order.

    ``fill`` False: ``live_ranges[tile + 1]`` = their count per tile. ``fill`` True (with
    ``live_ranges`` their running sum): their Gaussians into ``live_gids`` and the cells of each one's
    box in its tile into ``cells[k + 1]`` (the running sum gives each its block of saved falloffs).
    """
    for tile in prange(tile_ranges.shape[0] - 1):
        tx0, ty0, tw, th = _tile_origin(tile, tiles_x, width, height)
        n = 0
        for k in range(tile_ranges[tile], tile_ranges[tile + 1]):
            g = gids[k]
            y0, y1, x0, x1 = _tile_box(boxes, g, tx0, ty0, tw, th)
            if y1 > y0 and x1 > x0:
                if fill:
                    live_gids[live_ranges[tile] + n] = g
                    cells[live_ranges[tile] + n + 1] = (y1 - y0) * (x1 - x0)
                n += 1
        if not fill:
            live_ranges[tile + 1] = n


@njit(**_JIT)
def _first_seen_order(gids, n):
    """The Gaussians of ``gids`` in the order of their first intersection, and ``gids`` renumbered in it.

    Returns ``order`` (M,) int64 (each Gaussian of ``gids`` once) and ``local`` (I,) int64 with
    ``order[local] == gids``.
    """
    rank = np.full(n, -1, np.int64)
    order = np.empty(n, np.int64)
    local = np.empty(gids.shape[0], np.int64)
    m = 0
    for k in range(gids.shape[0]):
        g = gids[k]
        if rank[g] < 0:
            rank[g] = m
            order[m] = g
            m += 1
        local[k] = rank[g]
    return order[:m], local


def _live_intersections(gids, tile_ranges, tiles_x, width, height, boxes):
    """The intersections that can composite -- their pixel box reaches their tile -- and their box cells.

    The bins give a Gaussian every tile its 3-sigma square touches (as the reference does); its pixel
    box, bounded by its opacity as well, reaches fewer -- about 40% of a trained model's
    intersections see no pixel of their tile. They composite nothing and have zero gradients, so the
    kernels run on the rest alone: the same bits, without loading the dead ones' parameters.

    Returns
    -------
    live_gids (L,) int64, live_ranges (T + 1,) int64
        The live intersections' Gaussians and per-tile ranges (as ``TileBins``).
    falloff_offsets (L + 1,) int64
        Where each one's block of saved falloffs starts (the running sum of its box cells).
    """
    live_ranges = np.zeros(tile_ranges.shape[0], np.int64)
    unused = np.empty(0, np.int64)  # the counting pass writes live_ranges alone
    _live_kernel(gids, tile_ranges, tiles_x, width, height, boxes, live_ranges, unused, unused, False)
    np.cumsum(live_ranges, out=live_ranges)
    live_gids = np.empty(live_ranges[-1], np.int64)
    falloff_offsets = np.zeros(live_gids.shape[0] + 1, np.int64)
    _live_kernel(gids, tile_ranges, tiles_x, width, height, boxes, live_ranges, live_gids, falloff_offsets, True)
    np.cumsum(falloff_offsets, out=falloff_offsets)
    return live_gids, live_ranges, falloff_offsets


#: Boxes at most this many columns wide (in the tile) are walked whole: the per-pixel tests reject
#: the corners at less cost than a row span's square root and rounding (most Gaussians of a trained
#: model cover a few pixels per row). The kept pixels, outputs and gradients are the same for any
#: value (tested); it is read at each call and handed to both kernels.
SPAN_MIN_WIDTH = 8


@njit(**_JIT)
def _row_span(footprints, g, mx, dy, tx0, x0, x1, span_min_width):
    """Tile-local columns of one pixel row (offset ``dy`` from the centre) inside the ellipse.

    The solutions ``dx`` of ``a dx² + 2 b dy dx + c dy² <= 2 level`` (float64, padded by 1e-3 px; a row
    just past the ellipse's extreme gets that padding alone), within the box's columns ``[x0, x1)``;
    the whole of ``[x0, x1)`` for a box of at most ``span_min_width`` columns. The forward and the
    backward walk the same cells (the backward reads the falloffs the forward saved there).
    """
    if footprints[g, 0] == np.inf or x1 - x0 <= span_min_width:
        return x0, x1
    dy = np.float64(dy)
    half_width = math.sqrt(max(footprints[g, 2] - footprints[g, 3] * dy * dy, 0.0)) + 1e-3
    centre = mx - footprints[g, 4] * dy
    lo, hi = _span(centre - half_width, centre + half_width, tx0, x1)
    lo = max(lo, x0)
    return lo, max(lo, hi)


def _like(value, like):
    """``value`` rounded to the type of the scalar ``like``: float64 -> float32 where ``like`` is float32.

    In the kernels (the overload below) this is one conversion instruction, where a store into a
    one-element array of the dtype and a load back would go through memory.
    """
    return type(like)(value)


@overload(_like, jit_options=dict(cache=True))
def _like_overload(value, like):
    target = numpy_support.as_dtype(like).type

    def impl(value, like):
        return target(value)

    return impl


@njit(inline="always", error_model="numpy", **_JIT)
def _row_falloffs(pix_x, tx0, x0, x1, mx, dy, a, b, c, half, power_min, one, row):
    """``row[lx]``: the falloff ``exp(power)`` of the pixels ``x0 <= lx < x1`` of one tile row, -1 where ``power``
    is out of ``[power_min, 0]``.

    The reference's expression for ``power``, operation for operation, in the inputs' dtype, and its ``exp``
    (of a float32: :func:`~splatkit.raster.numba_expf.expf`, the C library's bits) evaluated on every pixel of
    the span and selected: no branch and no call, so LLVM vectorises the loop. In the compositing loop that
    follows, each pixel's long chain of dependent operations no longer starts with an ``exp``.
    """
    for lx in range(x0, x1):
        dx = pix_x[np.uint64(tx0 + lx)] - mx
        power = -half * (a * dx * dx + c * dy * dy) - b * dx * dy
        inside = (power <= 0) & (power >= power_min)
        falloff = exp_like(power)
        row[np.uint64(lx)] = falloff if inside else -one


# Per-pixel stream state bits: a pixel is skipped once both of its streams have stopped.
_MAIN_DONE, _EXTRA_DONE, _BOTH_DONE = 1, 2, 3


@njit(parallel=True, **_JIT)
def _forward_kernel(means2d, conics, opacities, colors, x_opacities, x_values, main_flag, extra_flag, gids, tile_ranges,
                    tiles_x, pix_x, pix_y, background, consts, footprints, boxes, falloff_offsets, span_min_width,
                    channels, x_channels, falloffs_flag, falloffs, weights_flag, weights, image, alpha, x_image,
                    x_alpha, t_end, x_t_end, n_stop, x_n_stop):
    """Front-to-back compositing of every tile; writes the outputs in place.

    Parameters
    ----------
    means2d (M, 2), conics (M, 3), opacities (M,), colors (M, C), x_opacities (M,), x_values (M, E)
        Screen-space Gaussians in one float dtype (``x_`` = extra stream; ``E = 0`` without it),
        packed: the M that ``gids`` names, in its first-seen order (:func:`_first_seen_order`).
    main_flag, extra_flag : tuple
        :func:`_flag` of which streams to composite (``has_main``, ``has_extra``; no main stream: the
        extra stream alone, for change-only training; the main outputs are then the background and 0).
    gids (I,) int64, tile_ranges (T + 1,) int64, tiles_x : int
        The tile bins' live intersections (:func:`_live_intersections`: each Gaussian's pixel box
        reaches into its tile), numbered as the packed arrays.
    pix_x (W,), pix_y (H,)
        Pixel-centre coordinates ``j + 0.5`` / ``i + 0.5`` in the dtype.
    background (C,) float64, consts (6,) dtype
    footprints (M, 5) float64, boxes (M, 4) int64
        :func:`_footprints_kernel` of the packed Gaussians.
    span_min_width : int
        Boxes at most this wide are walked whole (:data:`SPAN_MIN_WIDTH`, :func:`_row_span`).
    channels, x_channels : tuple
        Of ``C`` and ``E`` elements (:func:`_channel_token`): the channel counts as compile-time constants.
    falloff_offsets (I + 1,) int64, falloffs_flag : tuple, falloffs (falloff_offsets[-1],) dtype
        Where ``falloffs_flag`` is set, every ``exp(power)`` evaluated (-1 where ``power`` is out of range,
        the backward's test) is stored in the block of its intersection (cells of its tile box,
        :func:`_live_intersections`), so the backward reads the same values instead of evaluating
        ``exp`` again (a third of the backward's time).
    weights_flag : tuple, weights (falloff_offsets[-1],) float64
        Where ``weights_flag`` is set, the main stream's blending weight ``α T`` of every pixel a Gaussian
        contributes to, in the cell layout of ``falloffs`` (the other cells are left as they are:
        :func:`blend_weights` hands in zeros).
    image (H, W, C), alpha (H, W), x_image (H, W, E), x_alpha (H, W)
        Outputs in the dtype.
    t_end, x_t_end (H, W) float64; n_stop, x_n_stop (H, W) int32
        Saved for the backward: final transmittance, and the index in the tile's live list of the
        Gaussian at which the pixel stopped (the list's length when it never did).
    """
    has_main, has_extra = len(main_flag) > 0, len(extra_flag) > 0
    save_falloffs, save_weights = len(falloffs_flag) > 0, len(weights_flag) > 0
    height, width = alpha.shape
    n_ch, n_x = len(channels), len(x_channels)
    half, power_min, alpha_max = consts[_HALF], consts[_POWER_MIN], consts[_ALPHA_MAX]
    alpha_min, t_min, one = consts[_ALPHA_MIN], consts[_T_MIN], consts[_ONE]
    n_tiles = tile_ranges.shape[0] - 1
    for tile in prange(n_tiles):
        start, end = tile_ranges[tile], tile_ranges[tile + 1]
        tx0, ty0, tw, th = _tile_origin(tile, tiles_x, width, height)
        n_pix = tw * th
        trans = np.ones(n_pix)
        x_trans = np.ones(n_pix)
        acc = np.zeros((n_pix, n_ch))
        x_acc = np.zeros((n_pix, n_x))
        acc_w = np.zeros(n_pix)
        x_acc_w = np.zeros(n_pix)
        stop = np.full(n_pix, end - start if has_main else 0, np.int32)
        x_stop = np.full(n_pix, end - start, np.int32)
        state = np.full(n_pix, np.uint8((0 if has_extra else _EXTRA_DONE) | (0 if has_main else _MAIN_DONE)))
        running = n_pix * (int(has_main) + int(has_extra))  # (pixel, stream) pairs still compositing
        col = np.empty(n_ch)  # the current Gaussian's values in float64, out of the pixel loop
        x_col = np.empty(n_x)
        row = np.empty(tw, image.dtype)  # the current row's falloffs (:func:`_row_falloffs`)
        for k in range(start, end):
            if running == 0:
                break
            g = np.uint64(gids[k])
            mx, my = means2d[g, 0], means2d[g, 1]
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            xo = x_opacities[g] if has_extra else o
            for ch in range(n_ch):
                col[ch] = colors[g, ch]
            for ch in range(n_x):
                x_col[ch] = x_values[g, ch]
            y0, y1, bx0, bx1 = _tile_box(boxes, g, tx0, ty0, tw, th)
            # This intersection's block of saved falloffs: cell (ly, lx) of its box, row-major.
            cell0 = falloff_offsets[k] - y0 * (bx1 - bx0) - bx0
            for ly in range(y0, y1):
                dy = pix_y[ty0 + ly] - my
                x0, x1 = _row_span(footprints, g, mx, dy, tx0, bx0, bx1, span_min_width)
                _row_falloffs(pix_x, tx0, x0, x1, mx, dy, a, b, c, half, power_min, one, row)
                for lx in range(x0, x1):
                    p = np.uint64(ly * tw + lx)
                    cell = np.uint64(cell0 + ly * (bx1 - bx0) + lx)
                    if state[p] == _BOTH_DONE:
                        continue
                    falloff = row[np.uint64(lx)]
                    if save_falloffs:
                        falloffs[cell] = falloff  # -1 outside
                    if falloff < 0:
                        continue
                    if has_main and not state[p] & _MAIN_DONE:
                        al = min(alpha_max, o * falloff)
                        if al >= alpha_min:
                            t_new = trans[p] * (one - al)
                            if _like(t_new, t_min) < t_min:
                                state[p] |= _MAIN_DONE
                                stop[p] = k - start
                                running -= 1
                            else:
                                w = al * trans[p]
                                for ch in range(n_ch):
                                    acc[p, ch] += w * col[ch]
                                acc_w[p] += w
                                trans[p] = t_new
                                if save_weights:
                                    weights[cell] = w
                    if has_extra and not state[p] & _EXTRA_DONE:
                        al = min(alpha_max, xo * falloff)
                        if al >= alpha_min:
                            t_new = x_trans[p] * (one - al)
                            if _like(t_new, t_min) < t_min:
                                state[p] |= _EXTRA_DONE
                                x_stop[p] = k - start
                                running -= 1
                            else:
                                w = al * x_trans[p]
                                for ch in range(n_x):
                                    x_acc[p, ch] += w * x_col[ch]
                                x_acc_w[p] += w
                                x_trans[p] = t_new
        for ly in range(th):
            for lx in range(tw):
                p = ly * tw + lx
                i, j = ty0 + ly, tx0 + lx
                for ch in range(n_ch):
                    image[i, j, ch] = acc[p, ch] + (1.0 - acc_w[p]) * background[ch]
                alpha[i, j] = acc_w[p]
                t_end[i, j] = trans[p]
                n_stop[i, j] = stop[p]
                if has_extra:
                    for ch in range(n_x):
                        x_image[i, j, ch] = x_acc[p, ch]
                    x_alpha[i, j] = x_acc_w[p]
                    x_t_end[i, j] = x_trans[p]
                    x_n_stop[i, j] = x_stop[p]


# Columns of the per-intersection gradient buffer; colours and extra values follow.
_G_MX, _G_MY, _G_A, _G_B, _G_C, _G_O, _G_XO = range(7)
_G_COLORS = 7


@njit(parallel=True, **_JIT_BACKWARD)
def _backward_kernel(means2d, conics, opacities, colors, x_opacities, x_values, main_flag, extra_flag, gids,
                     tile_ranges, tiles_x, pix_x, pix_y, background, consts, footprints, boxes,
                     falloff_offsets, span_min_width, channels, x_channels, falloffs, t_end, x_t_end, n_stop,
                     x_n_stop, grad_image, grad_alpha, grad_x_image, grad_x_alpha, geometry_flag, grad_isect):
    """Back-to-front gradients of every tile into ``grad_isect`` (I, 7 + C + E) float64.

    Each tile zeroes its own rows first, so the buffer may hold anything on entry (it is reused).

    Row ``k`` receives the gradient of live intersection ``k`` w.r.t. ``(mx, my, a, b, c, o, x_o,
    colors..., x_values...)`` of packed Gaussian ``gids[k]``. Inputs as :func:`_forward_kernel`, plus its
    saved state and the float64 upstream gradients ``grad_*`` shaped like the outputs. ``geometry_flag``
    unset skips the ``(mx, my, a, b, c)`` columns (left 0): the fine-tune that trains only the change
    channels needs no gradient through the geometry, about a fifth of the work per pixel.

    Per pixel, with ``T_i`` the transmittance in front of Gaussian ``i``, ``T_end`` the final one
    and ``R_i = Σ_{j>i} c_j α_j T_j + T_end·bg`` the colour behind ``i``: ``∂C/∂c_i = α_i T_i``,
    ``∂C/∂α_i = c_i T_i - R_i / (1 - α_i)``, ``∂(1 - T_end)/∂α_i = T_end / (1 - α_i)``. The
    upstream gradient ``g`` of a pixel is fixed, so only the scalar ``B_i = g·R_i - g_alpha·T_end``
    is carried back to front: ``∂L/∂α_i = T_i (g·c_i) - B_i / (1 - α_i)``, ``B_{i-1} = B_i + α_i T_i
    (g·c_i)``. Then ``α = min(0.99, o·G)``, ``G = exp(power)``, ``power = -½(a dx² + c dy²) - b dx dy``.
    """
    has_main, has_extra, geometry = len(main_flag) > 0, len(extra_flag) > 0, len(geometry_flag) > 0
    height, width = t_end.shape
    n_ch, n_x = len(channels), len(x_channels)
    alpha_max, alpha_min, one = consts[_ALPHA_MAX], consts[_ALPHA_MIN], consts[_ONE]
    n_tiles = tile_ranges.shape[0] - 1
    for tile in prange(n_tiles):
        start, end = tile_ranges[tile], tile_ranges[tile + 1]
        if end == start:
            continue
        for k in range(start, end):  # this tile's rows only: the buffer is reused between calls
            for d in range(grad_isect.shape[1]):
                grad_isect[k, d] = 0.0
        tx0, ty0, tw, th = _tile_origin(tile, tiles_x, width, height)
        n_pix = tw * th
        trans = np.empty(n_pix)
        x_trans = np.ones(n_pix)
        behind = np.empty(n_pix)
        x_behind = np.zeros(n_pix)
        stop = np.empty(n_pix, np.int64)
        x_stop = np.zeros(n_pix, np.int64)
        # The tile's upstream gradients as one contiguous block, and per-Gaussian colour sums kept
        # out of the (intersections, D) buffer until the Gaussian is done.
        g_img = np.empty((n_pix, n_ch))
        g_x_img = np.zeros((n_pix, n_x))
        g_col = np.empty(n_ch + n_x)
        col = np.empty(n_ch + n_x)  # the current Gaussian's values in float64, out of the pixel loop
        last = 0
        for ly in range(th):
            for lx in range(tw):
                p, i, j = ly * tw + lx, ty0 + ly, tx0 + lx
                trans[p] = t_end[i, j]
                bg = 0.0
                for ch in range(n_ch):
                    g_img[p, ch] = grad_image[i, j, ch]
                    bg += grad_image[i, j, ch] * background[ch]
                if has_extra:
                    for ch in range(n_x):
                        g_x_img[p, ch] = grad_x_image[i, j, ch]
                behind[p] = t_end[i, j] * (bg - grad_alpha[i, j])
                stop[p] = n_stop[i, j]
                last = max(last, stop[p])
                if has_extra:
                    x_trans[p] = x_t_end[i, j]
                    x_behind[p] = -x_t_end[i, j] * grad_x_alpha[i, j]
                    x_stop[p] = x_n_stop[i, j]
                    last = max(last, x_stop[p])
        for k in range(start + last - 1, start - 1, -1):
            local = k - start
            g = np.uint64(gids[k])
            mx, my = means2d[g, 0], means2d[g, 1]
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            xo = x_opacities[g] if has_extra else o
            a64, b64, c64 = np.float64(a), np.float64(b), np.float64(c)
            g_mx = g_my = g_a = g_b = g_c = g_o = g_xo = 0.0
            g_col[:] = 0.0
            for ch in range(n_ch):
                col[ch] = colors[g, ch]
            for ch in range(n_x):
                col[n_ch + ch] = x_values[g, ch]
            y0, y1, bx0, bx1 = _tile_box(boxes, g, tx0, ty0, tw, th)
            cell0 = falloff_offsets[k] - y0 * (bx1 - bx0) - bx0
            for ly in range(y0, y1):
                i = ty0 + ly
                dy = pix_y[i] - my
                x0, x1 = _row_span(footprints, g, mx, dy, tx0, bx0, bx1, span_min_width)
                for lx in range(x0, x1):
                    p = np.uint64(ly * tw + lx)
                    main = has_main and local < stop[p]
                    extra = has_extra and local < x_stop[p]
                    if not (main or extra):
                        continue
                    # The falloff the forward saved here (every pixel visited here was visited there),
                    # negative where its power was out of range.
                    falloff = falloffs[np.uint64(cell0 + ly * (bx1 - bx0) + lx)]
                    if falloff < 0:
                        continue
                    dx = pix_x[np.uint64(tx0 + lx)] - mx
                    g_falloff = 0.0
                    if main:
                        raw = o * falloff
                        al = min(alpha_max, raw)
                        if al >= alpha_min:
                            inv_keep = 1.0 / np.float64(one - al)
                            t_front = trans[p] * inv_keep
                            w = np.float64(al) * t_front
                            g_dot_c = 0.0
                            for ch in range(n_ch):
                                g_dot_c += g_img[p, ch] * col[ch]
                                g_col[ch] += w * g_img[p, ch]
                            g_al = t_front * g_dot_c - behind[p] * inv_keep
                            behind[p] += w * g_dot_c
                            trans[p] = t_front
                            if raw <= alpha_max:  # clamp_max passes the gradient up to the bound
                                g_falloff += g_al * np.float64(o)
                                g_o += g_al * np.float64(falloff)
                    if extra:
                        raw = xo * falloff
                        al = min(alpha_max, raw)
                        if al >= alpha_min:
                            inv_keep = 1.0 / np.float64(one - al)
                            t_front = x_trans[p] * inv_keep
                            w = np.float64(al) * t_front
                            g_dot_c = 0.0
                            for ch in range(n_x):
                                g_dot_c += g_x_img[p, ch] * col[n_ch + ch]
                                g_col[n_ch + ch] += w * g_x_img[p, ch]
                            g_al = t_front * g_dot_c - x_behind[p] * inv_keep
                            x_behind[p] += w * g_dot_c
                            x_trans[p] = t_front
                            if raw <= alpha_max:
                                g_falloff += g_al * np.float64(xo)
                                g_xo += g_al * np.float64(falloff)
                    if geometry and g_falloff != 0.0:
                        g_power = g_falloff * np.float64(falloff)
                        dx64, dy64 = np.float64(dx), np.float64(dy)
                        g_a -= 0.5 * dx64 * dx64 * g_power
                        g_c -= 0.5 * dy64 * dy64 * g_power
                        g_b -= dx64 * dy64 * g_power
                        # ∂power/∂mean = -∂power/∂d = Q d
                        g_mx += (a64 * dx64 + b64 * dy64) * g_power
                        g_my += (b64 * dx64 + c64 * dy64) * g_power
            grad_isect[k, _G_MX] += g_mx
            grad_isect[k, _G_MY] += g_my
            grad_isect[k, _G_A] += g_a
            grad_isect[k, _G_B] += g_b
            grad_isect[k, _G_C] += g_c
            grad_isect[k, _G_O] += g_o
            grad_isect[k, _G_XO] += g_xo
            for d in range(n_ch + n_x):
                grad_isect[k, _G_COLORS + d] += g_col[d]


@njit(**_JIT)
def _reduce_kernel(gids, grad_isect, grad_gauss):
    """``grad_gauss[gids[k]] += grad_isect[k]`` in intersection order (deterministic)."""
    for k in range(gids.shape[0]):
        g = gids[k]
        for d in range(grad_isect.shape[1]):
            grad_gauss[g, d] += grad_isect[k, d]


def _falloff_buffer(size: int, dtype: np.dtype) -> np.ndarray:
    """The forward's saved-falloff buffer (contents undefined: the forward writes every cell the backward reads)."""
    return np.empty(size, dtype)


_SCRATCH = threading.local()
_NO_WEIGHTS = np.zeros(0)  # the forward's weights buffer where none are saved


def _scratch(name: str, shape: tuple[int, int]) -> np.ndarray:
    """A reused float64 ``shape`` array (contents undefined), one per thread and name.

    The per-intersection gradient buffer is tens of MB at 80k Gaussians; a fresh ``np.zeros`` every
    backward costs its page faults and a serial memset (~10 ms), a reused one neither (the kernel
    zeroes the rows in parallel). Grown by 1.5x when too small, so densification rarely reallocates.
    """
    store = _SCRATCH.__dict__
    rows, cols = shape
    buf = store.get(name)
    if buf is None or buf.shape[1] != cols or buf.shape[0] < rows:
        grown = 0 if buf is None or buf.shape[1] != cols else int(1.5 * buf.shape[0])
        buf = np.empty((max(rows, grown), cols))
        store[name] = buf
    return buf[:rows]


def _np(x: torch.Tensor, dtype=None) -> np.ndarray:
    """A C-contiguous numpy view (or copy) of a CPU tensor."""
    x = x.detach()
    if dtype is not None:
        x = x.to(dtype)
    return np.ascontiguousarray(x.cpu().numpy())


def _channel_token(n: int) -> tuple[int, ...]:
    """``n`` zeros: the kernels take a channel count as the length of a tuple, which numba types as a
    constant (one compiled specialisation per count, ~9 s once, then cached), so the per-pixel channel
    loops are unrolled; read from an array's shape, the count left them as runtime loops, and a
    training step took 1.05x (reference) and 1.09x (change stage) as long (benchmarks/README.md,
    "Training step against a baseline revision")."""
    return (0,) * int(n)


def _flag(value: bool) -> tuple[int, ...]:
    """``(0,)`` for True, ``()`` for False: a flag the kernels read as ``len(flag) > 0``, a compile-time
    constant as :func:`_channel_token`'s counts are, so each combination of streams and saved state is
    its own specialisation, without the branches of the others in its per-pixel loops."""
    return (0,) * int(bool(value))


def _prepare(means2d, conics, opacities, colors, x_opacities, x_values, gids, tile_ranges, tiles_x, width, height,
             has_main, has_extra, background):
    """What both kernels read: the packed Gaussians of the live intersections and the shared arguments.

    Returns ``(npd, arrays, live_gids, falloff_offsets, common)``: the numpy dtype, the packed
    ``(means2d, conics, opacities, colors, x_opacities, x_values)``, the live intersections'
    Gaussians in the model's numbering, their blocks of saved cells, and the arguments from
    ``main_flag`` to ``x_channels`` of :func:`_forward_kernel` (``falloff_offsets`` among them;
    ``background`` (C,) float64 is one of them).
    """
    npd = torch.empty(0, dtype=means2d.dtype).numpy().dtype
    arrays = (
        _np(means2d), _np(conics, means2d.dtype), _np(opacities, means2d.dtype), _np(colors, means2d.dtype),
        _np(x_opacities, means2d.dtype), _np(x_values, means2d.dtype),
    )
    bin_gids, bin_ranges = _np(gids, torch.int64), _np(tile_ranges, torch.int64)
    pix_x, pix_y = np.arange(width, dtype=npd) + npd.type(0.5), np.arange(height, dtype=npd) + npd.type(0.5)
    footprints = np.empty((means2d.shape[0], 5))
    boxes = np.empty((means2d.shape[0], 4), np.int64)
    _footprints_kernel(arrays[0], arrays[1], arrays[2], arrays[4], has_main, has_extra, np.finfo(npd).eps,
                       footprints, boxes)
    live_gids, live_ranges, falloff_offsets = _live_intersections(bin_gids, bin_ranges, tiles_x, width, height, boxes)
    # The kernels read the Gaussians packed in the order the tiles first meet them: a tile's next
    # Gaussian is then mostly near the last one in memory instead of anywhere in the model.
    order, local_gids = _first_seen_order(live_gids, means2d.shape[0])
    arrays = tuple(np.take(a, order, axis=0) for a in arrays)
    footprints, boxes = np.take(footprints, order, axis=0), np.take(boxes, order, axis=0)
    common = (_flag(has_main), _flag(has_extra), local_gids, live_ranges, tiles_x, pix_x, pix_y, background,
              _constants(npd), footprints, boxes, falloff_offsets, int(SPAN_MIN_WIDTH),
              _channel_token(colors.shape[1]), _channel_token(x_values.shape[1]))
    return npd, arrays, live_gids, falloff_offsets, common


class _Composite(torch.autograd.Function):
    """Autograd wrapper: numba forward, numba backward; gradients for every float input."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, background, x_values, x_opacities, gids, tile_ranges,
                tiles_x, width, height, has_main, has_extra, grad_enabled):
        npd, arrays, live_gids, falloff_offsets, common = _prepare(
            means2d, conics, opacities, colors, x_opacities, x_values, gids, tile_ranges, tiles_x, width, height,
            has_main, has_extra, _np(background, torch.float64))
        save_falloffs = grad_enabled and any(ctx.needs_input_grad)  # (needs_input_grad ignores no_grad)
        if not save_falloffs:
            falloff_offsets[:] = 0
        falloffs = _falloff_buffer(falloff_offsets[-1], npd)
        n_ch, n_x = colors.shape[1], x_values.shape[1]
        image = np.empty((height, width, n_ch), npd)
        alpha = np.empty((height, width), npd)
        x_image = np.zeros((height, width, n_x), npd)
        x_alpha = np.zeros((height, width), npd)
        t_end = np.empty((height, width))
        x_t_end = np.ones((height, width))
        n_stop = np.empty((height, width), np.int32)
        x_n_stop = np.zeros((height, width), np.int32)
        with numba.parallel_chunksize(1):
            _forward_kernel(*arrays, *common, _flag(save_falloffs), falloffs, _flag(False), _NO_WEIGHTS, image, alpha,
                            x_image, x_alpha, t_end, x_t_end, n_stop, x_n_stop)
        ctx.arrays, ctx.common, ctx.state = arrays, common, (falloffs, t_end, x_t_end, n_stop, x_n_stop)
        ctx.live_gids, ctx.n, ctx.dtype = live_gids, means2d.shape[0], means2d.dtype
        return tuple(torch.from_numpy(a) for a in (image, alpha, x_image, x_alpha))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_image, grad_alpha, grad_x_image, grad_x_alpha):
        arrays, common, state = ctx.arrays, ctx.common, ctx.state
        t_end = state[1]
        height, width = t_end.shape
        n_ch, n_x = arrays[3].shape[1], arrays[5].shape[1]
        upstream = []
        for grad, shape in ((grad_image, (height, width, n_ch)), (grad_alpha, (height, width)),
                            (grad_x_image, (height, width, n_x)), (grad_x_alpha, (height, width))):
            upstream.append(np.zeros(shape) if grad is None else _np(grad, torch.float64))
        grad_isect = _scratch("grad_isect", (common[2].shape[0], _G_COLORS + n_ch + n_x))
        geometry = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        with numba.parallel_chunksize(1):
            _backward_kernel(*arrays, *common, *state, *upstream, _flag(geometry), grad_isect)
        grad_gauss = np.zeros((ctx.n, grad_isect.shape[1]))
        _reduce_kernel(ctx.live_gids, grad_isect, grad_gauss)  # in the model's numbering
        grad = torch.from_numpy(grad_gauss).to(ctx.dtype)
        grad_background = None
        if ctx.needs_input_grad[4]:
            grad_background = torch.from_numpy((upstream[0] * t_end[..., None]).sum((0, 1))).to(ctx.dtype)
        return (grad[:, _G_MX:_G_MY + 1], grad[:, _G_A:_G_C + 1], grad[:, _G_O],
                grad[:, _G_COLORS:_G_COLORS + n_ch], grad_background,
                grad[:, _G_COLORS + n_ch:], grad[:, _G_XO], None, None, None, None, None, None, None, None)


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
    main: bool = True,
):
    """Alpha-composite projected Gaussians tile by tile (numba, CPU); differentiable.

    Parameters and returns as :func:`splatkit.raster.torch_backend.composite`:

    Parameters
    ----------
    means2d : (N, 2) float
    conics : (N, 3) float
    opacities : (N,) float
    colors : (N, C) float
    bins : TileBins
    width, height : int
    background : (C,) float
    extra_values : (N, E) float, optional
    extra_opacities : (N,) float, optional
    main : bool
        False: composite the extra stream alone (``image`` and ``alpha`` are None) -- about half
        the work, for steps whose loss sees only the extra stream.

    Returns
    -------
    image : (H, W, C) or None
    alpha : (H, W) or None
    extra : (H, W, E) or None
    extra_alpha : (H, W) or None
    """
    if means2d.device.type != "cpu":
        raise ValueError(f"the numba rasterizer runs on the CPU; got tensors on {means2d.device} "
                         "(use backend='torch')")
    if means2d.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"the numba rasterizer needs float32 or float64 tensors, got {means2d.dtype}")
    has_extra = extra_values is not None
    if has_extra != (extra_opacities is not None):
        raise ValueError("composite: extra_values and extra_opacities must be given together")
    if not (main or has_extra):
        raise ValueError("composite: main=False needs an extra stream (there would be nothing to composite)")
    n = means2d.shape[0]
    if not has_extra:
        extra_values = means2d.new_zeros(n, 0)
        extra_opacities = means2d.new_zeros(n)
    image, alpha, x_image, x_alpha = _Composite.apply(
        means2d, conics, opacities, colors, background, extra_values, extra_opacities,
        bins.gaussian_ids, bins.tile_ranges, bins.tiles_x, width, height, main, has_extra, torch.is_grad_enabled(),
    )
    if not main:
        image, alpha = None, None
    if not has_extra:
        return image, alpha, None, None
    return image, alpha, x_image, x_alpha


@njit(**_JIT)
def _weight_entries(local_gids, live_gids, live_ranges, tiles_x, width, height, boxes, falloff_offsets, weights,
                    pixels, gaussians, values):
    """The positive cells of the forward's saved ``weights`` as (pixel, Gaussian, weight) triples.

    ``pixels`` / ``gaussians`` / ``values`` of at least the positive cells' count; returns how many
    were written. ``boxes`` in the packed numbering of ``local_gids``, Gaussians out in the model's.
    """
    n = 0
    for tile in range(live_ranges.shape[0] - 1):
        tx0, ty0, tw, th = _tile_origin(tile, tiles_x, width, height)
        for k in range(live_ranges[tile], live_ranges[tile + 1]):
            y0, y1, x0, x1 = _tile_box(boxes, local_gids[k], tx0, ty0, tw, th)
            cell = falloff_offsets[k]
            for ly in range(y0, y1):
                for lx in range(x0, x1):
                    if weights[cell] > 0.0:
                        pixels[n] = (ty0 + ly) * width + tx0 + lx
                        gaussians[n] = live_gids[k]
                        values[n] = weights[cell]
                        n += 1
                    cell += 1
    return n


@torch.no_grad()
def blend_weights(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The compositing weights ``α_i T_i`` of every contributing (pixel, Gaussian) pair (numba, CPU).

    Parameters and returns as :func:`splatkit.raster.torch_backend.blend_weights`; the weights are the
    forward kernel's own (float64 sums of the same factors), rounded to the inputs' dtype.
    """
    n = means2d.shape[0]
    none = means2d.new_zeros(n, 0)
    npd, arrays, live_gids, falloff_offsets, common = _prepare(
        means2d, conics, opacities, none, means2d.new_zeros(n), none, bins.gaussian_ids, bins.tile_ranges,
        bins.tiles_x, width, height, True, False, np.zeros(0))
    cells = int(falloff_offsets[-1])
    weights = np.zeros(cells)
    outputs = (np.empty((height, width, 0), npd), np.empty((height, width), npd), np.zeros((height, width, 0), npd),
               np.zeros((height, width), npd), np.empty((height, width)), np.ones((height, width)),
               np.empty((height, width), np.int32), np.zeros((height, width), np.int32))
    with numba.parallel_chunksize(1):
        _forward_kernel(*arrays, *common, _flag(False), _falloff_buffer(0, npd), _flag(True), weights, *outputs)
    local_gids, live_ranges, packed_boxes = common[2], common[3], common[10]
    pixels, gaussians, values = np.empty(cells, np.int64), np.empty(cells, np.int64), np.empty(cells)
    count = _weight_entries(local_gids, live_gids, live_ranges, bins.tiles_x, width, height, packed_boxes,
                            falloff_offsets, weights, pixels, gaussians, values)
    return (torch.from_numpy(pixels[:count].copy()), torch.from_numpy(gaussians[:count].copy()),
            torch.from_numpy(values[:count].astype(npd)))


# ---------------------------------------------------------------------------------------------- binning
@njit(parallel=True, **_JIT)
def _tile_rects_kernel(means2d, radii, tile, tiles_x, tiles_y, x0, y0, x1, y1):
    """:func:`~splatkit.raster.projection.tile_rects` of every Gaussian into ``x0, y0, x1, y1`` (N,) int64.

    The reference's arithmetic in the dtype of ``means2d`` (``tile`` is a scalar of it), clamped as
    floats before the conversion to integers, so every non-empty rectangle is the reference's and
    the bins are identical (tested). A culled Gaussian (radius 0) gets the empty rectangle at 0.
    """
    for g in prange(means2d.shape[0]):
        if radii[g] <= 0:
            x0[g] = y0[g] = x1[g] = y1[g] = 0
            continue
        r = _like(radii[g], tile)
        u, v = means2d[g, 0], means2d[g, 1]
        x0[g] = int(min(max(np.floor((u - r) / tile), 0.0), tiles_x))
        x1[g] = int(min(max(np.floor((u + r) / tile) + 1.0, 0.0), tiles_x))
        y0[g] = int(min(max(np.floor((v - r) / tile), 0.0), tiles_y))
        y1[g] = int(min(max(np.floor((v + r) / tile) + 1.0, 0.0), tiles_y))


@njit(**_JIT)
def _bin_kernel(order, x0, y0, x1, y1, tiles_x, n_tiles):
    """Counting sort of the (Gaussian, tile) intersections by tile, Gaussians visited in ``order``.

    Visiting the Gaussians in their stable depth order and appending each to the tiles it touches
    yields, per tile, exactly the order of the reference's stable sort of ``tile · N + depth_rank``
    (depth, ties by index) -- in O(N + I) instead of an O(I log I) sort.
    """
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in range(order.shape[0]):
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    cursor = counts[:-1].copy()
    ids = np.empty(counts[n_tiles], np.int64)
    for r in range(order.shape[0]):
        g = order[r]
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                t = ty * tiles_x + tx
                ids[cursor[t]] = g
                cursor[t] += 1
    return ids, counts


@njit(**_JIT)
def _radix_order(depths):
    """Stable ascending order of float32 ``depths`` (int64): an LSD radix sort of their bits, 8 per pass.

    The bits are mapped to unsigned keys that order like the floats (negative ones flipped), with
    ``-0.0`` read as ``+0.0`` and every NaN as the largest key, so ties, signed zeros and NaNs land
    where a stable comparison sort puts them. A pass whose digit is the same for every key is
    skipped (depths in one octave share their top bits). O(N), against the O(N log N) of
    ``np.argsort(kind="stable")``, which spends several ms per step on 40k depths.
    """
    n = depths.shape[0]
    keys = np.empty(n, np.uint32)
    bits = (depths + np.float32(0.0)).view(np.uint32)  # + 0.0 turns -0.0 into +0.0
    for i in range(n):
        if depths[i] != depths[i]:
            keys[i] = np.uint32(0xFFFFFFFF)
        elif bits[i] >> np.uint32(31):
            keys[i] = ~bits[i]
        else:
            keys[i] = bits[i] | np.uint32(0x80000000)
    order = np.arange(n)
    scratch = np.empty(n, np.int64)
    for shift in range(0, 32, 8):
        counts = np.zeros(257, np.int64)
        for i in range(n):
            counts[((keys[i] >> np.uint32(shift)) & np.uint32(0xFF)) + 1] += 1
        if counts.max() == n:
            continue
        for d in range(256):
            counts[d + 1] += counts[d]
        for r in range(n):
            i = order[r]
            d = (keys[i] >> np.uint32(shift)) & np.uint32(0xFF)
            scratch[counts[d]] = i
            counts[d] += 1
        order, scratch = scratch, order
    return order


def depth_order(depths: np.ndarray) -> np.ndarray:
    """Stable ascending order of ``depths`` (N,) float32 or float64: ``torch.sort(stable=True)``'s indices."""
    if depths.dtype == np.float32:
        return _radix_order(depths)
    return np.argsort(depths, kind="stable")


def bin_gaussians(projected: Projected, width: int, height: int) -> TileBins:
    """:func:`splatkit.raster.projection.bin_gaussians` (the reference) with a numba counting sort.

    Same tile rectangles (the reference's :func:`~splatkit.raster.projection.tile_rects`, computed in
    :func:`_tile_rects_kernel`), same stable depth order, hence identical ``gaussian_ids`` and
    ``tile_ranges`` (tested for equality).
    """
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    means2d = _np(projected.means2d)
    rects = np.empty((4, means2d.shape[0]), np.int64)
    _tile_rects_kernel(means2d, _np(projected.radii), means2d.dtype.type(TILE), tiles_x, tiles_y, *rects)
    # Empty rectangles (x1 == x0, or y1 <= y0) contribute nothing in the kernel's loops.
    order = depth_order(_np(projected.depths))
    ids, ranges = _bin_kernel(order, *rects, tiles_x, tiles_x * tiles_y)
    return TileBins(torch.from_numpy(ids), torch.from_numpy(ranges), tiles_x, tiles_y)
