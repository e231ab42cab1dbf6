"""numba's threading layer, chosen where the kernels are first imported (never through the environment).

The TBB layer numba prefers is disabled with the TBB builds found on common Linux images and warns on
every parallel call; the OpenMP layer is always there. A user's own ``NUMBA_THREADING_LAYER`` wins.
"""

from __future__ import annotations

import os

import numba


def configure_numba() -> None:
    """Use numba's OpenMP threading layer unless the user chose one (``NUMBA_THREADING_LAYER``)."""
    if "NUMBA_THREADING_LAYER" not in os.environ:
        numba.config.THREADING_LAYER = "omp"  # type: ignore[attr-defined]  # set at run time by numba.config
