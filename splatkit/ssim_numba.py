"""Mean SSIM and its gradient in one pass on the CPU (numba), for the 3DGS training loss.

:func:`splatkit.losses.ssim_map` (the readable reference, kornia's values) blurs the five moments
``x, y, x², y², xy`` with two dense ``(n, n)`` matrix products per side and lets autograd run two
more per side backward. The blur is banded (11 taps), so a dense product does ``n / 11`` times the
work needed; here every pass reads only the band.

One pass applies a banded ``(n, n)`` matrix ``A`` along the rows of a stack of images and writes
the result transposed, so two passes are the separable blur ``A_H X A_Wᵀ`` back in the original
layout, and the same two passes with the transposed bands are its adjoint ``A_Hᵀ G A_W``. The
mean SSIM's gradient needs no autograd graph: with ``S`` the SSIM map of the blurred moments
``μx, μy, σxx, σyy, σxy``,

    ∂ mean(S) / ∂x = Bᵀ(∂S/∂μx) + 2x · Bᵀ(∂S/∂σxx) + y · Bᵀ(∂S/∂σxy)   (divided by the pixel count),

``B`` the blur, so the forward computes the three partial maps and the gradient at once. All
arithmetic is float64 (inputs of either float dtype): at 240x135 RGB the value and gradient take
3.2 ms against the dense products' 7.5 ms forward + backward (2.4x; one thread of torch, two of numba).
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


@njit(parallel=True, **_JIT)
def _band_pass(src, index, weight, out):
    """``out[m, :, i] = Σ_k weight[i, k] · src[m, index[i, k], :]``: a banded matrix along axis 1, stored transposed.

    src (M, n, w) float64, index / weight (n, K), out (M, w, n) float64.
    """
    n_maps, n, w = src.shape
    for job in prange(n_maps * n):
        m, i = job // n, job % n
        acc = np.zeros(w)
        for k in range(index.shape[1]):
            wk = weight[i, k]
            if wk != 0.0:
                row = index[i, k]
                for j in range(w):  # contiguous: vectorised
                    acc[j] += wk * src[m, row, j]
        for j in range(w):
            out[m, j, i] = acc[j]


@njit(parallel=True, **_JIT)
def _ssim_partials(blurred, n_img, c1, c2, eps, row_sums, partials):
    """SSIM map of the blurred moments, summed per row, and its partials w.r.t. ``μx, σxx, σxy``.

    blurred (5M, H, W): ``μx, μy, σxx, σyy, σxy`` of the M images, each block of M consecutive.
    row_sums (M, H) float64; partials (3M, H, W) float64 (``∂S/∂μx, ∂S/∂σxx, ∂S/∂σxy``).
    """
    _, height, width = blurred.shape
    for job in prange(n_img * height):
        m, i = job // height, job % height
        total = 0.0
        for j in range(width):
            mu1, mu2 = blurred[m, i, j], blurred[n_img + m, i, j]
            s11, s22, s12 = blurred[2 * n_img + m, i, j], blurred[3 * n_img + m, i, j], blurred[4 * n_img + m, i, j]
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
def _moments(x, y, out):
    """``x, y, x², y², xy`` of (M, H, W) stacks into (5M, H, W) float64, each block of M consecutive."""
    n_img, height, width = x.shape
    for job in prange(n_img * height):
        m, i = job // height, job % height
        for j in range(width):
            a, b = np.float64(x[m, i, j]), np.float64(y[m, i, j])
            out[m, i, j], out[n_img + m, i, j] = a, b
            out[2 * n_img + m, i, j], out[3 * n_img + m, i, j], out[4 * n_img + m, i, j] = a * a, b * b, a * b


@njit(parallel=True, **_JIT)
def _combine(back, x, y, scale, grad):
    """``grad = scale · (Bᵀ∂μx + 2x Bᵀ∂σxx + y Bᵀ∂σxy)`` from the adjoint-blurred partials (3M, H, W)."""
    n_img, height, width = x.shape
    for job in prange(n_img * height):
        m, i = job // height, job % height
        for j in range(width):
            value = back[m, i, j] + 2.0 * np.float64(x[m, i, j]) * back[n_img + m, i, j] \
                + np.float64(y[m, i, j]) * back[2 * n_img + m, i, j]
            grad[m, i, j] = scale * value


_SCRATCH = threading.local()
_MAX_SCRATCH = 36  # six buffers per image shape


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


def _blur(stack: np.ndarray, transpose: bool, name: str) -> np.ndarray:
    """The separable blur ``A_H X A_Wᵀ`` (or its adjoint) of a (M, H, W) float64 stack, into scratch ``name``."""
    n_maps, height, width = stack.shape
    across = _scratch(name + "_across", (n_maps, width, height))
    _band_pass(stack, *band_table(height, transpose), across)
    out = _scratch(name, (n_maps, height, width))
    _band_pass(across, *band_table(width, transpose), out)
    return out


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
    moments = _scratch("moments", (5 * n_img, height, width))
    _moments(x, y, moments)
    blurred = _blur(moments, False, "blurred")
    row_sums = np.empty((n_img, height))
    partials = _scratch("partials", (3 * n_img, height, width))
    _ssim_partials(blurred, n_img, c1, c2, eps, row_sums, partials)
    count = n_img * height * width
    value = float(row_sums.sum()) / count
    if not need_grad:
        return value, None
    back = _blur(partials, True, "back")
    grad = np.empty(x.shape, x.dtype)
    _combine(back, x, y, 1.0 / count, grad)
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
