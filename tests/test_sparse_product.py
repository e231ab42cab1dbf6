"""splatkit.raster.sparse.sparse_product: scipy's products, bit for bit, and differentiable."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse
import torch

from splatkit.raster.sparse import sparse_product


def _matrix(dtype, rows=700, cols=400, nnz=9000, seed=0) -> scipy.sparse.csr_matrix:
    """Random CSR with empty rows and columns and entries of very different sizes (rounding shows)."""
    rng = np.random.default_rng(seed)
    r, c = rng.integers(0, rows - rows // 14, nnz), rng.integers(0, cols - cols // 13, nnz)
    values = rng.random(nnz) ** 3 * 10.0 ** rng.integers(-4, 2, nnz)
    return scipy.sparse.csr_matrix((values.astype(dtype), (r, c)), shape=(rows, cols))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_product_and_gradient_are_scipys_to_the_bit(dtype):
    matrix = _matrix(dtype)
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.standard_normal((matrix.shape[1], 3)).astype(dtype)).requires_grad_(True)
    grad = rng.standard_normal((matrix.shape[0], 3)).astype(dtype)
    out = sparse_product(matrix, x)
    out.backward(torch.from_numpy(grad))
    expected = matrix @ x.detach().numpy()
    assert out.dtype == x.dtype and out.shape == expected.shape
    np.testing.assert_array_equal(out.detach().numpy(), expected)
    np.testing.assert_array_equal(x.grad.numpy(), matrix.T @ grad)
    assert np.abs(expected).max() > 0 and (out.detach().numpy()[-50:] == 0).all()  # the empty rows


def test_the_same_bits_on_one_and_two_threads():
    matrix = _matrix(np.float32, rows=5000, nnz=200000)
    x = torch.rand(matrix.shape[1], 3)
    before = numba.get_num_threads()
    try:
        results = []
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            results.append(sparse_product(matrix, x))
    finally:
        numba.set_num_threads(before)
    assert torch.equal(*results)


def test_gradcheck_float64():
    matrix = _matrix(np.float64, rows=40, cols=30, nnz=200)
    x = torch.rand(30, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: sparse_product(matrix, v), (x,))


def test_rejects_what_it_cannot_multiply():
    matrix = _matrix(np.float32)
    with pytest.raises(TypeError, match="scipy CSR"):
        sparse_product(matrix.tocsc(), torch.rand(400, 3))
    with pytest.raises(ValueError, match=r"\(400, C\)"):
        sparse_product(matrix, torch.rand(399, 3))
    with pytest.raises(ValueError, match="float64.*float32"):
        sparse_product(matrix, torch.rand(400, 3, dtype=torch.float64))
