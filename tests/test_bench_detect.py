"""``splatkit bench detect``: a smoke run on the tiny synthetic scene with tiny iteration counts."""

from __future__ import annotations

import json

import pytest

from splatkit.bench.detect import bench_detect, markdown_table
from splatkit.change import DetectConfig
from splatkit.errors import MissingInputError


@pytest.fixture(scope="module")
def bench(tiny_suite, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_detect")
    config = DetectConfig(ref_iterations=30, change_iterations=20, aug_iterations=10, feature_size=224)
    run_dir = out / "runs" / "Tiny_Instance_1"
    run_dir.mkdir(parents=True)
    (run_dir / "stale.txt").write_text("from an earlier run")
    table = bench_detect([tiny_suite / "Tiny" / "Instance_1"], out / "runs", config, json_path=out / "detect.json")
    return out, table, json.loads((out / "detect.json").read_text())


def test_json_has_the_measurements_and_provenance(bench):
    out, _, data = bench
    assert data["settings"]["iterations"] == {"reference": 30, "change": 20, "augment": 10}
    assert {"git_commit", "git_dirty", "versions", "machine", "config"} <= data["provenance"].keys()
    assert data["provenance"]["config"]["ref_iterations"] == 30
    prov = data["provenance"]
    assert (data["git_commit"], data["git_dirty"]) == (prov["git_commit"], prov["git_dirty"])
    (row,) = data["results"]
    assert row["instance"] == "Tiny/Instance_1"
    assert row["device"] == "cpu" and row["backend"] == "numba"
    stages = row["stage_seconds"]
    assert {"reference", "candidates", "change", "augment", "render"} <= stages.keys()
    assert all(s > 0 for s in stages.values())  # a fresh folder: no stage came from a cache
    assert row["wall_s"] >= sum(stages.values())
    assert row["process_s"] >= row["wall_s"] + row["import_s"]
    assert row["ms_per_step"]["reference"] == pytest.approx(1e3 * stages["reference"] / 30)
    assert row["ms_per_step"]["augment"] == pytest.approx(1e3 * stages["augment"] / 10)
    assert 100 < row["peak_rss_mib"] < 16_000  # the child's own peak, in MiB (torch alone is > 100)
    methods = {m["method"] for m in row["methods"]}
    assert {"Feature Diff", "Change-3DGS +aug +alpha"} <= methods
    assert all(0 <= m["miou"] <= 1 and 0 <= m["mf1"] <= 1 for m in row["methods"])
    assert not (out / "runs" / "Tiny_Instance_1" / "stale.txt").exists()  # the run folder was replaced
    assert (out / "runs" / "Tiny_Instance_1" / "metrics.json").is_file()


def test_table_and_markdown(bench):
    out, table, data = bench
    assert len(table) == 1
    row = table.iloc[0]
    assert row["wall_s"] == pytest.approx(data["results"][0]["wall_s"])
    assert row["final_method"] == data["results"][0]["methods"][-1]["method"]
    assert row[f"miou {row['final_method']}"] == pytest.approx(data["results"][0]["methods"][-1]["miou"])
    md = (out / "detect.md").read_text()
    assert "| Tiny/Instance_1 |" in md and "peak_rss_mib" in md and "479 s" in md
    lines = markdown_table(table).splitlines()
    assert len(lines) == 3 and "wall_s" in lines[0] and f"{row['wall_s']:.1f}" in lines[2]  # header, rule, row


def test_missing_instance_is_named(tmp_path):
    with pytest.raises(MissingInputError, match="nope"):
        bench_detect([tmp_path / "nope"], tmp_path / "runs", DetectConfig(ref_iterations=1))
