"""Fused numba projection and SH colour evaluation with hand-written backward passes (CPU).

Drop-in equivalents of :func:`splatkit.raster.projection.project_gaussians` and of
``eval_sh(degree, sh, normalize(means - center))`` (:mod:`splatkit.raster.sh`).

The numba backend exports both, so the front door uses them on the CPU. The torch versions
stay the readable reference: these compute the same formulas; the backward recomputes the
forward's intermediates instead of saving them. Each Gaussian writes only its own rows, so the
kernels are race-free and deterministic. A Gaussian whose upstream gradient is zero (one the view
does not render: 15-50% of a trained PASLCD-like model per view) gets zero gradient rows; the
values are the full computation's (zeros either way; only the sign of a zero can differ).

Why: in torch the projection and the SH are ~60 elementwise ops forward and ~150 backward on
N-vectors plus batched 3x3 matrix products -- at 30k-80k Gaussians that was 40-70 ms of a step,
more than the compositing forward. Fused, every Gaussian's numbers stay in registers: the 3x3
algebra is written out in scalars (per-task scratch matrices and helper functions returning arrays
are *slower* than torch -- numba's reference counting of the array views dominates), and the
kernels read the float32 parameters in place (no float64 copies).

**The projection runs in blocks of** ``_BLOCK`` **Gaussians** (``prange`` over blocks). A block's
parameters are first gathered into rows of one flat array (:func:`_gather_params`), so the
per-Gaussian loop (:func:`_project_lanes`, :func:`_project_bwd_lanes`) reads and writes contiguous
lanes at compile-time-constant row offsets, takes the camera as scalars, and has no branch (both
sides of every case are computed and one is selected): LLVM vectorises it (AVX2), where it cannot
vectorise a loop over the ``(N, 3)`` rows of the model. In a training step on a trained 32k-Gaussian
model at 240x135 the projection forward takes about 1 ms against 2.3-3.0 ms one Gaussian at a time
(``benchmarks/results/train_step_trained_baseline.md``). The lanes do the same operations in the
same order (no fast-math), so they give the same bits; a test checks that the block a Gaussian falls
in changes none of its outputs or gradients.

**The SH colours run in blocks too**, with the loops turned around: a block's directions, basis values
(:func:`_basis_lanes`, all 16 whatever the degree) and coefficients (:func:`_gather_coefficients`) go
into rows, and each sum is one vectorised loop over the lanes per coefficient (:func:`_sum_lanes`,
:func:`_mean_grad_lanes`), where a loop over one Gaussian's coefficients waits on every addition in
turn. The backward packs a block's rendered Gaussians into its lanes, so the ones it skips cost no
lane. Each lane adds its terms in the same order as that loop, so again the same bits (tested). In a
training step on Pots' trained 32k-Gaussian model the SH forward and the projection + SH backward take
0.1-0.5 ms less than one Gaussian at a time (``benchmarks/results/train_step_sh_baseline.md``): reading
the coefficients (45 floats per Gaussian, from beyond the caches) bounds the forward.

Precision: the parameters' products among themselves (the rotation, ``M`` and ``Σ``) are in the
inputs' dtype, as in the torch reference; everything that meets the float64 camera is float64, cast
to the inputs' dtype at the end. Differences from the torch reference are rounding only;
``radii`` come from the same float64 values and can differ from the reference's by one pixel
where ``3 sqrt(λ_max)`` is within rounding of an integer (only the tile coverage depends on it).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from splatkit.raster.numba_threads import configure_numba
from splatkit.raster.projection import DILATION, NEAR_PLANE, SIGMA_EXTENT, Projected
from splatkit.raster.sh import C0, C1, C2, C3

configure_numba()

__all__ = ["project_gaussians", "sh_colors"]

_JIT = dict(cache=True, fastmath=False, nogil=True)
_NORM_EPS = 1e-12  # torch.nn.functional.normalize's


# Gaussians per block: a block's inputs are gathered into rows (one per field) so that the per-Gaussian
# loop reads and writes contiguous lanes and LLVM vectorises it (AVX2: 4 float64 / 8 float32 lanes).
_BLOCK = 64
# The per-Gaussian loops have no branch: both sides are computed and one is selected. ``error_model``
# "numpy" drops the division-by-zero check (a branch per division that keeps LLVM from vectorising);
# every division here has a guarded, non-zero divisor, so no result changes.
_LANES_JIT = dict(_JIT, error_model="numpy")
# Rows of a gathered block of Gaussian parameters (in the inputs' dtype).
_MX, _MY, _MZ, _QW, _QX, _QY, _QZ, _S0, _S1, _S2 = range(10)
_N_PARAMS = 10


@njit(inline="always", **_JIT)
def _cell(row, j):
    """Index of lane ``j`` (``np.uint64``) of ``row`` in a flat block: rows ``_BLOCK`` apart, a compile-time
    constant, so LLVM sees that the rows of one block never overlap (no run-time alias checks)."""
    return np.uint64(row * _BLOCK) + j


@njit(inline="always", **_JIT)
def _block_span(block, n):
    """First Gaussian ``lo`` and count ``m`` of ``block`` of ``n`` Gaussians (the last block may be partial)."""
    lo = block * _BLOCK
    return lo, min(n, lo + _BLOCK) - lo


@njit(**_JIT)
def _gather_params(means, quats, scales, lo, m, blk):
    """Rows ``lo .. lo + m`` of ``means``, ``quats``, ``scales`` into the rows of the flat block ``blk``."""
    for jj in range(m):
        i, j = np.uint64(lo + jj), np.uint64(jj)
        for r in range(3):
            blk[_cell(_MX + r, j)] = means[i, r]
            blk[_cell(_S0 + r, j)] = scales[i, r]
        for r in range(4):
            blk[_cell(_QW + r, j)] = quats[i, r]


@njit(**_JIT)
def _camera(view, k, lims):
    """The camera as a tuple of float64 scalars: the per-Gaussian loops keep them in registers (loaded
    from arrays inside the loop, LLVM would have to assume the output stores change them)."""
    return (view[0, 0], view[0, 1], view[0, 2], view[0, 3], view[1, 0], view[1, 1], view[1, 2], view[1, 3],
            view[2, 0], view[2, 1], view[2, 2], view[2, 3], k[0, 0], k[1, 1], k[0, 2], k[1, 2], lims[0], lims[1])


@njit(inline="always", **_JIT)
def _lane(blk, j):
    """Lane ``j`` of a gathered block: the ``params`` of :func:`_geometry`."""
    return (blk[_cell(_MX, j)], blk[_cell(_MY, j)], blk[_cell(_MZ, j)],
            blk[_cell(_QW, j)], blk[_cell(_QX, j)], blk[_cell(_QY, j)], blk[_cell(_QZ, j)],
            blk[_cell(_S0, j)], blk[_cell(_S1, j)], blk[_cell(_S2, j)])


@njit(inline="always", **_LANES_JIT)
def _geometry(params, cam):
    """Every intermediate of one Gaussian's projection (scalars in, scalars out: nothing allocated or
    reference-counted, so the per-Gaussian loops that inline it vectorise).

    The parameters stay in their dtype where they only meet each other (the rotation, ``M`` and
    ``Σ`` of float32 parameters are float32, as in the torch reference) and everything that meets
    the float64 camera is float64.
    """
    mx, my, mz, qw, qx, qy, qz, s0, s1, s2 = params
    w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23, fx, fy, _, _, lim_x, lim_y = cam  # W: view matrix
    px = w00 * mx + w01 * my + w02 * mz + w03
    py = w10 * mx + w11 * my + w12 * mz + w13
    pz = w20 * mx + w21 * my + w22 * mz + w23
    in_front = pz > NEAR_PLANE
    zs = pz if in_front else 1.0
    ux, uy = px / zs, py / zs
    tx = zs * min(max(ux, -lim_x), lim_x)
    ty = zs * min(max(uy, -lim_y), lim_y)
    # J = [[fx/z, 0, j02], [0, fy/z, j12]]; T = J W (2 x 3)
    j00, j02, j11, j12 = fx / zs, -fx * tx / (zs * zs), fy / zs, -fy * ty / (zs * zs)
    t00 = j00 * w00 + j02 * w20
    t01 = j00 * w01 + j02 * w21
    t02 = j00 * w02 + j02 * w22
    t10 = j11 * w10 + j12 * w20
    t11 = j11 * w11 + j12 * w21
    t12 = j11 * w12 + j12 * w22
    qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), _NORM_EPS)
    w, x, y, z = qw / qn, qx / qn, qy / qn, qz / qn
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    # M = R diag(s); Σ = M Mᵀ (symmetric: six entries)
    m00, m01, m02 = r00 * s0, r01 * s1, r02 * s2
    m10, m11, m12 = r10 * s0, r11 * s1, r12 * s2
    m20, m21, m22 = r20 * s0, r21 * s1, r22 * s2
    c00 = m00 * m00 + m01 * m01 + m02 * m02
    c01 = m00 * m10 + m01 * m11 + m02 * m12
    c02 = m00 * m20 + m01 * m21 + m02 * m22
    c11 = m10 * m10 + m11 * m11 + m12 * m12
    c12 = m10 * m20 + m11 * m21 + m12 * m22
    c22 = m20 * m20 + m21 * m21 + m22 * m22
    # U = T Σ (2 x 3); Σ' = U Tᵀ
    u00 = t00 * c00 + t01 * c01 + t02 * c02
    u01 = t00 * c01 + t01 * c11 + t02 * c12
    u02 = t00 * c02 + t01 * c12 + t02 * c22
    u10 = t10 * c00 + t11 * c01 + t12 * c02
    u11 = t10 * c01 + t11 * c11 + t12 * c12
    u12 = t10 * c02 + t11 * c12 + t12 * c22
    a = u00 * t00 + u01 * t01 + u02 * t02 + DILATION
    b = u00 * t10 + u01 * t11 + u02 * t12
    c = u10 * t10 + u11 * t11 + u12 * t12 + DILATION
    return (px, py, pz, zs, in_front, ux, uy, tx, ty, (t00, t01, t02, t10, t11, t12), (w, x, y, z, qn),
            (r00, r01, r02, r10, r11, r12, r20, r21, r22), (s0, s1, s2),
            (m00, m01, m02, m10, m11, m12, m20, m21, m22), (u00, u01, u02, u10, u11, u12), a, b, c)


# Rows of a block of projection outputs (float64, rounded to the dtype when scattered).
_CON_A, _CON_B, _CON_C, _U, _V, _DEPTH = range(6)


@njit(**_LANES_JIT)
def _project_lanes(blk, m, cam, width, height, out, rad_out):
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    for jj in range(m):
        j = np.uint64(jj)
        px, py, pz, zs, in_front, _, _, _, _, _, _, _, _, _, _, a, b, c = _geometry(_lane(blk, j), cam)
        det = a * c - b * b
        ok = in_front & (det > 0)
        ds = det if ok else 1.0
        out[_cell(_CON_A, j)], out[_cell(_CON_B, j)], out[_cell(_CON_C, j)] = c / ds, -b / ds, a / ds
        u = fx * px / zs + cx
        v = fy * py / zs + cy
        out[_cell(_U, j)], out[_cell(_V, j)], out[_cell(_DEPTH, j)] = u, v, pz
        mid = 0.5 * (a + c)
        lam = mid + math.sqrt(max(mid * mid - det, 0.1))
        rad = math.ceil(SIGMA_EXTENT * math.sqrt(lam))
        on = (u + rad > 0) & (u - rad < width) & (v + rad > 0) & (v - rad < height)
        rad_out[j] = np.int32(rad) if (ok & on) else np.int32(0)


@njit(parallel=True, **_JIT)
def _project_fwd(means, quats, scales, view, k, lims, width, height, means2d, conics, depths, radii):
    n, cam = means.shape[0], _camera(view, k, lims)
    for block in prange((n + _BLOCK - 1) // _BLOCK):
        lo, m = _block_span(block, n)
        blk = np.empty(_N_PARAMS * _BLOCK, means.dtype)
        out = np.empty(6 * _BLOCK)
        rad = np.empty(_BLOCK, np.int32)
        _gather_params(means, quats, scales, lo, m, blk)
        _project_lanes(blk, m, cam, width, height, out, rad)
        for jj in range(m):
            i, j = np.uint64(lo + jj), np.uint64(jj)
            for r in range(3):
                conics[i, r] = out[_cell(_CON_A + r, j)]
            means2d[i, 0], means2d[i, 1] = out[_cell(_U, j)], out[_cell(_V, j)]
            depths[i] = out[_cell(_DEPTH, j)]
            radii[i] = rad[j]


@njit(**_JIT)
def _zero_row(out, i):
    """Row ``i`` of a C-contiguous array (any shape after the first axis) to zero."""
    flat = out[i].reshape(-1)
    for j in range(flat.shape[0]):
        flat[j] = 0.0


@njit(**_JIT)
def _all_zero(values):
    """Whether every entry of a 1-D array is zero."""
    for v in values:
        if v != 0.0:
            return False
    return True


# Rows of a block of upstream gradients (in the dtype) and of parameter gradients (float64).
_G_U, _G_V, _G_CA, _G_CB, _G_CC, _G_DEPTH = range(6)
_GM0, _GM1, _GM2, _GQW, _GQX, _GQY, _GQZ, _GS0, _GS1, _GS2 = range(10)


@njit(**_LANES_JIT)
def _project_bwd_lanes(blk, up, m, cam, out):
    w00, w01, w02, _, w10, w11, w12, _, w20, w21, w22, _, fx, fy, _, _, lx, ly = cam  # W: the view rotation
    for jj in range(m):
        j = np.uint64(jj)
        px, py, _, zs, in_front, ux, uy, tx, ty, tt, q, rr, ss, mm, uu, a, b, c = _geometry(_lane(blk, j), cam)
        t00, t01, t02, t10, t11, t12 = tt
        det = a * c - b * b
        g0, g1, g2 = up[_cell(_G_CA, j)], up[_cell(_G_CB, j)], up[_cell(_G_CC, j)]
        proper = in_front & (det > 0)
        inv = 1.0 / (det if proper else 1.0)
        gd = -(g0 * c - g1 * b + g2 * a) * inv * inv
        ga = g2 * inv + gd * c if proper else g2
        gb = -g1 * inv - 2.0 * b * gd if proper else -g1
        gc = g0 * inv + gd * a if proper else g0
        # Σ' = T Σ Tᵀ with ∂L/∂Σ' = [[ga, gb], [0, gc]] (b is read from the upper entry only);
        # S = G + Gᵀ gives ∂L/∂T = S T Σ = S U and ∂L/∂Σ = Tᵀ S T / 2 per side, so ∂L/∂M = Tᵀ S T M.
        s00, s01, s11 = 2.0 * ga, gb, 2.0 * gc
        u00, u01, u02, u10, u11, u12 = uu
        gt00, gt01, gt02 = s00 * u00 + s01 * u10, s00 * u01 + s01 * u11, s00 * u02 + s01 * u12
        gt10, gt11, gt12 = s01 * u00 + s11 * u10, s01 * u01 + s11 * u11, s01 * u02 + s11 * u12
        # V = Tᵀ S T (3 x 3, symmetric) via its rows w_r = s00 t0r t0 + s01 (t0r t1 + t1r t0) + s11 t1r t1
        a0, a1, a2 = s00 * t00 + s01 * t10, s00 * t01 + s01 * t11, s00 * t02 + s01 * t12  # (S T)[0]
        b0, b1, b2 = s01 * t00 + s11 * t10, s01 * t01 + s11 * t11, s01 * t02 + s11 * t12  # (S T)[1]
        v00, v01, v02 = t00 * a0 + t10 * b0, t00 * a1 + t10 * b1, t00 * a2 + t10 * b2
        v11, v12 = t01 * a1 + t11 * b1, t01 * a2 + t11 * b2
        v22 = t02 * a2 + t12 * b2
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = mm
        gm00, gm01, gm02 = v00 * m00 + v01 * m10 + v02 * m20, v00 * m01 + v01 * m11 + v02 * m21, \
            v00 * m02 + v01 * m12 + v02 * m22
        gm10, gm11, gm12 = v01 * m00 + v11 * m10 + v12 * m20, v01 * m01 + v11 * m11 + v12 * m21, \
            v01 * m02 + v11 * m12 + v12 * m22
        gm20, gm21, gm22 = v02 * m00 + v12 * m10 + v22 * m20, v02 * m01 + v12 * m11 + v22 * m21, \
            v02 * m02 + v12 * m12 + v22 * m22
        # T = J W: only J's non-constant entries j00, j02, j11, j12 carry gradient
        gj00 = gt00 * w00 + gt01 * w01 + gt02 * w02
        gj02 = gt00 * w20 + gt01 * w21 + gt02 * w22
        gj11 = gt10 * w10 + gt11 * w11 + gt12 * w12
        gj12 = gt10 * w20 + gt11 * w21 + gt12 * w22
        z2, z3 = zs * zs, zs * zs * zs
        g_zs = gj00 * (-fx / z2) + gj02 * (2.0 * fx * tx / z3) + gj11 * (-fy / z2) + gj12 * (2.0 * fy * ty / z3)
        g_tx, g_ty = gj02 * (-fx / z2), gj12 * (-fy / z2)
        # t = z_s clamp(p / z_s, ±lim); clamp passes the gradient on [-lim, lim] (as torch.clamp)
        g_zs += g_tx * min(max(ux, -lx), lx) + g_ty * min(max(uy, -ly), ly)
        in_x, in_y = (-lx <= ux) & (ux <= lx), (-ly <= uy) & (uy <= ly)
        gp0 = 0.0 + g_tx if in_x else 0.0
        g_zs = g_zs - g_tx * px / zs if in_x else g_zs
        gp1 = 0.0 + g_ty if in_y else 0.0
        g_zs = g_zs - g_ty * py / zs if in_y else g_zs
        # means2d = (fx p0 / z_s + cx, fy p1 / z_s + cy)
        gu, gv = up[_cell(_G_U, j)], up[_cell(_G_V, j)]
        gp0 += gu * fx / zs
        gp1 += gv * fy / zs
        g_zs -= (gu * fx * px + gv * fy * py) / z2
        gz = up[_cell(_G_DEPTH, j)] + (g_zs if in_front else 0.0)
        out[_cell(_GM0, j)] = w00 * gp0 + w10 * gp1 + w20 * gz
        out[_cell(_GM1, j)] = w01 * gp0 + w11 * gp1 + w21 * gz
        out[_cell(_GM2, j)] = w02 * gp0 + w12 * gp1 + w22 * gz
        # M = R diag(s)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rr
        s0, s1, s2 = ss
        out[_cell(_GS0, j)] = gm00 * r00 + gm10 * r10 + gm20 * r20
        out[_cell(_GS1, j)] = gm01 * r01 + gm11 * r11 + gm21 * r21
        out[_cell(_GS2, j)] = gm02 * r02 + gm12 * r12 + gm22 * r22
        g00, g01, g02 = gm00 * s0, gm01 * s1, gm02 * s2
        g10, g11, g12 = gm10 * s0, gm11 * s1, gm12 * s2
        g20, g21, g22 = gm20 * s0, gm21 * s1, gm22 * s2
        w, x, y, z, qn = q
        gw = 2 * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21)
        gx = 2 * (y * g01 + z * g02 + y * g10 - 2 * x * g11 - w * g12 + z * g20 + w * g21 - 2 * x * g22)
        gy = 2 * (-2 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2 * y * g22)
        gzq = 2 * (-2 * z * g00 - w * g01 + x * g02 + w * g10 - 2 * z * g11 + y * g12 + x * g20 + y * g21)
        # q / max(|q|, eps): at the clamp the map is linear in q
        clamped = qn <= _NORM_EPS
        dot = w * gw + x * gx + y * gy + z * gzq
        out[_cell(_GQW, j)] = gw / qn if clamped else (gw - w * dot) / qn
        out[_cell(_GQX, j)] = gx / qn if clamped else (gx - x * dot) / qn
        out[_cell(_GQY, j)] = gy / qn if clamped else (gy - y * dot) / qn
        out[_cell(_GQZ, j)] = gzq / qn if clamped else (gzq - z * dot) / qn


@njit(parallel=True, **_JIT)
def _project_bwd(means, quats, scales, view, k, lims, g_m2d, g_con, g_dep, g_means, g_quats, g_scales):
    n, cam = means.shape[0], _camera(view, k, lims)
    for block in prange((n + _BLOCK - 1) // _BLOCK):
        lo, m = _block_span(block, n)
        blk = np.empty(_N_PARAMS * _BLOCK, means.dtype)
        up = np.empty(6 * _BLOCK, g_con.dtype)
        out = np.empty(10 * _BLOCK)
        rendered = np.empty(_BLOCK, np.bool_)
        any_rendered = False
        for jj in range(m):
            i, j = np.uint64(lo + jj), np.uint64(jj)
            up[_cell(_G_U, j)], up[_cell(_G_V, j)] = g_m2d[i, 0], g_m2d[i, 1]
            up[_cell(_G_CA, j)], up[_cell(_G_CB, j)], up[_cell(_G_CC, j)] = g_con[i, 0], g_con[i, 1], g_con[i, 2]
            up[_cell(_G_DEPTH, j)] = g_dep[i]
            rendered[j] = not (g_dep[i] == 0.0 and _all_zero(g_m2d[i]) and _all_zero(g_con[i]))
            any_rendered |= rendered[j]
        if any_rendered:
            _gather_params(means, quats, scales, lo, m, blk)
            _project_bwd_lanes(blk, up, m, cam, out)
        for jj in range(m):
            i, j = np.uint64(lo + jj), np.uint64(jj)
            if not rendered[j]:  # not rendered: zero rows (module docstring)
                _zero_row(g_means, i)
                _zero_row(g_quats, i)
                _zero_row(g_scales, i)
                continue
            for r in range(3):
                g_means[i, r] = out[_cell(_GM0 + r, j)]
                g_scales[i, r] = out[_cell(_GS0 + r, j)]
            for r in range(4):
                g_quats[i, r] = out[_cell(_GQW + r, j)]


def _arrays(viewmat, K, width, height):
    view = np.ascontiguousarray(viewmat.detach().to(torch.float64).numpy())
    k = np.ascontiguousarray(K.detach().to(torch.float64).numpy())
    lims = np.array([1.3 * 0.5 * width / k[0, 0], 1.3 * 0.5 * height / k[1, 1]])
    return view, k, lims


def _np(t: torch.Tensor) -> np.ndarray:
    """A tensor's values as a C-contiguous array of its own dtype (no copy when already contiguous)."""
    return np.ascontiguousarray(t.detach().numpy())


