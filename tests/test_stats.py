"""Dataset statistics and the ``splatkit stats`` command."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from splatkit.cli import main as cli_main
from splatkit.datasets.stats import area_summary, collect_stats, lighting_summary, type_table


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


def test_lighting_of_each_instance_is_tabulated_and_plotted(tiny_suite, tmp_path, capsys):
    """A harsh-relighting twin of the tiny instance (its scene.json edited): one lighting row per instance,
    the per-class summary, the scatter figure and the markdown table."""
    root = tmp_path / "suite"
    shutil.copytree(tiny_suite, root)
    harsh = root / "Tiny" / "Instance_3"
    shutil.copytree(root / "Tiny" / "Instance_1", harsh)
    meta = json.loads((harsh / "scene.json").read_text())
    meta.update(lighting_change="harsh",
                lighting_difference={"dominant_angle_deg": 61.5, "temperature": 0.3, "ambient_ratio": 1.8})
    (harsh / "scene.json").write_text(json.dumps(meta))
    stats = collect_stats(root)
    light = stats.lighting.set_index("instance")
    assert light.loc["Instance_1", "lighting"] == "none" and light.loc["Instance_1", "angle_deg"] == 0
    assert light.loc["Instance_3", "lighting"] == "harsh" and light.loc["Instance_3", "ambient_ratio"] == 1.8
    summary = lighting_summary(stats)
    assert summary.loc["harsh", "instances"] == 1 and summary.loc["harsh", "angle_mean"] == pytest.approx(61.5)
    assert cli_main(["stats", str(root), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "07_dataset_stats_lighting.png").stat().st_size > 100
    assert "| harsh | 1 | 61.5 (61.5-61.5) | 0.300 | 1.80 (1.80-1.80) |" in capsys.readouterr().out


def test_instances_without_lighting_records_give_no_lighting_figure(tiny_suite, tmp_path):
    root = tmp_path / "suite"
    shutil.copytree(tiny_suite, root)
    (root / "Tiny" / "Instance_1" / "scene.json").unlink()
    stats = collect_stats(root)
    assert stats.lighting.empty and lighting_summary(stats).empty
    assert cli_main(["stats", str(root), "--out", str(tmp_path / "out")]) == 0
    assert not (tmp_path / "out" / "07_dataset_stats_lighting.png").exists()
