"""Same inputs and seed, byte-identical outputs: across runs and across 1 vs 2 threads.

Two runs of the tiny pipeline, one with one numba and one torch thread, one with two of each; a
difference between them would also show between two runs of one thread count. The binary masks and
every PLY of the cache must match byte for byte, and the metrics exactly. The candidate maps (``cache/*_masks.npz``) are
compared to a tolerance: the CPU feature extractor (a torch CNN) splits its convolutions by thread
count, which moves its features by ~1e-5 and the maps by ~1e-6 (see ``docs/RELIABILITY.md``).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numba
import numpy as np
import pytest
import torch

import splatkit
import splatkit.raster.numba_backend  # noqa: F401  # picks numba's threading layer before threads start

#: Thread counts of the compared runs (numba and torch alike).
THREAD_COUNTS = (1, 2)
#: The tiny iteration counts (enough to touch every stage) and a quick feature input.
DETERMINISM_DETECT = dict(ref_iterations=40, change_iterations=20, aug_iterations=10, feature_size=224)
#: How far the float candidate maps may move with the thread count (they are in [0, 1]).
MAP_TOLERANCE = 1e-5


def _run(instance, out, threads: int):
    before = numba.get_num_threads(), torch.get_num_threads()
    numba.set_num_threads(threads)
    torch.set_num_threads(threads)
    try:
        splatkit.detect(instance, out=out, config=splatkit.DetectConfig(**DETERMINISM_DETECT), progress=False)
    finally:
        numba.set_num_threads(before[0])
        torch.set_num_threads(before[1])
    return out


def _metrics(run) -> dict:
    """metrics.json without the stage timings (the one part that may differ)."""
    doc = json.loads((run / "metrics.json").read_text())
    doc.pop("stage_seconds")
    return doc


def _exact_files(run) -> dict[str, bytes]:
    files = sorted(run.glob("masks/binary/*.png")) + sorted(run.glob("cache/*.ply"))
    return {str(p.relative_to(run)): p.read_bytes() for p in files}


@pytest.mark.slow
@pytest.mark.skipif(int(numba.config.NUMBA_NUM_THREADS) < max(THREAD_COUNTS),  # type: ignore[attr-defined]
                    reason="numba has fewer threads than the comparison needs")
def test_outputs_are_identical_across_runs_and_thread_counts(tiny_suite, tmp_path):
    instance = tiny_suite / "Tiny" / "Instance_1"
    one, two = (_run(instance, tmp_path / f"threads_{n}", n) for n in THREAD_COUNTS)
    exact_one, exact_two = _exact_files(one), _exact_files(two)
    assert len(exact_one) >= 4 and any(k.startswith("masks/binary/") for k in exact_one)
    assert exact_one.keys() == exact_two.keys()
    differ = [name for name in exact_one if exact_one[name] != exact_two[name]]
    assert not differ, f"{differ} differ between {THREAD_COUNTS[0]} and {THREAD_COUNTS[1]} threads"
    assert _metrics(one) == _metrics(two)
    for name in ("inference_masks.npz", "reference_masks.npz"):
        with np.load(one / "cache" / name) as a, np.load(two / "cache" / name) as b:
            for key in a.files:
                np.testing.assert_allclose(a[key], b[key], rtol=0, atol=MAP_TOLERANCE, err_msg=f"{name}:{key}")


#: Fresh processes of the first-call check (without splatkit.vector_math's call about 3 in 100 go wrong).
FRESH_PROCESSES = 12

_FIRST_CALL = """
import torch
import splatkit.gaussians  # noqa: F401  # its import makes torch's first vector-maths calls on one thread
torch.set_num_threads(2)
log_scales = torch.linspace(-9.0, 0.1, 100_000)  # two threads' worth of elements
first, second = torch.exp(log_scales), torch.exp(log_scales)
print(int(torch.equal(first, second)))
"""


def test_the_first_multithreaded_exp_of_a_fresh_process_equals_the_next():
    results = [subprocess.run([sys.executable, "-c", _FIRST_CALL], capture_output=True, text=True, check=True,
                              timeout=120).stdout.strip() for _ in range(FRESH_PROCESSES)]
    assert results == ["1"] * FRESH_PROCESSES