def _grad_or_zeros(g, shape, dtype) -> np.ndarray:
    return np.zeros(shape, dtype) if g is None else _np(g)


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, width, height):
        view, k, lims = _arrays(viewmat, K, width, height)
        m, q, s = _np(means), _np(quats), _np(scales)
        n, dt = m.shape[0], m.dtype
        means2d, conics, depths = np.empty((n, 2), dt), np.empty((n, 3), dt), np.empty(n, dt)
        radii = np.empty(n, np.int32)
        _project_fwd(m, q, s, view, k, lims, width, height, means2d, conics, depths, radii)
        ctx.saved = (m, q, s, view, k, lims)
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        return torch.from_numpy(means2d), torch.from_numpy(conics), torch.from_numpy(depths), radii_t

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_m2d, g_con, g_dep, _g_radii):
        m, q, s, view, k, lims = ctx.saved
        n, dt = m.shape[0], m.dtype
        g_means, g_quats, g_scales = np.empty((n, 3), dt), np.empty((n, 4), dt), np.empty((n, 3), dt)
        _project_bwd(m, q, s, view, k, lims, _grad_or_zeros(g_m2d, (n, 2), dt), _grad_or_zeros(g_con, (n, 3), dt),
                     _grad_or_zeros(g_dep, (n,), dt), g_means, g_quats, g_scales)
        return (torch.from_numpy(g_means), torch.from_numpy(g_quats), torch.from_numpy(g_scales),
                None, None, None, None)


