"""Mean SSIM and its gradient in one pass on the CPU (numba), for the 3DGS training loss.

:func:`splatkit.losses.ssim_map` (the readable reference, kornia's values) blurs the five moments
``x, y, x², y², xy`` with two dense ``(n, n)`` matrix products per side and lets autograd run two
more per side backward. The blur is banded (11 taps), so a dense product does ``n / 11`` times the
work needed; here every pass reads only the band.

The separable blur ``A_H X A_Wᵀ`` is two passes: one down the columns (axis 1: whole rows scaled
and added, vectorised) and one across each row (axis 2: the interior, where the band is one shifted
kernel, as shifted rows added; the reflect-padded edges from the band's table). The adjoint
``A_Hᵀ G A_W`` is the same two passes with the transposed bands. The moments are formed as the first
pass reads the images, and the SSIM map is formed row by row as the second pass finishes it, so no
full-size moment or blurred stack is written. Every output adds its products in the band table's
order, so the value and gradient do not depend on the thread count. The mean SSIM's gradient needs no
autograd graph: with ``S`` the SSIM map of the blurred moments ``μx, μy, σxx, σyy, σxy``,

    ∂ mean(S) / ∂x = Bᵀ(∂S/∂μx) + 2x · Bᵀ(∂S/∂σxx) + y · Bᵀ(∂S/∂σxy)   (divided by the pixel count),

``B`` the blur, so the forward computes the three partial maps and the gradient at once. All
arithmetic is float64 (inputs of either float dtype); at 240x135 RGB the value and gradient take
about 2 ms on two cores.
"""

from __future__ import annotations

import threading
from functools import lru_cache

import numpy as np
import torch
from numba import njit, prange

from splatkit.raster.numba_threads import configure_numba

configure_numba()

_JIT = dict(cache=True, fastmath=False, nogil=True)


@lru_cache(maxsize=32)
def band_table(n: int, transpose: bool) -> tuple[np.ndarray, np.ndarray]:
    """The nonzeros of the ``(n, n)`` reflect-padded blur matrix (or its transpose), row by row.

    Returns
    -------
    index : (n, K) int64
        Column of each nonzero; rows with fewer than ``K`` nonzeros are padded with weight 0.
    weight : (n, K) float64
    """
    from splatkit.losses import blur_matrix

    a = blur_matrix(n, torch.float64).numpy()
    if transpose:
        a = a.T
    counts = (a != 0).sum(1)
    index = np.zeros((n, int(counts.max())), np.int64)
    weight = np.zeros(index.shape)
    for i in range(n):
        cols = np.flatnonzero(a[i])
        index[i, :len(cols)], weight[i, :len(cols)] = cols, a[i, cols]
        index[i, len(cols):] = i
    return index, weight


def band_shift(index: np.ndarray, weight: np.ndarray) -> tuple[int, int]:
    """The rows ``lo .. hi - 1`` of a band table that are one shifted kernel (the image's interior).

    In them ``index[j, k] = j - K // 2 + k`` and the weights are the middle row's, all nonzero, so a
    pass can run them as a shift along the contiguous axis (vectorised) instead of a gather. The rows
    outside, where the reflect padding folds taps together, keep the table. ``lo == hi`` when no row
    is a plain shift.
    """
    n, taps = index.shape
    half, middle = taps // 2, n // 2

    def is_shift(j: int) -> bool:
        return bool((index[j] == np.arange(j - half, j - half + taps)).all() and (weight[j] == weight[middle]).all())

    if not (is_shift(middle) and (weight[middle] != 0.0).all()):
        return middle, middle
    lo, hi = middle, middle + 1
    while lo > 0 and is_shift(lo - 1):
        lo -= 1
    while hi < n and is_shift(hi):
        hi += 1
    return lo, hi


@njit(parallel=True, **_JIT)
def _moments_down(x, y, index, weight, out):
    """The banded matrix along axis 1 of the five moments ``x, y, x², y², xy``, each computed as read.

    x, y (M, H, W) float32 or float64; index / weight (H, K); out (5M, H, W) float64, the moment
    blocks of M consecutive maps in that order (as :func:`_partials_across` reads them).
    """
    n_img, height, width = x.shape
    for job in prange(n_img * height):
        m, i = job // height, job % height
        o_x, o_y, o_xx, o_yy, o_xy = (out[m, i], out[n_img + m, i], out[2 * n_img + m, i], out[3 * n_img + m, i],
                                      out[4 * n_img + m, i])
        for j in range(width):
            o_x[j] = o_y[j] = o_xx[j] = o_yy[j] = o_xy[j] = 0.0
        for k in range(index.shape[1]):
            wk = weight[i, k]
            if wk != 0.0:
                x_row, y_row = x[m, index[i, k]], y[m, index[i, k]]
                for j in range(width):  # contiguous: vectorised
                    a, b = np.float64(x_row[j]), np.float64(y_row[j])
                    o_x[j] += wk * a
                    o_y[j] += wk * b
                    o_xx[j] += wk * (a * a)
                    o_yy[j] += wk * (b * b)
                    o_xy[j] += wk * (a * b)


