"""``splatkit bench change-types``: per-change pixels from the generator, recall per type, on the tiny suite."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from splatkit.bench.change_types import METHOD_MASKS, bench_change_types, change_pixels, recall_table
from splatkit.datasets import load_instance
from splatkit.datasets.images import save_mask
from splatkit.errors import MissingInputError


@pytest.fixture(scope="module")
def instance(tiny_suite):
    return tiny_suite / "Tiny" / "Instance_1"


def test_change_pixels_partition_the_ground_truth(instance):
    """Every ground-truth pixel belongs to a change; each change's pixels match its recorded view fraction."""
    per_view = change_pixels(instance, "tiny")
    views = {v.name: v for v in load_instance(instance, downscale=1).inference}
    assert per_view.keys() == views.keys()
    meta = json.loads((instance / "scene.json").read_text())
    for name, changes in per_view.items():
        union = np.logical_or.reduce([pixels for _, pixels in changes])
        assert np.array_equal(union, views[name].gt_mask() > 0.5)
        for (kind, pixels), recorded in zip(changes, meta["changes"]):
            assert kind == recorded["type"]
            assert pixels.mean() == pytest.approx(recorded["view_fraction"][name], abs=1e-6)


def _fake_run(root, instance, masks) -> None:
    """A run folder with ``masks(view)`` as both methods' masks, at half the image size."""
    run = root / "Tiny" / "Instance_1"
    for folder in METHOD_MASKS.values():
        for view in load_instance(instance, downscale=2).inference:
            save_mask(run / folder / view.name, masks(view))
    (run / "metrics.json").write_text("{}")


def test_ground_truth_masks_recall_everything_and_empty_masks_nothing(instance, tmp_path):
    _fake_run(tmp_path / "perfect", instance, lambda v: v.gt_mask() > 0.5)
    _fake_run(tmp_path / "empty", instance, lambda v: np.zeros_like(v.gt_mask(), bool))
    perfect = bench_change_types(tmp_path / "perfect", instance.parent.parent, suite="tiny",
                                 json_path=tmp_path / "perfect.json")
    empty = bench_change_types(tmp_path / "empty", instance.parent.parent, suite="tiny")
    assert set(perfect["type"]) == {c["type"] for c in json.loads((instance / "scene.json").read_text())["changes"]}
    assert set(perfect["method"]) == set(METHOD_MASKS) and set(perfect["lighting"]) == {"all", "none"}
    assert (perfect["n_pixels"] > 0).all()
    # the per-change masks are resized like the ground truth, so the resized truth marks all of them
    assert np.allclose(perfect["recall"], 1.0) and (empty["recall"] == 0).all()
    md = (tmp_path / "perfect.md").read_text()
    assert "recall all" in md and "recolor" in md
    assert recall_table(perfect)["recall all"].tolist() == pytest.approx([1.0] * len(recall_table(perfect)))


def test_no_finished_runs_is_named(tmp_path, tiny_suite):
    shutil.rmtree(tmp_path, ignore_errors=True)
    with pytest.raises(MissingInputError, match="no finished runs"):
        bench_change_types(tmp_path, tiny_suite)