def project_gaussians(means, quats, scales, viewmat, K, width, height) -> Projected:
    """:func:`splatkit.raster.projection.project_gaussians` as one fused numba kernel (CPU)."""
    if not (means.dtype == quats.dtype == scales.dtype):
        raise TypeError(f"project_gaussians: means, quats, scales must share a dtype, got "
                        f"{means.dtype}, {quats.dtype}, {scales.dtype}")
    means2d, conics, depths, radii = _Project.apply(means, quats, scales, viewmat, K, int(width), int(height))
    return Projected(means2d, conics, depths, radii)


# ---------------------------------------------------------------------------------------------- SH
# In blocks of ``_BLOCK`` Gaussians, the loops turned around (module docstring).
_N_BASIS = 16  # basis functions up to degree 3
# Rows of a block of view directions (float64): the unit direction and the length it was divided by.
_DIR_X, _DIR_Y, _DIR_Z, _DIR_N = range(4)


@njit(**_LANES_JIT)
def _direction_lanes(means, center, lanes, m, dirs):
    """``normalize(means - center)`` of Gaussians ``lanes[:m]`` into the rows of ``dirs``, and the clamped length."""
    cx, cy, cz = center[0], center[1], center[2]
    for jj in range(m):
        i, j = np.uint64(lanes[jj]), np.uint64(jj)
        vx, vy, vz = means[i, 0] - cx, means[i, 1] - cy, means[i, 2] - cz
        n = max(math.sqrt(vx * vx + vy * vy + vz * vz), _NORM_EPS)
        dirs[_cell(_DIR_X, j)], dirs[_cell(_DIR_Y, j)], dirs[_cell(_DIR_Z, j)] = vx / n, vy / n, vz / n
        dirs[_cell(_DIR_N, j)] = n


