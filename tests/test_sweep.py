"""``splatkit sweep``: the cross product, the shared reference stage, the long table and the pivot."""

from __future__ import annotations

import json

import pytest

from splatkit.batching.sweeps import check_grid, read_grid, setting_label, settings_of, sweep
from splatkit.change import DetectConfig
from splatkit.errors import ConfigError, MissingInputError

BASE = DetectConfig(ref_iterations=40, change_iterations=20, aug_iterations=0, feature_size=224)


def test_2x2_sweep_trains_the_reference_once(tiny_suite, tmp_path):
    grid = tmp_path / "sweep.toml"
    grid.write_text('change_sh_degree = [0, 1]\nmasks = ["f", "fs"]\n')
    out = tmp_path / "runs"
    result = sweep(tiny_suite, grid, out=out, config=BASE, ray="none", progress=False)
    assert [r.status for r in result.results] == ["done"] * 4
    stages = [r.summary["stage_seconds"] for r in result.results]
    assert sum(s["reference"] > 0 for s in stages) == 1  # 0 s: read from the shared cache
    assert sum(s["candidates"] > 0 for s in stages) == 1
    assert all(s["change"] > 0 for s in stages)
    inodes = {(r.task.run_dir / "cache" / "reference.ply").stat().st_ino for r in result.results}
    assert len(inodes) == 1  # hard links of one file
    assert result.results[1].task.run_dir == out / "change_sh_degree=0+masks=fs" / "Tiny" / "Instance_1"

    long = result.long
    assert set(long["metric"]) == {"miou", "mf1", "mean_fp", "mean_fn"}
    assert len(long) == 4 * long["method"].nunique() * 4
    assert list(result.pivot.index) == [(0, "f"), (0, "fs"), (1, "f"), (1, "fs")]
    first = long[(long.setting == "change_sh_degree=1+masks=f") & (long.metric == "miou")
                 & (long.method == "Change-3DGS")]["value"].item()
    assert result.pivot.loc[(1, "f"), ("Change-3DGS", "miou")] == pytest.approx(first)
    for name in ("sweep_long.csv", "sweep_pivot.csv", "sweep.md"):
        assert (out / name).is_file()
    record = json.loads((out / "sweep.json").read_text())
    assert record["grid"] == {"change_sh_degree": [0, 1], "masks": ["f", "fs"]}
    assert "git_commit" in record["provenance"] and len(record["pivot"]) == 4

    again = sweep(tiny_suite, grid, out=out, config=BASE, ray="none", progress=False)
    assert [r.status for r in again.results] == ["cached"] * 4
    assert again.pivot.equals(result.pivot)


def test_grid_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="change_sh"):
        check_grid({"change_sh": [0, 1]})
    with pytest.raises(ConfigError, match="change_sh_degree"):
        check_grid({"change_sh_degree": [0, 7]})
    with pytest.raises(ConfigError, match="empty"):
        check_grid({"masks": []})
    with pytest.raises(MissingInputError, match="--grid"):
        read_grid(tmp_path / "missing.toml")
    grid = check_grid({"masks": ["f", "s"], "augment": False})
    assert settings_of(grid) == [{"masks": "f", "augment": False}, {"masks": "s", "augment": False}]
    assert setting_label({"masks": "external:/a b", "weights": None}) == "masks=external__a_b+weights=none"
