"""``exp`` of a float32 as glibc's ``expf`` computes it, written out so that a numba loop can inline and vectorise it.

A call to the C library's ``expf`` (what ``math.exp`` of a float32 compiles to) keeps LLVM from vectorising the
loop around it, and every call spills the caller's floating-point registers (all of them are caller-saved on
x86-64). :func:`expf` is the same algorithm as glibc's (2.28 and later; Szabolcs Nagy's, from Arm's optimized
routines): ``x · 32 / ln 2 = k + r`` with ``|r| <= 1/2``, ``2^(k/32)`` from a 32-entry table and ``2^(r/32)`` by a
cubic, all in float64, rounded to float32 once. With the table's entries (``2^(i/32)`` correctly rounded, computed
here) and the published coefficients it gives the C library's bits: every float32 in ``[-4.5, 0]`` (the powers the
compositing evaluates) was compared, and a test checks it where the C library is glibc.

Only for arguments in ``[-103, 88]``: outside, ``k`` overflows the table's exponent trick (glibc treats those as
special cases; the compositing never evaluates them -- it selects ``-1`` for a power outside ``[-4.5, 0]``).
"""

from __future__ import annotations

import math
from decimal import Decimal, localcontext

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic, overload

_TABLE_BITS = 5
_N = 1 << _TABLE_BITS


def _table() -> np.ndarray:
    """``bits(2^(i/32)) - (i << 47)`` for ``i < 32`` (uint64): ``2^(k/32)`` is ``double(table[k % 32] + (k << 47))``."""
    with localcontext() as ctx:
        ctx.prec = 50
        powers = [float(Decimal(2) ** (Decimal(i) / _N)) for i in range(_N)]  # correctly rounded
    bits = np.array(powers).view(np.uint64)
    return bits - (np.arange(_N, dtype=np.uint64) << np.uint64(52 - _TABLE_BITS))


_TABLE = _table()
_SHIFT = float.fromhex("0x1.8p+52")  # adding it rounds to an integer, which lands in the low bits
_INV_LN2_N = float.fromhex("0x1.71547652b82fep+0") * _N
# 2^(r/32) ~ 1 + c2 r + c1 r² + c0 r³ (the coefficients of 2^x scaled by 1/32 per power of r)
_C0 = float.fromhex("0x1.c6af84b912394p-5") / _N**3
_C1 = float.fromhex("0x1.ebfce50fac4f3p-3") / _N**2
_C2 = float.fromhex("0x1.62e42ff0c52d6p-1") / _N


@intrinsic
def _bits(typingctx, x):
    """The bits of a float64 as a uint64 (a register move, no memory)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.uint64(types.float64), codegen


@intrinsic
def _from_bits(typingctx, x):
    """The float64 with the bits of a uint64."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.uint64), codegen


@njit(inline="always", cache=True, fastmath=False, nogil=True)
def expf(x):
    """``exp(x)`` of a float32 ``x`` in ``[-103, 88]``, as a float32: the C library's ``expf`` bit for bit."""
    z = _INV_LN2_N * np.float64(x)
    kd = z + _SHIFT
    ki = _bits(kd)
    kd -= _SHIFT
    r = z - kd
    scale = _from_bits(_TABLE[ki % np.uint64(_N)] + (ki << np.uint64(52 - _TABLE_BITS)))
    y = (_C0 * r + _C1) * (r * r) + (_C2 * r + 1.0)
    return np.float32(y * scale)


def exp_like(x):
    """``exp(x)`` in the type of the scalar ``x``: :func:`expf` for a float32, ``math.exp`` otherwise (the float64
    kernels of the gradient checks)."""
    return math.exp(x)


@overload(exp_like, inline="always")
def _exp_like_overload(x):
    if x == types.float32:
        return lambda x: expf(x)
    return lambda x: math.exp(x)
