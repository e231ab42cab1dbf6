"""Dataset statistics and the ``splatkit stats`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from splatkit.cli import main as cli_main
from splatkit.datasets.stats import area_summary, collect_stats, type_table


def test_stats_of_tiny_suite(tiny_suite, tmp_path, capsys):
    stats = collect_stats(tiny_suite)
    assert len(stats.images) == 6 and set(stats.images["environment"]) == {"indoor"}
    meta = json.loads((tiny_suite / "Tiny" / "Instance_1" / "scene.json").read_text())
    np.testing.assert_allclose(
        np.sort(stats.images["changed_pct"]), np.sort(100 * np.array(list(meta["views"].values()))), atol=1e-3
    )
    t = type_table(stats)
    assert (
        t.loc["add", "structural"] == 1
        and t.loc["remove", "structural"] == 1
        and t.loc["move", "surface"] == 1
    )
    assert t.values.sum() == 3
    assert 0 < area_summary(stats).loc["all", "min_pct"] <= area_summary(stats).loc["all", "max_pct"] < 30

    assert cli_main(["stats", str(tiny_suite), "--out", str(tmp_path)]) == 0
    for name in (
        "07_dataset_stats_area.png",
        "07_dataset_stats_types.png",
        "07_dataset_stats_images.csv",
        "07_dataset_stats.md",
    ):
        assert (tmp_path / name).stat().st_size > 100
    assert "| Add | 1 | 0 |" in capsys.readouterr().out


def test_stats_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        collect_stats(tmp_path / "none")
    assert cli_main(["stats", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
