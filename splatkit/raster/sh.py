"""Real spherical harmonics up to degree 3, in the basis and sign convention of 3DGS."""

from __future__ import annotations

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
      1.445305721320277, -0.5900435899266435)


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """SH basis functions evaluated at unit directions.

    Parameters
    ----------
    degree : int
        0..3.
    dirs : (N, 3) float
        Unit directions.

    Returns
    -------
    (N, (degree + 1)²) float
    """
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor, clamp: bool = True) -> torch.Tensor:
    """Colour-like values ``max(Σ_k coeffs_k Y_k(dir) + 0.5, 0)`` as 3DGS does.

    Parameters
    ----------
    degree : int
        Degree to evaluate (coefficients above it are ignored).
    coeffs : (N, K, C) float
        SH coefficients, ``K >= (degree + 1)²``.
    dirs : (N, 3) float
        Unit viewing directions (from the camera centre to the Gaussian).
    clamp : bool
        False: ``Σ_k coeffs_k Y_k(dir) + 0.5`` without the ``max(·, 0)``.

    Returns
    -------
    (N, C) float
    """
    k = (degree + 1) ** 2
    if coeffs.shape[1] < k:
        raise ValueError(f"eval_sh: degree {degree} needs {k} coefficients, got {coeffs.shape[1]}")
    basis = sh_basis(degree, dirs)
    values = torch.einsum("nk,nkc->nc", basis, coeffs[:, :k]) + 0.5
    return torch.clamp_min(values, 0.0) if clamp else values