@njit(inline="always", **_JIT)
def _unit_direction(dirs, j):
    return dirs[_cell(_DIR_X, j)], dirs[_cell(_DIR_Y, j)], dirs[_cell(_DIR_Z, j)]


@njit(**_LANES_JIT)
def _basis_lanes(dirs, m, basis):
    """The 16 basis values of each lane's direction into rows 0..15 of ``basis``.

    :func:`splatkit.raster.sh.sh_basis`'s formulas. All 16 whatever the degree (the callers read the first
    ``(degree + 1)²``): a test per degree inside the loop would keep it from vectorising.
    """
    for jj in range(m):
        j = np.uint64(jj)
        x, y, z = _unit_direction(dirs, j)
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        basis[_cell(0, j)] = C0
        basis[_cell(1, j)], basis[_cell(2, j)], basis[_cell(3, j)] = -C1 * y, C1 * z, -C1 * x
        basis[_cell(4, j)], basis[_cell(5, j)] = C2[0] * xy, C2[1] * yz
        basis[_cell(6, j)] = C2[2] * (2 * zz - xx - yy)
        basis[_cell(7, j)], basis[_cell(8, j)] = C2[3] * xz, C2[4] * (xx - yy)
        basis[_cell(9, j)] = C3[0] * y * (3 * xx - yy)
        basis[_cell(10, j)] = C3[1] * xy * z
        basis[_cell(11, j)] = C3[2] * y * (4 * zz - xx - yy)
        basis[_cell(12, j)] = C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
        basis[_cell(13, j)] = C3[4] * x * (4 * zz - xx - yy)
        basis[_cell(14, j)] = C3[5] * z * (xx - yy)
        basis[_cell(15, j)] = C3[6] * x * (xx - 3 * yy)


