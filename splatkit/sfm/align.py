"""Sim(3) alignment of estimated cameras to true ones, and the pose errors after it."""

from __future__ import annotations

import numpy as np

from ..cameras import Camera


def align_to_reference(estimated: list[Camera], truth: list[Camera]):
    """Similarity aligning estimated cameras to true ones, and the pose errors after it.

    Cameras are paired by ``name``. The Sim(3) is Umeyama's least-squares fit of the camera centres
    (``c_true ~ scale * R @ c_est + t``).

    Parameters
    ----------
    estimated, truth : list[Camera]
        At least three common, non-collinear names.

    Returns
    -------
    scale : float
    R : (3, 3) float64
    t : (3,) float64
    errors : dict[str, dict[str, float]]
        Per common name: ``rotation_deg`` (angle between aligned and true camera rotations) and
        ``center`` (distance between aligned and true centres, in the true frame's units).
    """
    truth_by = {c.name: c for c in truth}
    common = [c for c in estimated if c.name in truth_by]
    if len(common) < 3:
        raise ValueError(f"align_to_reference: need >= 3 cameras with matching names, got {len(common)}")
    src = np.stack([c.center for c in common])
    dst = np.stack([truth_by[c.name].center for c in common])
    scale, R, t = _umeyama(src, dst)
    errors = {}
    for c in common:
        true = truth_by[c.name]
        R_aligned = c.R @ R.T  # world-to-camera rotation expressed in the true frame
        M = R_aligned @ true.R.T
        # atan2 of the angle's sine and cosine: arccos of the cosine alone loses half the digits near 0
        sin = np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]) / 2
        cos = (np.trace(M) - 1) / 2
        errors[c.name] = {
            "rotation_deg": float(np.degrees(np.arctan2(sin, cos))),
            "center": float(np.linalg.norm(scale * R @ c.center + t - true.center)),
        }
    return scale, R, t, errors


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` of (N, 3) point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    if var_s < 1e-18:
        raise ValueError("align_to_reference: estimated camera centres coincide")
    U, S, Vt = np.linalg.svd(xd.T @ xs / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_s)
    return s, R, mu_d - s * R @ mu_s