@njit(parallel=True, **_JIT)
def _band_down(src, index, weight, out):
    """``out[m, i, :] = Σ_k weight[i, k] · src[m, index[i, k], :]``: a banded matrix along axis 1.

    src, out (M, H, W) float64; index / weight (H, K).
    """
    n_maps, height, width = src.shape
    for job in prange(n_maps * height):
        m, i = job // height, job % height
        o = out[m, i]
        for j in range(width):
            o[j] = 0.0
        for k in range(index.shape[1]):
            wk = weight[i, k]
            if wk != 0.0:
                r = src[m, index[i, k]]
                for j in range(width):  # contiguous: vectorised
                    o[j] += wk * r[j]


@njit(**_JIT)
def _tabled(x, index, weight, j):
    """``Σ_k weight[j, k] · x[index[j, k]]`` over the nonzero weights of table row ``j``."""
    acc = 0.0
    for k in range(index.shape[1]):
        wk = weight[j, k]
        if wk != 0.0:
            acc += wk * x[index[j, k]]
    return acc


@njit(**_JIT)
def _band_row(x, index, weight, lo, hi, o):
    """``o[j] = Σ_k weight[j, k] · x[index[j, k]]`` for one row, rows ``lo .. hi - 1`` as a shift (band_shift).

    Both forms add the same products in the same order, so the interior's bits are the table's.
    """
    n, taps = index.shape
    for j in range(lo):
        o[j] = _tabled(x, index, weight, j)
    for j in range(hi, n):
        o[j] = _tabled(x, index, weight, j)
    if hi == lo:
        return
    inner = o[lo:hi]
    for j in range(hi - lo):
        inner[j] = 0.0
    for k in range(taps):
        wk = weight[lo, k]
        shifted = x[lo - taps // 2 + k:]
        for j in range(hi - lo):  # contiguous from index 0: vectorised
            inner[j] += wk * shifted[j]


@njit(parallel=True, **_JIT)
def _partials_across(down, index, weight, lo, hi, n_img, c1, c2, eps, row_sums, partials):
    """The blur's pass along axis 2, then the SSIM map summed per row and its partials w.r.t. ``μx, σxx, σxy``.

    down (5M, H, W): the moments ``x, y, x², y², xy`` after the pass along axis 1 (:func:`_moments_down`);
    index / weight (W, K); row_sums (M, H) float64; partials (3M, H, W) float64
    (``∂S/∂μx, ∂S/∂σxx, ∂S/∂σxy``).
    """
    _, height, width = down.shape
    for job in prange(n_img * height):
        m, i = job // height, job % height
        blurred = np.empty((5, width))  # μx, μy, σxx, σyy, σxy of this row
        for q in range(5):
            _band_row(down[q * n_img + m, i], index, weight, lo, hi, blurred[q])
        total = 0.0
        for j in range(width):
            mu1, mu2, s11, s22, s12 = blurred[0, j], blurred[1, j], blurred[2, j], blurred[3, j], blurred[4, j]
            mu12 = mu1 * mu2
            a1, a2 = 2.0 * mu12 + c1, 2.0 * (s12 - mu12) + c2
            b1, b2 = mu1 * mu1 + mu2 * mu2 + c1, (s11 - mu1 * mu1) + (s22 - mu2 * mu2) + c2
            inv = 1.0 / (b1 * b2 + eps)
            s = a1 * a2 * inv
            total += s
            d_a1, d_a2, d_b1, d_b2 = a2 * inv, a1 * inv, -s * b2 * inv, -s * b1 * inv
            partials[m, i, j] = 2.0 * mu2 * (d_a1 - d_a2) + 2.0 * mu1 * (d_b1 - d_b2)
            partials[n_img + m, i, j] = d_b2
            partials[2 * n_img + m, i, j] = 2.0 * d_a2
        row_sums[m, i] = total


@njit(parallel=True, **_JIT)
def _combine_across(back_down, index, weight, lo, hi, x, y, scale, grad):
    """The last pass of the adjoint blur and the gradient: ``scale · (Bᵀ∂μx + 2x Bᵀ∂σxx + y Bᵀ∂σxy)``.

    back_down (3M, H, W) float64: the partials after the pass along axis 1; index / weight (W, K);
    x, y, grad (M, H, W).
    """
    n_img, height, width = x.shape
    for job in prange(n_img * height):
        m, r = job // height, job % height
        d_mu, d_xx, d_xy = np.empty(width), np.empty(width), np.empty(width)
        _band_row(back_down[m, r], index, weight, lo, hi, d_mu)
        _band_row(back_down[n_img + m, r], index, weight, lo, hi, d_xx)
        _band_row(back_down[2 * n_img + m, r], index, weight, lo, hi, d_xy)
        for j in range(width):
            value = d_mu[j] + 2.0 * np.float64(x[m, r, j]) * d_xx[j] + np.float64(y[m, r, j]) * d_xy[j]
            grad[m, r, j] = scale * value


_SCRATCH = threading.local()
_MAX_SCRATCH = 36  # three buffers per image shape: twelve shapes


def _scratch(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A reused float64 array of ``shape`` (contents undefined), one per thread, name and shape.

    Fresh arrays of a few MB cost their page faults on every call, as much as the blur itself. One
    per shape: the change stage alternates an RGB loss and a one-channel loss every step.
    """
    store = _SCRATCH.__dict__
    buf = store.get((name, shape))
    if buf is None:
        if len(store) >= _MAX_SCRATCH:  # many image sizes (an evaluation over mixed captures): start over
            store.clear()
        buf = store[(name, shape)] = np.empty(shape)
    return buf


@lru_cache(maxsize=32)
def _across_table(n: int, transpose: bool) -> tuple[np.ndarray, np.ndarray, int, int]:
    """:func:`band_table` of the pass along the image rows, with its interior from :func:`band_shift`."""
    index, weight = band_table(n, transpose)
    return (index, weight, *band_shift(index, weight))


def ssim_value_and_grad(x: np.ndarray, y: np.ndarray, need_grad: bool = True,
                        c1: float = 0.01**2, c2: float = 0.03**2, eps: float = 1e-12):
    """Mean SSIM of two (M, H, W) image stacks and its gradient w.r.t. ``x``.

    Parameters
    ----------
    x, y : (M, H, W) float32 or float64 arrays
        Images (channels flattened into M), H and W larger than 5 (the reflect padding).
    need_grad : bool
        Also return the gradient (else None).

    Returns
    -------
    value : float
        Mean of the SSIM map over all M·H·W pixels.
    grad : (M, H, W) or None
        In ``x``'s dtype.
    """
    x, y = np.ascontiguousarray(x), np.ascontiguousarray(y, dtype=x.dtype)
    n_img, height, width = x.shape
    down = _scratch("down", (5 * n_img, height, width))
    _moments_down(x, y, *band_table(height, False), down)
    row_sums = np.empty((n_img, height))
    partials = _scratch("partials", (3 * n_img, height, width))
    _partials_across(down, *_across_table(width, False), n_img, c1, c2, eps, row_sums, partials)
    count = n_img * height * width
    value = float(row_sums.sum()) / count
    if not need_grad:
        return value, None
    back_down = _scratch("back_down", (3 * n_img, height, width))
    _band_down(partials, *band_table(height, True), back_down)
    grad = np.empty(x.shape, x.dtype)
    _combine_across(back_down, *_across_table(width, True), x, y, 1.0 / count, grad)
    return value, grad


class FusedSSIM(torch.autograd.Function):
    """Mean SSIM of two (B, C, H, W) CPU tensors, differentiable w.r.t. the first (the prediction)."""

    @staticmethod
    def forward(ctx, x, y, need_grad):
        b, c, h, w = x.shape
        need = bool(need_grad and ctx.needs_input_grad[0])
        as_np = lambda t: t.detach().reshape(b * c, h, w).numpy()  # noqa: E731
        value, grad = ssim_value_and_grad(as_np(x), as_np(y), need_grad=need)
        ctx.grad = None if grad is None else torch.from_numpy(grad.reshape(b, c, h, w))
        return x.new_tensor(value)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        return grad_output * ctx.grad, None, None


def fused_ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean SSIM (scalar tensor) of two (B, C, H, W) CPU tensors; its gradient flows to ``x`` only."""
    return FusedSSIM.apply(x, y, torch.is_grad_enabled())


__all__ = ["ssim_value_and_grad", "FusedSSIM", "fused_ssim", "band_table"]
