"""The inline, vectorisable ``expf`` of the compositing forward against the C library's, bit for bit."""

from __future__ import annotations

import math
import platform

import numpy as np
import pytest
from numba import njit, prange

from splatkit.raster.numba_expf import _TABLE, exp_like, expf
from splatkit.raster.numba_threads import configure_numba

configure_numba()  # before the first parallel kernel of this module

libc, version = platform.libc_ver()
glibc_expf = pytest.mark.skipif(
    libc != "glibc" or tuple(int(v) for v in version.split(".")[:2]) < (2, 28),
    reason=f"the algorithm is glibc's (2.28 and later); this C library is {libc or 'unknown'} {version}")


@njit(parallel=True)
def _mismatches(first_bits, last_bits):
    """How many float32 with bits in ``[first_bits, last_bits]`` get other bits from :func:`expf` than from libm."""
    bad = 0
    for bits in prange(first_bits, last_bits + 1):
        x = np.array([bits], np.uint32).view(np.float32)[0]
        if expf(x) != math.exp(x):
            bad += 1
    return bad


def _bits(value: float) -> int:
    return int(np.array([value], np.float32).view(np.uint32)[0])


@glibc_expf
def test_expf_is_the_c_librarys_on_every_float32_the_compositing_evaluates():
    """All 1.08e9 float32 in ``[-4.5, -0]`` (the falloff's powers): the same float32 as ``math.exp``."""
    assert _mismatches(_bits(-0.0), _bits(-4.5)) == 0


@glibc_expf
def test_expf_matches_beyond_the_compositing_range():
    """The algorithm is not special to ``[-4.5, 0]``: a stride through ``[-103, 88]`` matches too."""
    values = np.linspace(-103.0, 88.0, 200_001).astype(np.float32)

    @njit
    def both(xs):
        out = np.empty((2, xs.shape[0]), np.float32)
        for i in range(xs.shape[0]):
            out[0, i], out[1, i] = expf(xs[i]), math.exp(xs[i])
        return out

    mine, libm = both(values)
    np.testing.assert_array_equal(mine, libm)
    assert np.isfinite(mine).all() and mine.min() > 0.0


def test_expf_table_holds_the_powers_of_two():
    """``table[i] + (i << 47)`` are the bits of ``2^(i/32)`` to within rounding (the entries are correctly rounded)."""
    powers = (_TABLE + (np.arange(32, dtype=np.uint64) << np.uint64(47))).view(np.float64)
    np.testing.assert_allclose(powers, 2.0 ** (np.arange(32) / 32), rtol=2**-52, atol=0)
    assert powers[0] == 1.0 and powers[16] == np.float64(math.sqrt(2.0))


def test_exp_like_keeps_float64_in_float64():
    """The float64 kernels (gradient checks) keep ``math.exp`` in float64; float32 gets :func:`expf`."""

    @njit
    def both(x32, x64):
        return exp_like(x32), exp_like(x64)

    e32, e64 = both(np.float32(-1.25), np.float64(-1.25))
    assert isinstance(e32, float) and e64 == math.exp(-1.25)
    assert np.float32(e32) == np.float32(math.exp(-1.25))