@njit(**_LANES_JIT)
def _basis_grad_lanes(dirs, m, grads):
    """The derivatives of :func:`_basis_lanes`' values along x, y, z into rows ``3 k + axis`` of ``grads``."""
    for jj in range(m):
        j = np.uint64(jj)
        x, y, z = _unit_direction(dirs, j)
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        grads[_cell(0, j)], grads[_cell(1, j)], grads[_cell(2, j)] = 0.0, 0.0, 0.0
        grads[_cell(3, j)], grads[_cell(4, j)], grads[_cell(5, j)] = 0.0, -C1, 0.0
        grads[_cell(6, j)], grads[_cell(7, j)], grads[_cell(8, j)] = 0.0, 0.0, C1
        grads[_cell(9, j)], grads[_cell(10, j)], grads[_cell(11, j)] = -C1, 0.0, 0.0
        grads[_cell(12, j)], grads[_cell(13, j)], grads[_cell(14, j)] = C2[0] * y, C2[0] * x, 0.0
        grads[_cell(15, j)], grads[_cell(16, j)], grads[_cell(17, j)] = 0.0, C2[1] * z, C2[1] * y
        grads[_cell(18, j)], grads[_cell(19, j)] = -2 * C2[2] * x, -2 * C2[2] * y
        grads[_cell(20, j)] = 4 * C2[2] * z
        grads[_cell(21, j)], grads[_cell(22, j)], grads[_cell(23, j)] = C2[3] * z, 0.0, C2[3] * x
        grads[_cell(24, j)], grads[_cell(25, j)], grads[_cell(26, j)] = 2 * C2[4] * x, -2 * C2[4] * y, 0.0
        grads[_cell(27, j)], grads[_cell(28, j)] = C3[0] * 6 * xy, C3[0] * (3 * xx - 3 * yy)
        grads[_cell(29, j)] = 0.0
        grads[_cell(30, j)], grads[_cell(31, j)], grads[_cell(32, j)] = C3[1] * yz, C3[1] * xz, C3[1] * xy
        grads[_cell(33, j)], grads[_cell(34, j)] = -2 * C3[2] * xy, C3[2] * (4 * zz - xx - 3 * yy)
        grads[_cell(35, j)] = 8 * C3[2] * yz
        grads[_cell(36, j)], grads[_cell(37, j)] = -6 * C3[3] * xz, -6 * C3[3] * yz
        grads[_cell(38, j)] = C3[3] * (6 * zz - 3 * xx - 3 * yy)
        grads[_cell(39, j)], grads[_cell(40, j)] = C3[4] * (4 * zz - 3 * xx - yy), -2 * C3[4] * xy
        grads[_cell(41, j)] = 8 * C3[4] * xz
        grads[_cell(42, j)], grads[_cell(43, j)] = 2 * C3[5] * xz, -2 * C3[5] * yz
        grads[_cell(44, j)] = C3[5] * (xx - yy)
        grads[_cell(45, j)], grads[_cell(46, j)] = C3[6] * (3 * xx - 3 * yy), -6 * C3[6] * xy
        grads[_cell(47, j)] = 0.0


