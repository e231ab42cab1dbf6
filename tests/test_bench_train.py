"""``splatkit bench train``: the per-step breakdown, and the comparison against a git revision."""

from __future__ import annotations

import json

import pytest

from splatkit.bench.train import bench_train
from splatkit.errors import ConfigError


def test_stages_add_up_to_the_step_and_the_files_are_written(tiny_suite, tmp_path):
    doc = bench_train(tiny_suite / "Tiny" / "Instance_1", [300], steps=3, repeats=1, modes=("after",),
                      out=tmp_path / "step")
    (row,) = doc["results"]
    assert row["n"] == 300 and row["mode"] == "after"
    stages = row["stages_ms"]
    assert {"project", "bin", "composite_fwd", "composite_bwd", "loss_fwd", "adam"} <= stages.keys()
    assert all(v >= 0 for v in stages.values())
    assert stages["total"] == pytest.approx(sum(v for k, v in stages.items() if k != "total"))
    assert row["fit_ms_per_step"] > 0
    saved = json.loads((tmp_path / "step.json").read_text())
    assert saved["results"][0]["fit_ms_per_step"] == row["fit_ms_per_step"] and "git_commit" in saved
    assert "| 300 | after |" in (tmp_path / "step.md").read_text()


def test_downscale_loads_smaller_views_and_is_recorded(tiny_suite, tmp_path):
    from argparse import Namespace

    from splatkit.commands.bench.train import command_line
    from splatkit.datasets.paslcd import load_instance

    instance = tiny_suite / "Tiny" / "Instance_1"
    full = load_instance(instance).reference[0].camera.size
    doc = bench_train(instance, [200], steps=2, repeats=1, modes=("after",), downscale=2, out=tmp_path / "half")
    assert doc["meta"]["size"] == list(load_instance(instance, downscale=2).reference[0].camera.size)
    assert doc["meta"]["size"][0] < full[0] and doc["meta"]["downscale"] == 2
    assert doc["meta"]["numba_threads"] >= 1
    assert f"{doc['meta']['size'][0]}x{doc['meta']['size'][1]}, " in (tmp_path / "half.md").read_text()
    args = Namespace(instance=str(instance), counts=[200], steps=2, repeats=1, change=False, model=None,
                     baseline=None, rounds=2, downscale=2.0)
    assert command_line(args).endswith("--downscale 2")


def test_against_a_baseline_revision_alternates_and_tabulates_the_speed_up(tiny_suite, tmp_path):
    doc = bench_train(tiny_suite / "Tiny" / "Instance_1", [200], steps=2, repeats=1, baseline="HEAD", rounds=2,
                      out=tmp_path / "vs")
    code = f"baseline {doc['meta']['baseline']['commit'][:12]}"
    assert [(r["round"], r["mode"]) for r in doc["results"]] == [(0, "current"), (0, code), (1, code),
                                                                  (1, "current")]
    (ratio,) = doc["speed_ups"]
    assert ratio["n"] == 200 and ratio["speed_up"] == pytest.approx(ratio["baseline_ms"] / ratio["current_ms"])
    md = (tmp_path / "vs.md").read_text()
    assert "(`--baseline HEAD`)" in md and "| 200 |" in md


def test_rounds_must_be_positive(tiny_suite):
    with pytest.raises(ConfigError, match="rounds"):
        bench_train(tiny_suite / "Tiny" / "Instance_1", [100], baseline="HEAD", rounds=0)
