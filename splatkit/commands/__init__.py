"""The ``splatkit`` command's sub-commands, one module each (see :mod:`splatkit.cli`).

The command is a program of its own, so it sets the OpenMP wait policy of its process before torch
loads: torch's and numba's OpenMP pools share the cores, and the idle threads of one spinning starve
the other (a numba training step ran 3x slower). A user's own setting wins. The library itself never
sets environment variables.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
