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