@njit(**_JIT)
def _gather_coefficients(dc, rest, lanes, m, k, coef):
    """The first ``k`` SH coefficients of Gaussians ``lanes[:m]`` into rows ``3 r + channel`` of ``coef`` (``r = 0``:
    ``dc``).

    ``rest`` is ``(N, 3 (K - 1))``: the ``(N, K - 1, 3)`` coefficients above the constant one, flattened per Gaussian.
    """
    for jj in range(m):
        i, j = np.uint64(lanes[jj]), np.uint64(jj)
        for ch in range(3):
            coef[_cell(ch, j)] = dc[i, ch]
        for q in range(3 * (k - 1)):
            coef[_cell(3 + q, j)] = rest[i, q]


@njit(**_LANES_JIT)
def _sum_lanes(basis, coef, k, m, sums):
    """Row ``ch`` of ``sums``: ``Σ_{r<k} basis[r] · coef[3 r + ch]`` per lane, added in increasing ``r``."""
    for jj in range(m):
        j = np.uint64(jj)
        b = basis[_cell(0, j)]
        sums[_cell(0, j)], sums[_cell(1, j)], sums[_cell(2, j)] = \
            b * coef[_cell(0, j)], b * coef[_cell(1, j)], b * coef[_cell(2, j)]
    for r in range(1, k):
        for jj in range(m):
            j = np.uint64(jj)
            b = basis[_cell(r, j)]
            sums[_cell(0, j)] += b * coef[_cell(3 * r, j)]
            sums[_cell(1, j)] += b * coef[_cell(3 * r + 1, j)]
            sums[_cell(2, j)] += b * coef[_cell(3 * r + 2, j)]


