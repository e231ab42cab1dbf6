"""``splatkit bench raster``: the work count behind its FLOP limit, and one tiny run."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from splatkit.bench.raster import bench_raster, flop_estimate, make_scene, pair_counts
from splatkit.raster import blend_weights


def test_included_pairs_are_the_blend_weights_of_the_torch_reference():
    # pair_counts walks the numba forward's cells (boxes, row spans); the torch reference tests every
    # pixel of every binned tile, so equal counts also say the pruning drops no included pair.
    width, height, n = 72, 40, 1500
    counts = pair_counts(width, height, n)
    g, camera = make_scene(n, width, height)
    g = replace(g, **{k: v.double() for k, v in g.tensors().items()})
    with torch.no_grad():
        main = blend_weights(g, camera, backend="torch")
        extra = blend_weights(replace(g, opacity_logits=g.change_opacity_logits), camera, backend="torch")
    assert counts["pairs_included"] == main.nnz > 0
    assert counts["pairs_included_extra"] == extra.nnz > 0
    assert counts["pairs_evaluated"] >= max(main.nnz, extra.nnz)
    flops = flop_estimate(counts)
    assert flops["flops"] == flops["flops_forward"] + flops["flops_backward"] > 0


def test_one_tiny_case_writes_its_row_and_table(tmp_path):
    out = tmp_path / "raster.json"
    doc = bench_raster([(48, 32)], [300], ["numba"], repeats=1, json_path=out)
    (row,) = doc["rows"]
    assert (row["width"], row["height"], row["gaussians"]) == (48, 32, 300)
    assert row["numba"]["median_s"] > 0 and row["numba"]["peak_rss_mib"] > 0
    assert row["limit_scalar_s"] == pytest.approx(row["limit_simd_s"] * 16)
    saved = json.loads(out.read_text())
    assert saved["rows"][0]["pairs_included"] == row["pairs_included"] and "git_commit" in saved
    assert "48x32" in (tmp_path / "raster.md").read_text()
