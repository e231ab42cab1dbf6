"""The Table 3 aggregation of ``splatkit bench suite`` and the command on finished runs."""

import json

import pytest

from splatkit.batching.tables import lighting_loss, lighting_table, paper_table, suite_markdown, suite_table


def summary(scene, instance, fd, ours):
    row = {"mean_fp": 0.0, "mean_fn": 0.0}
    return {"instance": f"{scene}/{instance}",
            "methods": [{"method": "Feature Diff", "miou": fd, "mf1": 2 * fd, **row},
                        {"method": "Change-3DGS", "miou": ours, "mf1": 2 * ours, **row}]}


def test_tables_average_and_lighting_loss():
    long = suite_table([summary("A", "Instance_1", 0.2, 0.4), summary("A", "Instance_2", 0.1, 0.3),
                        summary("B", "Instance_1", 0.4, 0.6), summary("B", "Instance_2", 0.3, 0.6)])
    table = paper_table(long)
    assert list(dict.fromkeys(m for m, _ in table.columns)) == ["Feature Diff", "Change-3DGS"]
    assert table.loc[("Average", "all"), ("Change-3DGS", "miou")] == pytest.approx(0.475)
    assert table.loc[("Average", "Instance_2"), ("Feature Diff", "mf1")] == pytest.approx(0.4)
    loss = lighting_loss(long).set_index("method")
    # Feature Diff: Instance_1 mean 0.3, Instance_2 mean 0.2 -> 33.3% loss; ours 0.5 -> 0.45: 10%.
    assert loss.loc["Feature Diff", "d_miou_pct"] == pytest.approx(100 / 3)
    assert loss.loc["Change-3DGS", "d_miou_pct"] == pytest.approx(10.0)
    assert lighting_loss(long, "harsh").empty and "harsh relighting" not in suite_markdown(long)


def test_harsh_instances_get_their_own_loss_table():
    long = suite_table([summary("A", "Instance_1", 0.2, 0.4), summary("A", "Instance_2", 0.1, 0.3),
                        summary("A", "Instance_3", 0.05, 0.3)])
    harsh = lighting_loss(long, "harsh").set_index("method")
    assert harsh.loc["Feature Diff", "d_miou_pct"] == pytest.approx(75.0)
    assert harsh.loc["Change-3DGS", "d_miou_pct"] == pytest.approx(25.0)
    md = suite_markdown(long)
    assert "different lighting (Instance_2 vs Instance_1" in md and "harsh relighting (Instance_3 vs Instance_1" in md
    assert paper_table(long).loc[("Average", "Instance_3"), ("Feature Diff", "miou")] == pytest.approx(0.05)
    with pytest.raises(ValueError, match="mild, harsh"):
        lighting_loss(long, "dusk")
    wide = lighting_table(long).set_index("method")  # a column group per lighting
    assert list(wide.columns) == [f"{light} {k}" for light in ("none", "mild", "harsh")
                                  for k in ("miou", "mf1", "d_miou_pct")]
    assert wide.loc["Feature Diff", "harsh miou"] == pytest.approx(0.05)
    assert wide.loc["Change-3DGS", "harsh d_miou_pct"] == pytest.approx(25.0)
    assert "By lighting" in md


def test_tabulate_only_writes_the_suite_files(tiny_suite, tmp_path, capsys):
    from splatkit.cli import main

    run = tmp_path / "Tiny" / "Instance_1"
    run.mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps({**summary("Tiny", "Instance_1", 0.25, 0.5),
                                                  "stage_seconds": {"reference": 1.0}, "config": {}}))
    assert main(["bench", "suite", str(tiny_suite), "--out", str(tmp_path), "--tabulate-only", "--quiet"]) == 0
    assert "mIoU / F1 per scene and instance" in capsys.readouterr().out
    record = json.loads((tmp_path / "suite.json").read_text())
    assert record["long"][1] == {"scene": "Tiny", "instance": "Instance_1", "method": "Change-3DGS", "miou": 0.5,
                                 "mf1": 1.0, "mean_fp": 0.0, "mean_fn": 0.0}
    assert "git_commit" in record["provenance"] and record["stage_seconds"] == {"Tiny/Instance_1": {"reference": 1.0}}
    assert (tmp_path / "suite.md").is_file() and (tmp_path / "suite_long.csv").is_file()
    assert main(["bench", "suite", str(tiny_suite), "--out", str(tmp_path), "--instances", "Nope/*"]) == 1
