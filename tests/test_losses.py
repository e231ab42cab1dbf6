"""The matrix-form SSIM against kornia's (the oracle): values and gradients, reflect padding everywhere."""

from __future__ import annotations

import kornia
import numpy as np
import pytest
import torch

from splatkit.losses import blur_matrix, photometric_loss, ssim, ssim_map


def _pair(shape, seed=0, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=gen, dtype=dtype)
    y = (0.6 * x + 0.4 * torch.rand(shape, generator=gen, dtype=dtype)).clamp(0, 1)
    return x, y


@pytest.mark.parametrize("shape", [(3, 135, 240), (1, 29, 45), (3, 12, 7)])
def test_ssim_matches_kornia_everywhere(shape):
    x, y = _pair(shape)
    ref = kornia.metrics.ssim(x[None], y[None], 11)
    torch.testing.assert_close(ssim_map(x[None], y[None]), ref, rtol=0, atol=1e-5)  # borders included
    torch.testing.assert_close(ssim(x, y), ref.mean(), rtol=0, atol=1e-6)


def test_ssim_gradient_matches_kornia():
    x, y = _pair((3, 31, 52), seed=1, dtype=torch.float64)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ssim(xa, y).backward()
    kornia.metrics.ssim(xb[None], y[None], 11).mean().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-6, atol=1e-10)


def test_ssim_gradcheck():
    x, y = _pair((1, 13, 14), seed=2, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a, b: ssim(a, b), (x.requires_grad_(), y.requires_grad_()))


def test_blur_matrix_is_a_normalised_reflecting_window():
    a = blur_matrix(20, torch.float64)
    torch.testing.assert_close(a.sum(1), torch.ones(20, dtype=torch.float64))
    img = torch.rand(1, 1, 20, 30, dtype=torch.float64)
    ref = kornia.filters.gaussian_blur2d(img, (11, 11), (1.5, 1.5), border_type="reflect")
    torch.testing.assert_close(a @ img @ blur_matrix(30, torch.float64).T, ref)


def test_identical_images_and_loss():
    x, _ = _pair((3, 20, 24))
    assert abs(float(ssim(x, x)) - 1.0) < 1e-5
    assert float(photometric_loss(x, x)) < 1e-5
    with pytest.raises(ValueError):
        ssim(torch.rand(3, 4, 30), torch.rand(3, 4, 30))


@pytest.mark.parametrize("shape", [(3, 135, 240), (2, 3, 29, 45), (1, 6, 7)])
def test_numba_ssim_equals_the_reference_value_and_gradient(shape):
    x, y = _pair(shape, seed=3, dtype=torch.float64)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ref = ssim(xa, y, implementation="torch")
    fused = ssim(xb, y, implementation="numba")
    ref.backward()
    fused.backward()
    assert fused.dtype == torch.float64 and fused.shape == ()
    torch.testing.assert_close(fused, ref, rtol=0, atol=1e-13)
    torch.testing.assert_close(xb.grad, xa.grad, rtol=1e-9, atol=1e-15)


def test_numba_ssim_in_float32_and_the_auto_choice():
    x, y = _pair((3, 40, 50), seed=4)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ref = ssim(xa, y, implementation="torch")
    auto = ssim(xb, y)  # CPU float tensors, target without gradient: numba
    assert auto.grad_fn is not None and "FusedSSIM" in type(auto.grad_fn).__name__
    ref.backward()
    auto.backward()
    assert xb.grad.dtype == torch.float32
    torch.testing.assert_close(auto, ref, rtol=0, atol=1e-6)
    torch.testing.assert_close(xb.grad, xa.grad, rtol=1e-4, atol=1e-9)
    with torch.no_grad():
        torch.testing.assert_close(ssim(x, y), ref.detach(), rtol=0, atol=1e-6)


def test_numba_ssim_gradcheck():
    x, y = _pair((2, 9, 11), seed=5, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: ssim(a, y, implementation="numba"), (x.requires_grad_(),))


def test_numba_ssim_refuses_what_it_cannot_take():
    x, y = _pair((3, 20, 24))
    with pytest.raises(ValueError, match="implementation='torch'"):
        ssim(x, y.clone().requires_grad_(), implementation="numba")
    with pytest.raises(ValueError, match="one dtype"):
        ssim(x, y.double(), implementation="numba")
    with pytest.raises(ValueError, match="implementation must be"):
        ssim(x, y, implementation="fast")
    with pytest.raises(ValueError, match="larger than 5 pixels"):
        ssim(torch.rand(3, 5, 30), torch.rand(3, 5, 30), implementation="numba")
    # a target with a gradient falls back to the torch form under "auto" and gets its gradient
    yg = y.clone().requires_grad_()
    ssim(x, yg).backward()
    assert yg.grad is not None


def test_numba_ssim_alternating_image_shapes_keep_their_own_buffers():
    """The change stage alternates an RGB and a one-channel loss: each call is right, in any order."""
    pairs = [_pair((3, 30, 40), seed=6, dtype=torch.float64), _pair((1, 30, 40), seed=7, dtype=torch.float64),
             _pair((3, 22, 17), seed=8, dtype=torch.float64)]
    for x, y in pairs + pairs[::-1]:
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        ssim(xa, y, implementation="torch").backward()
        value = ssim(xb, y, implementation="numba")
        value.backward()
        torch.testing.assert_close(value, ssim(x, y, implementation="torch"), rtol=0, atol=1e-13)
        torch.testing.assert_close(xb.grad, xa.grad, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("n, transpose", [(240, False), (240, True), (7, False), (12, True), (6, False)])
def test_numba_blur_pass_interior_shift_equals_the_band_table(n, transpose):
    from splatkit.ssim_numba import _band_row, band_shift, band_table

    index, weight = band_table(n, transpose)
    lo, hi = band_shift(index, weight)
    assert 0 <= lo <= hi <= n
    if n >= 240:
        assert hi - lo > n // 2  # a large image is mostly interior
    row = np.random.default_rng(n).random(n)
    shifted, tabled = np.empty(n), np.empty(n)
    _band_row(row, index, weight, lo, hi, shifted)
    _band_row(row, index, weight, 0, 0, tabled)  # every row from the table
    dense = np.zeros((n, n))
    for j in range(n):
        np.add.at(dense[j], index[j], weight[j])
    assert np.array_equal(shifted, tabled)  # same products, same order: same bits
    np.testing.assert_allclose(shifted, dense @ row, rtol=1e-12, atol=1e-15)
