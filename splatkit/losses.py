"""Image losses of 3DGS training: ``(1 - λ) L1 + λ (1 - SSIM)`` and PSNR.

SSIM is the standard one (11-tap Gaussian window, sigma 1.5, ``C1 = 0.01²``, ``C2 = 0.03²``) with
reflect padding, i.e. exactly kornia's ``kornia.metrics.ssim(x, y, 11)`` (the test oracle); 3DGS
pads with zeros, which only changes a few border pixels.

It is evaluated in the images' dtype as two matrix products: the separable blur of an ``(H, W)``
map with reflect padding is linear, ``blur(X) = A_H X A_Wᵀ`` with ``A_n`` the ``(n, n)`` banded
matrix of the 1D window whose taps past the border are folded back onto their mirror pixels. The
five moments ``x, y, x², y², xy`` of all channels are stacked and blurred by one batched product
on each side; autograd's backward is two more products (with ``A_nᵀ``, which the reflection
makes differ from ``A_n``). On a 2-core CPU this is ~2x faster forward+backward than kornia's
depthwise convolutions at 240x135 (dense products waste the band's zeros, but BLAS runs them at
full speed, while depthwise convolutions and their backward do not vectorise well). That torch
form is the reference; on CPU tensors :func:`ssim` runs :mod:`splatkit.ssim_numba` instead, which
reads only the band and computes the gradient in the same pass (2.4x faster forward+backward at
240x135 RGB; equal to the reference to float64 rounding, tested).
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache

import torch

WINDOW = 11
SIGMA = 1.5
C1 = 0.01**2
C2 = 0.03**2
EPS = 1e-12  # kornia's default, added to the denominator


@lru_cache(maxsize=64)
def _window(size: int = WINDOW, sigma: float = SIGMA) -> tuple[float, ...]:
    """Normalised 1D Gaussian taps (float64 values; kornia computes them the same way)."""
    x = torch.arange(size, dtype=torch.float64) - size // 2
    w = torch.exp(-(x**2) / (2.0 * sigma**2))
    return tuple((w / w.sum()).tolist())


@lru_cache(maxsize=32)
def _blur_matrix_cached(n: int, dtype: torch.dtype, device: str, size: int, sigma: float) -> torch.Tensor:
    taps = _window(size, sigma)
    r = size // 2
    a = torch.zeros(n, n, dtype=torch.float64)
    rows = torch.arange(n)
    for t in range(-r, r + 1):
        j = rows + t
        if n > 1:
            # reflect without repeating the edge pixel (torch's / kornia's "reflect"); n > r assumed
            j = torch.where(j < 0, -j, j)
            j = torch.where(j >= n, 2 * (n - 1) - j, j)
        else:
            j = torch.zeros_like(j)
        a.index_put_((rows, j), torch.full((n,), taps[t + r], dtype=torch.float64), accumulate=True)
    return a.to(dtype=dtype, device=device)


def blur_matrix(n: int, dtype=torch.float32, device="cpu", size: int = WINDOW, sigma: float = SIGMA) -> torch.Tensor:
    """``(n, n)`` matrix of the 1D Gaussian blur with reflect padding (rows sum to 1)."""
    if n <= size // 2:
        raise ValueError(f"ssim: images must be larger than {size // 2} pixels on each side for reflect padding")
    return _blur_matrix_cached(n, dtype, str(device), size, sigma)


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM of two (B, C, H, W) images (kornia's ``ssim`` values)."""
    if x.dtype != y.dtype:
        dtype = torch.promote_types(x.dtype, y.dtype)
        x, y = x.to(dtype), y.to(dtype)
    b, c, h, w = x.shape
    a_h = blur_matrix(h, x.dtype, x.device)
    a_wt = blur_matrix(w, x.dtype, x.device).T
    moments = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    mu1, mu2, s11, s22, s12 = (a_h @ moments @ a_wt).split(c, dim=1)
    mu1_mu2, mu1_sq, mu2_sq = mu1 * mu2, mu1 * mu1, mu2 * mu2
    num = (2.0 * mu1_mu2 + C1) * (2.0 * (s12 - mu1_mu2) + C2)
    den = (mu1_sq + mu2_sq + C1) * ((s11 - mu1_sq) + (s22 - mu2_sq) + C2)
    return num / (den + EPS)


def ssim(x: torch.Tensor, y: torch.Tensor, implementation: str = "auto") -> torch.Tensor:
    """Mean SSIM (scalar) of two (C, H, W) or (B, C, H, W) images in [0, 1].

    Parameters
    ----------
    x, y : tensors of one shape
    implementation : {"auto", "torch", "numba"}
        ``"torch"``: :func:`ssim_map`'s matrix products (any device, gradients to both images);
        ``"numba"``: :func:`splatkit.ssim_numba.fused_ssim` (CPU float tensors, gradient to ``x`` only);
        ``"auto"``: numba where it applies and is installed, torch otherwise.
    """
    if x.ndim == 3:
        x, y = x[None], y[None]
    if implementation not in ("auto", "torch", "numba"):
        raise ValueError(f"ssim: implementation must be 'auto', 'torch' or 'numba'; got {implementation!r}")
    if implementation != "torch" and _numba_applies(x, y, implementation == "numba"):
        from splatkit.ssim_numba import fused_ssim

        return fused_ssim(x, y)  # its band tables come from blur_matrix, which rejects images too small
    return ssim_map(x, y).mean()


def _numba_applies(x: torch.Tensor, y: torch.Tensor, required: bool) -> bool:
    """Whether the numba SSIM can take ``x, y``; with ``required``, raise where it cannot."""
    reasons = []
    if x.device.type != "cpu" or y.device.type != "cpu":
        reasons.append("CPU tensors")
    if x.dtype not in (torch.float32, torch.float64) or y.dtype != x.dtype:
        reasons.append("float32 or float64 tensors of one dtype")
    if y.requires_grad:
        reasons.append("no gradient to the second image")
    if x.shape != y.shape:
        reasons.append("images of one shape")
    if not reasons and importlib.util.find_spec("numba") is None:
        reasons.append("numba installed")
    if reasons and required:
        raise ValueError(f"ssim: the numba implementation needs {', '.join(reasons)}; use implementation='torch'")
    return not reasons


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """3DGS loss ``(1 - λ) L1 + λ (1 - SSIM)`` of two (C, H, W) images."""
    l1 = (pred - target).abs().mean()
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim(pred, target))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Peak signal-to-noise ratio in dB of images in [0, 1]."""
    mse = float(((pred.detach() - target.detach()) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * float(torch.log10(torch.tensor(mse)))
