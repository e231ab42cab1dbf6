"""torch's vector maths (exp, log, ...) first called on one thread, before any multi-threaded call.

In a fresh process the first multi-threaded call of torch's CPU ``exp`` (MKL's vector maths behind
ATen) sometimes computes the worker thread's half of the tensor with a relative error of up to 1.5e-4
instead of ~1 ulp: 3 of 100 fresh processes on two threads, and only the first call (later calls are
right). A Gaussian's scale is ``exp(log_scale)``, so such a process would render its first view from
conics up to 1e-4 off, and a run that starts at stage 2 (stage 1 cached) could differ from one that
does not. After a first call on one thread (a one-element tensor never leaves the calling thread), 0 of
160 fresh processes went wrong, so :mod:`splatkit.gaussians` makes that call when it is imported, for
the functions splatkit uses in both float dtypes. It computes nothing else and sets nothing.
"""

from __future__ import annotations

import torch

_FUNCTIONS = (torch.exp, torch.log, torch.log1p, torch.expm1, torch.sqrt, torch.rsqrt, torch.sigmoid, torch.tanh,
              torch.sin, torch.cos)


def initialise_on_one_thread() -> None:
    """Call each of torch's vector functions that splatkit uses once on a one-element tensor (float32, float64)."""
    for dtype in (torch.float32, torch.float64):
        one = torch.full((1,), 0.5, dtype=dtype)
        for function in _FUNCTIONS:
            function(one)