@njit(**_LANES_JIT)
def _gate_lanes(g_out, sums, lanes, m, gate):
    """Row ``ch`` of ``gate``: the upstream gradient of channel ``ch``, 0 where ``max(·, 0)`` clamped it."""
    for jj in range(m):
        i, j = np.uint64(lanes[jj]), np.uint64(jj)
        for ch in range(3):
            gate[_cell(ch, j)] = g_out[i, ch] if sums[_cell(ch, j)] + 0.5 >= 0.0 else 0.0


@njit(**_LANES_JIT)
def _mean_grad_lanes(dirs, grads, coef, gate, k, m, out):
    """Rows 0..2 of ``out``: the gradient w.r.t. the means through the view direction.

    ``Σ_ch Σ_r ∂basis_r/∂dir · coef[3 r + ch] · gate[ch]`` (channel by channel, ``r`` increasing) through
    ``dir = v / max(|v|, eps)``: ``(g - dir (dir·g)) / |v|``, or ``g / eps`` where the length is clamped.
    """
    for jj in range(m):
        j = np.uint64(jj)
        out[_cell(0, j)], out[_cell(1, j)], out[_cell(2, j)] = 0.0, 0.0, 0.0
    for ch in range(3):
        for r in range(1, k):
            for jj in range(m):
                j = np.uint64(jj)
                c, g = coef[_cell(3 * r + ch, j)], gate[_cell(ch, j)]
                out[_cell(0, j)] += grads[_cell(3 * r, j)] * c * g
                out[_cell(1, j)] += grads[_cell(3 * r + 1, j)] * c * g
                out[_cell(2, j)] += grads[_cell(3 * r + 2, j)] * c * g
    for jj in range(m):
        j = np.uint64(jj)
        x, y, z = _unit_direction(dirs, j)
        n = dirs[_cell(_DIR_N, j)]
        gx, gy, gz = out[_cell(0, j)], out[_cell(1, j)], out[_cell(2, j)]
        clamped = n <= _NORM_EPS
        dot = x * gx + y * gy + z * gz
        out[_cell(0, j)] = gx / n if clamped else (gx - x * dot) / n
        out[_cell(1, j)] = gy / n if clamped else (gy - y * dot) / n
        out[_cell(2, j)] = gz / n if clamped else (gz - z * dot) / n


@njit(**_JIT)
def _sh_block(means, center, dc, rest, lanes, m, k):
    """The first ``k`` coefficients' sums of Gaussians ``lanes[:m]`` (before the offset) and what the backward
    reuses: ``(dirs, basis, coef, sums)``, the rows of :func:`_direction_lanes`, :func:`_basis_lanes`,
    :func:`_gather_coefficients` and :func:`_sum_lanes`."""
    dirs, basis, sums = np.empty(4 * _BLOCK), np.empty(_N_BASIS * _BLOCK), np.empty(3 * _BLOCK)
    coef = np.empty(3 * _N_BASIS * _BLOCK, dc.dtype)
    _direction_lanes(means, center, lanes, m, dirs)
    _basis_lanes(dirs, m, basis)
    _gather_coefficients(dc, rest, lanes, m, k, coef)
    _sum_lanes(basis, coef, k, m, sums)
    return dirs, basis, coef, sums


