"""``splatkit bench detect``: a smoke run on the tiny synthetic scene with tiny iteration counts."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from splatkit.bench.baseline import REPO, checkout, config_toml
from splatkit.bench.detect import CURRENT, bench_detect, markdown_table, speed_ratios
from splatkit.change import DetectConfig
from splatkit.errors import ConfigError, MissingInputError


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
    assert data["complete"] is True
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


def test_a_stopped_benchmark_keeps_the_runs_that_finished(bench, tiny_suite, tmp_path, monkeypatch):
    """The JSON and the table are rewritten after every run: a stop during the second keeps the first."""
    import splatkit.bench.detect as detect_module

    _, _, data = bench
    finished = {k: v for k, v in data["results"][0].items() if k != "code"}
    calls = []

    def measure(instance_dir, run_dir, config):
        calls.append(instance_dir)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return finished

    monkeypatch.setattr(detect_module, "measure_instance", measure)
    instance = tiny_suite / "Tiny" / "Instance_1"
    with pytest.raises(KeyboardInterrupt):
        bench_detect([instance, instance], tmp_path / "runs", DetectConfig(ref_iterations=1),
                     json_path=tmp_path / "detect.json")
    saved = json.loads((tmp_path / "detect.json").read_text())
    assert saved["complete"] is False and len(saved["results"]) == 1
    assert saved["results"][0]["wall_s"] == finished["wall_s"]
    assert "**Partial:**" in (tmp_path / "detect.md").read_text()


def test_the_json_names_the_commit_that_ran_not_one_made_during_the_benchmark(bench, tiny_suite, tmp_path,
                                                                               monkeypatch):
    import splatkit.bench.detect as detect_module
    import splatkit.provenance as provenance_module

    _, _, data = bench
    finished = {k: v for k, v in data["results"][0].items() if k != "code"}
    states = iter([{"git_commit": "a" * 40, "git_dirty": False}])
    later = {"git_commit": "b" * 40, "git_dirty": True}  # a commit and an edit while the runs go on
    monkeypatch.setattr(provenance_module, "git_state", lambda: next(states, later))
    monkeypatch.setattr(detect_module, "measure_instance", lambda instance_dir, run_dir, config: finished)
    instance = tiny_suite / "Tiny" / "Instance_1"
    bench_detect([instance, instance], tmp_path / "runs", DetectConfig(ref_iterations=1),
                 json_path=tmp_path / "detect.json")
    saved = json.loads((tmp_path / "detect.json").read_text())
    assert (saved["git_commit"], saved["git_dirty"]) == ("a" * 40, False)
    assert (saved["provenance"]["git_commit"], saved["provenance"]["git_dirty"]) == ("a" * 40, False)
    assert "Commit aaaaaaaaaaaa;" in (tmp_path / "detect.md").read_text()


def test_missing_instance_is_named(tmp_path):
    with pytest.raises(MissingInputError, match="nope"):
        bench_detect([tmp_path / "nope"], tmp_path / "runs", DetectConfig(ref_iterations=1))


def test_speed_ratios_pair_each_instance_with_its_baseline_run():
    table = pd.DataFrame([
        {"instance": "A/1", "code": CURRENT, "wall_s": 100.0, "reference_s": 50.0, "final_method": "full",
         "miou full": 0.50},
        {"instance": "A/1", "code": "baseline abc", "wall_s": 250.0, "reference_s": 200.0, "final_method": "full",
         "miou full": 0.49},
        {"instance": "B/1", "code": "baseline abc", "wall_s": 90.0, "reference_s": 30.0, "final_method": "full",
         "miou full": 0.40},
        {"instance": "B/1", "code": CURRENT, "wall_s": 60.0, "reference_s": 20.0, "final_method": "full",
         "miou full": 0.40},
    ])
    ratios = speed_ratios(table).set_index("instance")
    assert ratios.loc["A/1", "wall speed-up"] == pytest.approx(2.5)
    assert ratios.loc["A/1", "reference speed-up"] == pytest.approx(4.0)
    assert ratios.loc["B/1", "wall speed-up"] == pytest.approx(1.5)
    assert ratios.loc["A/1", "final mIoU current - baseline"] == pytest.approx(0.01)
    assert speed_ratios(table[table["code"] == CURRENT]).empty


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="needs a git checkout")
def test_baseline_config_keeps_only_the_fields_the_revision_knows(tmp_path):
    """HEAD knows every field of its own DetectConfig; the TOML reads back to the same configuration."""
    config = DetectConfig(ref_iterations=123, relight="gain", max_gaussians=None)
    with checkout("HEAD") as (tree, commit):
        assert (tree / "splatkit" / "__init__.py").is_file() and len(commit) == 40
        text, missing = config_toml(config, tree)
    assert not tree.exists()  # the worktree is removed
    assert missing == []
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert DetectConfig.from_toml(path) == config


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="needs a git checkout")
def test_unknown_baseline_revision_is_named(tmp_path):
    with pytest.raises(ConfigError, match="no-such-rev"):
        with checkout("no-such-rev"):
            pass
