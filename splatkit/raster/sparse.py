"""The product of a sparse matrix and per-Gaussian values, differentiable: a render of frozen geometry.

:func:`splatkit.raster.blend_weights` gives the linear map ``W`` (pixels x Gaussians) from colours to
a view's image; :func:`sparse_product` evaluates ``W @ x`` and, in the backward, ``W.T @ grad``.
They are the products of ``scipy.sparse`` (``csr_matvecs`` / ``csc_matvecs``: every output a sum in
the matrix's storage order, in the inputs' dtype) written as numba kernels, to the same bits (tested):
scipy's product with an (N, 3) right-hand side runs at several nanoseconds per stored entry, a
third of it in the per-entry call for the three columns. The forward is parallel over the rows
(each row's sum stays on one thread); the backward scatters row by row on one thread, in
scipy's order, so neither depends on the thread count.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import torch
from numba import njit, prange

from splatkit.raster.numba_threads import configure_numba

configure_numba()

__all__ = ["sparse_product"]


@njit(parallel=True, cache=True, fastmath=False, nogil=True)
def _product_kernel(indptr, indices, data, x, out):
    """``out = W @ x`` for CSR ``W`` and dense ``x`` (N, C); ``out`` (P, C) is overwritten."""
    n_cols = x.shape[1]
    zero = out.dtype.type(0.0)
    for row in prange(indptr.shape[0] - 1):
        for c in range(n_cols):
            out[row, c] = zero
        for k in range(indptr[row], indptr[row + 1]):
            weight, col = data[k], indices[k]
            for c in range(n_cols):
                out[row, c] += weight * x[col, c]


@njit(cache=True, fastmath=False, nogil=True)
def _transpose_product_kernel(indptr, indices, data, grad, out):
    """``out += W.T @ grad`` for CSR ``W`` and dense ``grad`` (P, C), row by row in storage order."""
    n_cols = grad.shape[1]
    for row in range(indptr.shape[0] - 1):
        for k in range(indptr[row], indptr[row + 1]):
            weight, col = data[k], indices[k]
            for c in range(n_cols):
                out[col, c] += weight * grad[row, c]


class _Product(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, matrix):
        ctx.matrix = matrix
        values = np.ascontiguousarray(x.detach().cpu().numpy(), dtype=matrix.dtype)
        out = np.empty((matrix.shape[0], values.shape[1]), matrix.dtype)
        _product_kernel(matrix.indptr, matrix.indices, matrix.data, values, out)
        return torch.from_numpy(out).to(x.device)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        matrix = ctx.matrix
        upstream = np.ascontiguousarray(grad.detach().cpu().numpy(), dtype=matrix.dtype)
        out = np.zeros((matrix.shape[1], upstream.shape[1]), matrix.dtype)
        _transpose_product_kernel(matrix.indptr, matrix.indices, matrix.data, upstream, out)
        return torch.from_numpy(out).to(grad.device), None


def sparse_product(matrix: scipy.sparse.csr_matrix, x: torch.Tensor) -> torch.Tensor:
    """``matrix @ x``, differentiable in ``x``.

    Parameters
    ----------
    matrix : (P, N) scipy.sparse.csr_matrix
        Float32 or float64, canonical or not (its entries are summed in storage order).
    x : (N, C) tensor
        In the matrix's dtype, on any device (the product runs on the CPU).

    Returns
    -------
    (P, C) tensor
        On ``x``'s device; the same bits as ``matrix @ x.numpy()`` (and the gradient as
        ``matrix.T @ grad``).
    """
    if not scipy.sparse.issparse(matrix) or matrix.format != "csr":
        raise TypeError(f"sparse_product: matrix must be a scipy CSR matrix, got {type(matrix).__name__}")
    if x.ndim != 2 or x.shape[0] != matrix.shape[1]:
        raise ValueError(f"sparse_product: x must be ({matrix.shape[1]}, C) for a {matrix.shape} matrix, "
                         f"got {tuple(x.shape)}")
    if torch.empty(0, dtype=x.dtype).numpy().dtype != matrix.dtype:
        raise ValueError(f"sparse_product: x is {x.dtype}, the matrix {matrix.dtype}; convert one of them")
    return _Product.apply(x, matrix)