@njit(parallel=True, **_JIT)
def _sh_fwd(degree, means, center, dc, rest, out):
    k, n = (degree + 1) ** 2, means.shape[0]
    for block in prange((n + _BLOCK - 1) // _BLOCK):
        lo, m = _block_span(block, n)
        _, _, _, sums = _sh_block(means, center, dc, rest, np.arange(lo, lo + m), m, k)
        for jj in range(m):
            i, j = np.uint64(lo + jj), np.uint64(jj)
            for ch in range(3):
                out[i, ch] = max(sums[_cell(ch, j)] + 0.5, 0.0)


@njit(parallel=True, **_JIT)
def _sh_bwd(degree, means, center, dc, rest, g_out, g_means, g_dc, g_rest):
    k, n = (degree + 1) ** 2, means.shape[0]
    for block in prange((n + _BLOCK - 1) // _BLOCK):
        lo, m = _block_span(block, n)
        lanes = np.empty(_BLOCK, np.int64)  # the block's rendered Gaussians, side by side
        used = 0
        for i in range(lo, lo + m):
            # Not rendered (module docstring). Written out: the array views of ``_all_zero`` / ``_zero_row``
            # cost their reference counting once per Gaussian here.
            if g_out[i, 0] == 0.0 and g_out[i, 1] == 0.0 and g_out[i, 2] == 0.0:
                for ch in range(3):
                    g_means[i, ch] = g_dc[i, ch] = 0.0
                for q in range(rest.shape[1]):
                    g_rest[i, q] = 0.0
            else:
                lanes[used] = i
                used += 1
        if used == 0:
            continue
        dirs, basis, coef, sums = _sh_block(means, center, dc, rest, lanes, used, k)
        grads, gate, g_dir = np.empty(3 * _N_BASIS * _BLOCK), np.empty(3 * _BLOCK), np.empty(3 * _BLOCK)
        _basis_grad_lanes(dirs, used, grads)
        _gate_lanes(g_out, sums, lanes, used, gate)
        _mean_grad_lanes(dirs, grads, coef, gate, k, used, g_dir)
        for jj in range(used):
            i, j = np.uint64(lanes[jj]), np.uint64(jj)
            g0, g1, g2 = gate[_cell(0, j)], gate[_cell(1, j)], gate[_cell(2, j)]
            b = basis[_cell(0, j)]
            g_dc[i, 0], g_dc[i, 1], g_dc[i, 2] = b * g0, b * g1, b * g2
            for r in range(1, k):
                b, q = basis[_cell(r, j)], np.uint64(3 * r - 3)
                g_rest[i, q], g_rest[i, q + 1], g_rest[i, q + 2] = b * g0, b * g1, b * g2
            for ch in range(3):
                g_means[i, ch] = g_dir[_cell(ch, j)]


class _SH(torch.autograd.Function):
    @staticmethod
    def forward(ctx, degree, means, center, dc, rest):
        m, c, d, r = _np(means), _np(center.to(torch.float64)), _np(dc), _np(rest)
        r = r.reshape(r.shape[0], 3 * r.shape[1])  # per Gaussian, the coefficients in one row
        out = np.empty(d.shape, d.dtype)
        _sh_fwd(degree, m, c, d, r, out)
        ctx.saved = (degree, m, c, d, r)
        return torch.from_numpy(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_out):
        degree, m, c, d, r = ctx.saved
        # The kernel writes the coefficients up to the degree; only those above it need zeros.
        full = 3 * ((degree + 1) ** 2 - 1) == r.shape[1]
        g_rest = np.empty(r.shape, r.dtype) if full else np.zeros(r.shape, r.dtype)
        g_means, g_dc = np.empty(m.shape, m.dtype), np.empty(d.shape, d.dtype)
        _sh_bwd(degree, m, c, d, r, _np(g_out), g_means, g_dc, g_rest)
        g_rest = torch.from_numpy(g_rest.reshape(r.shape[0], r.shape[1] // 3, 3))
        return None, torch.from_numpy(g_means), None, torch.from_numpy(g_dc), g_rest


def sh_colors(degree: int, sh_dc: torch.Tensor, sh_rest: torch.Tensor, means: torch.Tensor,
              center: torch.Tensor) -> torch.Tensor:
    """``eval_sh(degree, cat([sh_dc[:, None], sh_rest], 1), normalize(means - center))``, fused (CPU).

    ``sh_dc`` (N, 3), ``sh_rest`` (N, K - 1, 3) with ``K >= (degree + 1)²``; differentiable in
    ``means``, ``sh_dc`` and ``sh_rest``.
    """
    k = (degree + 1) ** 2
    if sh_rest.shape[1] + 1 < k:
        raise ValueError(f"eval_sh: degree {degree} needs {k} coefficients, got {sh_rest.shape[1] + 1}")
    if sh_dc.shape[1] != 3:
        raise ValueError(f"sh_colors: the fused kernel evaluates RGB (3 channels), got {sh_dc.shape[1]}; use "
                         "splatkit.raster.sh.eval_sh")
    return _SH.apply(int(degree), means, center, sh_dc, sh_rest)
