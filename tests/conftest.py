"""Shared fixtures."""

from __future__ import annotations

import os

# As the splatkit command does for its process (splatkit/commands/__init__.py): before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import open3d  # noqa: F401, E402  -- before any pycolmap import: the other order corrupts the heap
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_suite(tmp_path_factory):
    """Root of the tiny synthetic suite (``<root>/Tiny/Instance_1``), generated once per session (~2 s)."""
    from splatkit.synth import generate_suite

    return generate_suite("tiny", tmp_path_factory.mktemp("tiny_suite"), seed=0, progress=False)


#: Detect settings of the shared tiny run: enough for a change model with changed Gaussians, quick on 2 cores.
TINY_DETECT = dict(ref_iterations=200, change_iterations=100, aug_iterations=60)


@pytest.fixture(scope="session")
def tiny_run(tiny_suite, tmp_path_factory):
    """One finished ``splatkit.detect`` run of ``Tiny/Instance_1`` at :data:`TINY_DETECT`, shared by every test
    that reads a run (the pipeline, the viewer, the videos): a :class:`splatkit.DetectResult`."""
    import splatkit

    config = splatkit.DetectConfig(**TINY_DETECT)
    return splatkit.detect(tiny_suite / "Tiny" / "Instance_1", out=tmp_path_factory.mktemp("tiny_run"), config=config,
                           progress=False)
